"""Measure a test-time tone mapping of the network's inputs (not shipped: docs/results.md, "Tone mapping of the inputs").

    python scripts/eval_tone_mapping.py --stats runs/cache_128_v2 ../shared/data/zind_sample_000
    python scripts/eval_tone_mapping.py --share 1 -- --data ../shared/data/zind_sample_000 --zind-half select \
        --out runs/tone/select --num-threads 1 --sweep-levels 0 --no-delta --threshold-table ""

The synthetic renders the models were trained on are much brighter than the real tour's panoramas (median
luminance 0.741 against 0.474, at the network's 128 rows), further than the training's photometric jitter
reaches. The mapping raises each network-size panorama to the power ``1 + share x (g - 1)``, where ``g`` moves
its median luminance to ``--target`` (at least ``--min-gamma``; an image already brighter than the target is
left as it is). Everything after ``--`` goes to psmnet-eval, whose batches are mapped before both models see
them; the line yaw and the edge maps read the source images where the data keep them (a ZInD tour), else the
mapped batch. The settings go to OUT/tone_mapping.json beside psmnet-eval's results. ``--stats`` prints the
luminance quantiles of pair sets instead.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from psmnet_core.atomic_io import atomic_write_text  # noqa: E402
from psmnet_core.datasets.appearance import LUMA  # noqa: E402
from psmnet_core.experiments import evaluate  # noqa: E402

# the median luminance of the shipped models' training renders (`--stats runs/cache_128_v2`: 300 panoramas of
# 150 pairs, seed 0)
TRAINING_MEDIAN = 0.741
QUANTILES = (1, 5, 25, 50, 75, 95, 99)
WEIGHTS = Path(__file__).resolve().parents[1] / "psmnet_core" / "weights"


def luminance(x: torch.Tensor) -> torch.Tensor:
    """(3, H, W) RGB in [0, 1] -> (H, W) luminance."""
    if x.ndim != 3 or x.shape[0] != 3:
        raise ValueError(f"tone mapping: expected a (3, H, W) RGB tensor, got shape {tuple(x.shape)}")
    return (x * torch.as_tensor(LUMA, dtype=x.dtype).view(3, 1, 1)).sum(0)


def tone_gamma(x: torch.Tensor, target: float = TRAINING_MEDIAN, share: float = 1.0, min_gamma: float = 0.33) -> float:
    """The exponent that brings ``x``'s median luminance ``share`` of the way (in the exponent) to ``target``;
    1 for an image at least as bright as the target."""
    med = float(luminance(x).median().clamp(1e-3, 0.999))
    g = min(1.0, max(min_gamma, np.log(target) / np.log(med)))
    return 1.0 + share * (g - 1.0)


def map_tone(x: torch.Tensor, target: float = TRAINING_MEDIAN, share: float = 1.0, min_gamma: float = 0.33) -> torch.Tensor:
    """``x`` (3, H, W, in [0, 1]) raised to :func:`tone_gamma`."""
    return x.clamp(0.0, 1.0) ** tone_gamma(x, target, share, min_gamma)


def quantiles(data: str, pairs: int = 150, seed: int = 0) -> np.ndarray:
    """Mean luminance quantiles (QUANTILES, %) over both panoramas of ``pairs`` pairs of ``data`` drawn with ``seed``."""
    from psmnet_core.checkpoint import checkpoint_config, load_checkpoint
    from psmnet_core.datasets import build_dataset, detect_kind

    grid = checkpoint_config(load_checkpoint(WEIGHTS / "psmnet_default.pt")).grid
    ds = build_dataset({"kind": detect_kind(data), "root": data, "path": data}, 128, grid, augment=None)
    pick = np.random.default_rng(seed).choice(len(ds), min(pairs, len(ds)), replace=False)
    rows = []
    for i in pick:
        item = ds[int(i)]
        for k in ("anchor", "secondary"):
            rows.append(np.percentile(luminance(item[k].float()).numpy(), QUANTILES))
    return np.mean(rows, 0)


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    eval_args: List[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, eval_args = argv[:cut], argv[cut + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--stats", nargs="+", metavar="DATA", help="print the luminance quantiles of these pair sets")
    ap.add_argument("--target", type=float, default=TRAINING_MEDIAN, help="the median luminance to map to")
    ap.add_argument("--share", type=float, default=1.0, help="how far towards the target, in the exponent (0-1)")
    ap.add_argument("--min-gamma", type=float, default=0.33, help="the smallest exponent (the strongest brightening)")
    args = ap.parse_args(argv)
    if args.stats:
        print("| data | " + " | ".join(f"{q} %" for q in QUANTILES) + " |")
        print("|---|" + "---|" * len(QUANTILES))
        for d in args.stats:
            print(f"| {d} | " + " | ".join(f"{v:.3f}" for v in quantiles(d)) + " |")
        return 0
    if not eval_args:
        ap.error("give psmnet-eval's arguments after --, or --stats DATA")
    if not (0.0 < args.target < 1.0 and 0.0 <= args.share <= 1.0 and 0.0 < args.min_gamma <= 1.0):
        ap.error("--target must be in (0, 1), --share in [0, 1] and --min-gamma in (0, 1]")
    collate = evaluate.collate_pairs

    def mapped(items):
        batch = collate(items)
        for k in ("anchor", "secondary"):
            batch[k] = torch.stack([map_tone(t, args.target, args.share, args.min_gamma) for t in batch[k]])
        return batch

    evaluate.collate_pairs = mapped  # evaluate() builds its loader with the module's collate_pairs
    try:
        rc = evaluate.main(eval_args)
    finally:
        evaluate.collate_pairs = collate
    out = eval_args[eval_args.index("--out") + 1] if "--out" in eval_args[:-1] else None
    if rc == 0 and out is not None and Path(out).is_dir():
        settings = {"tone_mapping": "gamma to the median", "target": args.target, "share": args.share,
                    "min_gamma": args.min_gamma, "psmnet_eval": eval_args}
        atomic_write_text(Path(out) / "tone_mapping.json", json.dumps(settings, indent=1) + "\n")
    return rc


if __name__ == "__main__":
    sys.exit(main())
