"""``psmnet-adapt``: fit a PSMNet checkpoint to a building from its unlabeled panorama pairs.

    psmnet-adapt INPUT --out CHECKPOINT [--checkpoint START] [--steps N] [--resume] ...

INPUT is a pairs JSONL (CONVENTIONS 7, as psmnet-infer reads), a tour JSONL (CONVENTIONS 8), a ZInD tour
folder or a rosbag2 with psmnet-replay's topics. The output is a checkpoint in psmnet_core.checkpoint's format, loaded like any other by
PSMNetEstimator, the node and psmnet-infer. Beside it: CHECKPOINT's stem + ``.state.pt`` (resume state),
``.log.jsonl`` (the losses of each step) and ``.before_after.png``. docs/adapt.md describes the losses.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import List, Optional

import torch

from ..cli_io import OutputPathError, check_writable_file, float_in, int_in, refuse_inputs
from ..floorplan.pairs import PairingConfig
from .data import AdaptInputError, read_input
from .loop import BN_MODES, AdaptOptions, AdaptPaths, AreaDriftError, adapt

D = AdaptOptions()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="psmnet-adapt", description=__doc__.split("\n\n")[0])
    ap.add_argument("input", type=Path, help="pairs JSONL, tour JSONL, ZInD tour folder or rosbag2 (psmnet-replay's topics)")
    ap.add_argument("--out", type=Path, required=True, help="the adapted checkpoint (.pt); must not exist unless --resume")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="the checkpoint to start from (default: the shipped psmnet_core/weights/psmnet_default.pt)")
    ap.add_argument("--resume", action="store_true", help="continue the run whose state lies beside --out")
    ap.add_argument("--steps", type=int_in(1, 10**7), default=D.steps, help=f"steps (default {D.steps})")
    ap.add_argument("--batch-size", type=int_in(1, 256), default=D.batch_size,
                    help=f"unlabeled pairs per step, each run both ways (default {D.batch_size})")
    ap.add_argument("--lr", type=float_in(0, 1, lo_open=True), default=D.lr, help=f"Adam learning rate (default {D.lr:g})")
    ap.add_argument("--seed", type=int_in(0, 2**62), default=D.seed, help="seed of the pair order and the synthetic draws")
    g = ap.add_argument_group("losses (a weight of 0 switches a loss off)")
    g.add_argument("--cross-view", type=float_in(0), default=D.cross_view,
                   help=f"weight of the cross-view agreement of the top-down floor maps (default {D.cross_view:g})")
    g.add_argument("--cycle", type=float_in(0), default=D.cycle,
                   help=f"weight of the pose cycle consistency A->B->A (default {D.cycle:g})")
    g.add_argument("--photometric", type=float_in(0), default=D.photometric,
                   help=f"weight of the photometric agreement of the floor (default {D.photometric:g})")
    g.add_argument("--teacher", type=float_in(0), default=D.teacher,
                   help="pseudo-labels: the layout learns the map the starting model gives through the estimator "
                        f"(the line yaw, the registration, the single views, the mirror) (default {D.teacher:g})")
    g.add_argument("--teacher-pose", type=float_in(0), default=D.teacher_pose,
                   help="pseudo-labels: SP2 learns the estimator's pose where the boundary registration gave it "
                        f"(default {D.teacher_pose:g})")
    g.add_argument("--min-confidence", type=float_in(0, 1), default=D.min_confidence,
                   help="cross-view: leave out cells where the two maps' confidence product is below this (default 0)")
    g.add_argument("--gate-translation", type=float_in(0), default=D.gate_translation,
                   help="cross-view: the layout learns only from pairs whose two refined poses compose to within this "
                        f"many camera heights of the identity (default {D.gate_translation:g}; 0: unchecked)")
    g.add_argument("--gate-yaw-deg", type=float_in(0, 180), default=D.gate_yaw_deg,
                   help=f"... and within this many degrees (default {D.gate_yaw_deg:g}; 0: unchecked)")
    g.add_argument("--photometric-max-distance", type=float_in(0, lo_open=True), default=D.photometric_max_distance,
                   help=f"photometric: compare floor within this many camera heights of the anchor (default "
                        f"{D.photometric_max_distance:g})")
    c = ap.add_argument_group("guards against collapse")
    c.add_argument("--synthetic-ratio", type=float_in(0, 16), default=D.synthetic_ratio,
                   help=f"labelled synthetic pairs mixed in per unlabeled pair (default {D.synthetic_ratio:g}; 0: none)")
    c.add_argument("--synthetic-weight", type=float_in(0), default=D.synthetic_weight,
                   help=f"weight of their supervised loss (default {D.synthetic_weight:g})")
    c.add_argument("--synthetic", default="render",
                   help="the synthetic pairs: a pair cache or psmnet-synth set folder, or 'render' (default: rendered "
                        "on the fly from the training seeds)")
    c.add_argument("--weight-pull", type=float_in(0), default=D.weight_pull,
                   help=f"weight of the L2 pull towards the starting weights (default {D.weight_pull:g})")
    c.add_argument("--max-area-change", type=float_in(0, lo_open=True), default=D.max_area_change,
                   help=f"stop when the probe pairs' predicted floor area grows or shrinks by more than this factor "
                        f"(area outside start/(1+f) .. start*(1+f); default {D.max_area_change:g})")
    c.add_argument("--check-every", type=int_in(1), default=D.check_every,
                   help=f"steps between floor-area checks (default {D.check_every})")
    c.add_argument("--probe-pairs", type=int_in(1, 1000), default=D.probe_pairs,
                   help=f"pairs the floor-area check (and the picture) uses (default {D.probe_pairs})")
    c.add_argument("--bn", choices=BN_MODES, default=D.bn,
                   help="batch norm: keep the start's statistics (frozen, default) or re-estimate them (train)")
    c.add_argument("--grad-clip", type=float_in(0), default=D.grad_clip, help=f"gradient norm clip (default {D.grad_clip:g}; 0: off)")
    t = ap.add_argument_group("tours")
    t.add_argument("--max-pair-distance", type=float_in(0, lo_open=True), default=6.0,
                   help="pair panoramas whose guessed positions are at most this many metres apart (default 6)")
    t.add_argument("--same-room", action="store_true", help="pair only panoramas of the same true room")
    t.add_argument("--max-pairs", type=int_in(1), default=None, help="keep the nearest N pairs")
    t.add_argument("--tour-seed", type=int_in(0), default=0, help="seed of a ZInD tour's odometry-drift guesses")
    t.add_argument("--zind-half", choices=("select", "report"), default=None,
                   help="ZInD tour: adapt only on the pairs of this fixed half (datasets/zind_split.py)")
    o = ap.add_argument_group("output")
    o.add_argument("--checkpoint-every", type=int_in(1), default=D.checkpoint_every,
                   help=f"steps between checkpoints (default {D.checkpoint_every})")
    o.add_argument("--no-pictures", action="store_true", help="no before/after picture")
    o.add_argument("--num-threads", type=int_in(1, 1024), default=None, help="torch CPU threads (default: torch's choice)")
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def options_from_args(args: argparse.Namespace) -> AdaptOptions:
    return AdaptOptions(
        steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed, cross_view=args.cross_view,
        cycle=args.cycle, photometric=args.photometric, teacher=args.teacher, teacher_pose=args.teacher_pose,
        synthetic_ratio=args.synthetic_ratio,
        synthetic_weight=args.synthetic_weight, weight_pull=args.weight_pull, min_confidence=args.min_confidence,
        gate_translation=args.gate_translation, gate_yaw_deg=args.gate_yaw_deg,
        photometric_max_distance=args.photometric_max_distance, max_area_change=args.max_area_change,
        check_every=args.check_every, probe_pairs=args.probe_pairs, bn=args.bn,
        checkpoint_every=args.checkpoint_every, grad_clip=args.grad_clip)


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from ..checkpoint import CheckpointError, checkpoint_config, load_checkpoint
    from ..inference import DEFAULT_CHECKPOINT

    def fatal(msg: str, code: int = 2) -> int:
        print(f"psmnet-adapt: error: {msg}", file=sys.stderr)
        return code

    try:
        options = options_from_args(args)
    except ValueError as exc:
        return fatal(str(exc))
    if args.num_threads:
        torch.set_num_threads(args.num_threads)
    start = args.checkpoint or DEFAULT_CHECKPOINT
    paths = AdaptPaths.beside(args.out, pictures=not args.no_pictures)
    synthetic = None if args.synthetic in ("", "render") else Path(args.synthetic)
    try:
        if args.out.suffix != ".pt":
            raise OutputPathError(f"--out {args.out}: give a checkpoint path ending in .pt")
        outs = [("--out", paths.out), ("--out (state)", paths.state), ("--out (log)", paths.log),
                ("--out (picture)", paths.pictures)]
        refuse_inputs(outs, [args.input, start] + ([synthetic] if synthetic else []))
        for name, p in outs:
            if p is not None:
                check_writable_file(name, p)
        if args.out.exists() and not args.resume:
            raise OutputPathError(f"--out {args.out} already exists; pass --resume to continue that run, or choose a "
                                  "new path (checkpoints are never overwritten by a new run)")
        if args.out.exists() and not paths.state.is_file():
            raise OutputPathError(f"--resume: --out {args.out} exists but its state {paths.state} does not, so it is "
                                  "not a run to continue; choose a new path")
        if synthetic is not None and options.synthetic_batch and not synthetic.is_dir():
            raise OutputPathError(f"--synthetic {synthetic}: no such folder (give a pair cache, a psmnet-synth set or "
                                  "'render')")
    except (OutputPathError, OSError) as exc:
        return fatal(str(exc))
    try:
        ck = load_checkpoint(start)
        cfg = checkpoint_config(ck)
    except (CheckpointError, FileNotFoundError) as exc:
        return fatal(str(exc))
    try:
        pairing = PairingConfig(args.max_pair_distance, args.same_room, args.max_pairs)
        data = read_input(args.input, cfg.equi_height, pairing, args.tour_seed, args.zind_half)
    except AdaptInputError as exc:
        return fatal(str(exc))
    for msg in data.skipped:
        print(f"psmnet-adapt: {msg}", file=sys.stderr)
    describe = (f"{data.kind} {Path(args.input).resolve()}" + (
        f" (max_pair_distance {args.max_pair_distance:g} m, same_room {args.same_room}, max_pairs {args.max_pairs}, "
        f"tour_seed {args.tour_seed}, zind_half {args.zind_half})" if data.kind == "tour" else ""))
    print(f"psmnet-adapt: {len(data)} unlabeled pair(s) from {args.input}"
          + (f", {len(data.skipped)} skipped" if data.skipped else ""), file=sys.stderr)
    try:
        res = adapt(data, ck, paths, options, synthetic=str(synthetic) if synthetic else None, resume=args.resume,
                    progress=not args.no_progress, describe=describe)
    except AreaDriftError as exc:
        return fatal(str(exc), 3)
    except (ValueError, CheckpointError, FileNotFoundError) as exc:  # a missing shipped single view: --teacher
        return fatal(str(exc))
    summary = {"out": str(paths.out), "start_step": res.start, "done": res.done, "steps": res.steps,
               "stopped": res.stopped, "seconds_per_step": res.seconds_per_step,
               "probe_floor_area_start": res.reference_area, "probe_floor_area_end": res.last_area}
    print(json.dumps(summary))
    if res.stopped:
        print(f"psmnet-adapt: stopped after step {res.done} of {res.steps}; {paths.out} and {paths.state} are saved; "
              "run the same command with --resume to finish", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
