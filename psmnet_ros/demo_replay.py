"""Replay the example bag through the shipped model and report every pair against the bag's ground truth.

    python -m psmnet_ros.demo_replay [--bag msg_examples/example_bag] [--out out/replay_demo]
                                     [--checkpoint PATH] [--device cpu]

For each synchronised pair it prints the pose guess and the refined pose with their errors to the true
pose, the layout area and the IoU of the layout with the true joint layout; it writes the output bag
(``replay_bag/``), the results (``results.jsonl``), a summary (``summary.json``) and one picture per
pair (``pictures/``: the layout on both panoramas and a top-down plot with the truth).
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from psmnet_core.atomic_io import atomic_write_text
from psmnet_core.estimator_options import add_cli_arguments
from psmnet_ros.replay import ReplayedPair, ReplayError, ReplayOptions, check_bag, estimator_options, replay_bag

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BAG = REPO / "msg_examples" / "example_bag"
DEFAULT_OUT = REPO / "out" / "replay_demo"


def _xyyaw(d: Dict[str, float]) -> np.ndarray:
    return np.array([d["x"], d["y"], d["yaw"]], dtype=np.float64)


def summarise(rec: ReplayedPair, truth: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    """Errors, areas and IoU of one replayed pair (truth may be None: no errors / IoU then)."""
    from psmnet_core.layout.metrics import iou_2d, pose_errors, to_shape

    row: Dict[str, Any] = {"id": rec.pair_id, "stamp_ns": rec.stamp_ns}
    if truth is not None:
        row["stratum"] = truth.get("stratum", "")
    if rec.guess is not None:
        row["guess"] = [float(v) for v in rec.guess]
    if rec.estimate is None:
        row["error"] = rec.error
        return row
    layout = np.asarray(rec.estimate.layout, dtype=np.float64).reshape(-1, 2)
    shape = to_shape(layout) if len(layout) >= 3 else None
    row["refined"] = [float(v) for v in rec.estimate.pose]
    row["layout_vertices"] = int(len(layout))
    row["layout_area_m2"] = float(shape.area) if shape is not None else 0.0
    if rec.estimate.layout_error:
        row["layout_error"] = rec.estimate.layout_error
    if truth is not None:
        true_pose = _xyyaw(truth["pose_true"])
        gt_layout = np.asarray(truth["joint_layout"], dtype=np.float64)
        gt_shape = to_shape(gt_layout)
        row["true_area_m2"] = float(gt_shape.area) if gt_shape is not None else 0.0
        row["iou"] = float(iou_2d(layout, gt_layout)) if len(layout) >= 3 else 0.0
        if rec.guess is not None:
            t, r = pose_errors(rec.guess, true_pose)
            row["guess_error"] = {"m": float(t), "deg": float(r)}
        t, r = pose_errors(rec.estimate.pose, true_pose)
        row["refined_error"] = {"m": float(t), "deg": float(r)}
    return row


def _fmt_pose(p: Optional[List[float]]) -> str:
    if p is None:
        return "-"
    return f"({p[0]:+6.2f}, {p[1]:+6.2f}, {math.degrees(p[2]):+7.1f}°)"


def _fmt_err(e: Optional[Dict[str, float]]) -> str:
    return "-" if e is None else f"{e['m']:.2f} m {e['deg']:5.1f}°"


def print_table(rows: List[Dict[str, Any]], out=sys.stdout) -> None:
    head = (f"{'pair':<30} {'stratum':<7} {'guess (x, y, yaw)':<28} {'err':<13} {'refined (x, y, yaw)':<28} "
            f"{'err':<13} {'area m²':>13} {'IoU':>6}")
    print(head, file=out)
    print("-" * len(head), file=out)
    for r in rows:
        if "error" in r:
            print(f"{r['id']:<30} {r.get('stratum', ''):<7} skipped: {r['error']}", file=out)
            continue
        area = f"{r['layout_area_m2']:.1f}" + (f"/{r['true_area_m2']:.1f}" if "true_area_m2" in r else "")
        iou = f"{r['iou']:.3f}" if "iou" in r else "-"
        print(f"{r['id']:<30} {r.get('stratum', ''):<7} {_fmt_pose(r.get('guess')):<28} "
              f"{_fmt_err(r.get('guess_error')):<13} {_fmt_pose(r.get('refined')):<28} "
              f"{_fmt_err(r.get('refined_error')):<13} {area:>13} {iou:>6}", file=out)


def aggregate(rows: List[Dict[str, Any]]) -> Dict[str, Any]:
    done = [r for r in rows if "error" not in r]
    agg: Dict[str, Any] = {"pairs": len(rows), "estimated": len(done)}
    with_truth = [r for r in done if "iou" in r]
    if with_truth:
        agg["mean_iou"] = float(np.mean([r["iou"] for r in with_truth]))
        for key in ("guess_error", "refined_error"):
            errs = [r[key] for r in with_truth if key in r]
            if errs:
                agg[f"mean_{key}"] = {"m": float(np.mean([e["m"] for e in errs])),
                                      "deg": float(np.mean([e["deg"] for e in errs]))}
        scored = [r for r in with_truth if "guess_error" in r]
        if scored:  # one number per pose: metres + degrees / 40 (the paper's noise range is 1 m and 40 deg)
            agg["mean_guess_score"] = float(np.mean([r["guess_error"]["m"] + r["guess_error"]["deg"] / 40.0
                                                     for r in scored]))
            agg["mean_refined_score"] = float(np.mean([r["refined_error"]["m"] + r["refined_error"]["deg"] / 40.0
                                                       for r in scored]))
        agg["refined_closer"] = int(sum(
            (r["refined_error"]["m"] + r["refined_error"]["deg"] / 40.0)
            < (r["guess_error"]["m"] + r["guess_error"]["deg"] / 40.0) for r in with_truth if "guess_error" in r))
    return agg


def _write_json_atomic(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=1))


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="psmnet-demo", description=__doc__.splitlines()[0])
    p.add_argument("--bag", type=Path, default=DEFAULT_BAG, help="input bag (default: the example bag)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (its replay_bag/ is replaced)")
    p.add_argument("--checkpoint", help="model checkpoint (default: the shipped model)")
    add_cli_arguments(p)  # the estimator's options, as every entry point offers them
    p.add_argument("--no-pictures", action="store_true")
    args = p.parse_args(argv)

    from psmnet_ros.estimator_factory import default_estimator_factory, resolve_device

    options = ReplayOptions(jsonl=args.out / "results.jsonl",
                            pictures=None if args.no_pictures else args.out / "pictures")
    try:
        topics = check_bag(args.bag, options)
    except ReplayError as exc:
        print(f"psmnet-demo: error: {exc}", file=sys.stderr)
        return 2
    try:
        device, warning = resolve_device(args.device)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
        estimator = default_estimator_factory(args.checkpoint, device, estimator_options(args))
    except (FileNotFoundError, ValueError) as exc:
        print(f"psmnet-demo: error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    out_bag = args.out / "replay_bag"
    if out_bag.exists():
        if not (out_bag / "metadata.yaml").is_file():
            print(f"psmnet-demo: error: {out_bag} exists and is not a bag; not removing it", file=sys.stderr)
            return 2
        shutil.rmtree(out_bag)  # the demo's own previous output
    if options.pictures is not None and options.pictures.is_dir():
        for old in options.pictures.glob("pair_*.png"):
            old.unlink()
    model = getattr(estimator, "checkpoint_path", None) or args.checkpoint or "shipped default"
    print(f"replaying {args.bag} ({topics['anchor']}, {topics['secondary']}, {topics['pose']}) with {model} "
          f"on {device}")
    result = replay_bag(args.bag, out_bag, estimator, options)
    truth_by_stamp = {int(t["stamp_ns"]): t for t in (result.ground_truth or {}).get("pairs", [])}
    rows = [summarise(rec, truth_by_stamp.get(rec.stamp_ns)) for rec in result.pairs]
    print()
    print_table(rows)
    agg = aggregate(rows)
    print()
    if "mean_iou" in agg:
        g, r = agg.get("mean_guess_error"), agg.get("mean_refined_error")
        print(f"mean IoU {agg['mean_iou']:.3f} over {len(rows)} pairs; mean pose error guess {_fmt_err(g)} -> "
              f"refined {_fmt_err(r)}; refined closer to the truth in {agg['refined_closer']} of {len(rows)} pairs")
        if "mean_guess_score" in agg:
            print(f"mean pose error (m + deg/40): guess {agg['mean_guess_score']:.3f} -> refined "
                  f"{agg['mean_refined_score']:.3f}")
    else:
        print(f"{agg['estimated']} of {agg['pairs']} pairs estimated (no ground truth in the bag)")
    _write_json_atomic(args.out / "summary.json", {"model": str(model), "device": device, "bag": str(args.bag),
                                                    "aggregate": agg, "pairs": rows})
    print(f"wrote {out_bag}, {options.jsonl}, {args.out / 'summary.json'}"
          + ("" if options.pictures is None else f" and {len(list(options.pictures.glob('pair_*.png')))} pictures "
                                                 f"in {options.pictures}"))
    return 0 if agg["estimated"] else 1


if __name__ == "__main__":
    sys.exit(main())
