"""Measure batch-norm statistics re-estimated on a building's unlabeled panoramas (AdaBN), no gradient step.

    python scripts/eval_bn_statistics.py --half select --alpha 1.0 --out runs/adabn/select_a1
    python scripts/eval_bn_statistics.py --input PAIRS.jsonl --alpha 1.0 --out runs/adabn/building_a1
    psmnet-eval --data ../shared/data/zind_sample_000 --zind-half report \
        --checkpoint runs/adabn/select_a1/psmnet_default.pt \
        --single-view-checkpoint runs/adabn/select_a1/single_view_default.pt \
        --out runs/adabn/eval_select_a1 --sweep-levels 0 --no-delta --num-threads 1

Both shipped models run in eval mode over the input's pairs (of a ZInD tour: the same-room pairs of one fixed
half; PSMNet on both orders of each pair, the single-view model on each of their panoramas) with only their
batch-norm layers collecting statistics (a cumulative mean over the batches, ``momentum=None``); each layer's running
mean and variance become ``alpha`` x the new statistics + (1 - ``alpha``) x the shipped ones. The two
checkpoints go under ``--out`` (keep it under runs/, which git ignores): a ZInD-adapted model is for
measurement only. Measured and rejected in docs/adapt.md ("Batch-norm statistics").
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

import torch

from psmnet_core.adapt.data import UnlabeledSet, read_input
from psmnet_core.adapt.loop import both_ways
from psmnet_core.checkpoint import build_model_from_checkpoint, load_checkpoint, save_checkpoint
from psmnet_core.floorplan.pairs import PairingConfig

WEIGHTS = Path(__file__).resolve().parents[1] / "psmnet_core" / "weights"


@torch.no_grad()
def reestimate(model: torch.nn.Module, run: Callable[[torch.nn.Module], None], alpha: float) -> int:
    """Re-estimate every batch-norm layer's statistics over ``run(model)``, mixed ``alpha`` : 1 - ``alpha``
    with the layer's own; the model is left in eval mode. Returns the number of layers."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    old = [(m.running_mean.clone(), m.running_var.clone(), m.momentum) for m in bns]
    model.eval()
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # a cumulative mean over the batches, not an exponential one
        m.train()
    run(model)
    for m, (mean, var, momentum) in zip(bns, old):
        m.running_mean.mul_(alpha).add_(mean, alpha=1.0 - alpha)
        m.running_var.mul_(alpha).add_(var, alpha=1.0 - alpha)
        m.momentum = momentum
    model.eval()
    return len(bns)


def unique_panoramas(data: UnlabeledSet) -> list:
    seen = {}
    for p in data.pairs:
        for t in (p.anchor, p.secondary):
            seen.setdefault(t.numpy().tobytes(), t)
    return list(seen.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--input", default="../shared/data/zind_sample_000",
                    help="what psmnet-adapt reads: a ZInD tour folder (with --half), a tour or a pairs JSONL")
    ap.add_argument("--half", choices=("select", "report"), default=None,
                    help="ZInD tour: the half whose same-room pairs are read")
    ap.add_argument("--alpha", type=float, default=1.0, help="share of the new statistics (default 1: replace)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--batch", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(2)
    data = read_input(args.input, 128, PairingConfig(same_room=args.half is not None), 0, args.half)
    panoramas = unique_panoramas(data)
    print(f"{len(data)} pairs, {len(panoramas)} panoramas of {args.input}" + (f", {args.half} half" if args.half else ""))

    def psmnet_run(model: torch.nn.Module) -> None:
        for i in range(0, len(data), args.batch):
            b = data.batch(range(i, min(i + args.batch, len(data))))
            both_ways(model, b["anchor"], b["secondary"], b["pose_guess"])

    def single_view_run(model: torch.nn.Module) -> None:
        for i in range(0, len(panoramas), args.batch):
            model(torch.stack(panoramas[i:i + args.batch]).float().div_(255.0))

    args.out.mkdir(parents=True, exist_ok=True)
    for name, run in (("psmnet_default", psmnet_run), ("single_view_default", single_view_run)):
        ck = load_checkpoint(WEIGHTS / f"{name}.pt")
        model = build_model_from_checkpoint(ck)
        n = reestimate(model, run, args.alpha)
        meta = {**ck.metadata, "bn_statistics": {"input": str(args.input), "half": args.half, "alpha": args.alpha}}
        save_checkpoint(args.out / f"{name}.pt", ck.config, model.state_dict(), meta)
        print(f"{name}: {n} batch-norm layers re-estimated -> {args.out / (name + '.pt')}")


if __name__ == "__main__":
    main()
