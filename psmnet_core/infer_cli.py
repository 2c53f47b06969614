"""``psmnet-infer``: batch inference over a JSON Lines file of pairs (CONVENTIONS section 7).

    psmnet-infer PAIRS.jsonl --out OUT.jsonl [--checkpoint PATH] [--device D]

Each input line is one pair; image paths are relative to the JSONL file's folder
unless absolute. Each output line, in the same order, is the estimate or
``{"id": ..., "error": "..."}`` for a line that cannot be processed; the run goes
on past bad lines. The output file is written atomically.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from tqdm import tqdm

from .atomic_io import atomic_open
from .inference import DEFAULT_POSE_REFINEMENT, POSE_REFINEMENTS

REQUIRED = ("id", "anchor_image", "secondary_image", "pose_guess", "camera_height")


class LineError(ValueError):
    """A pair line that cannot be processed; the message is the reason written to the output."""


def _read_image(path: Path, field: str) -> np.ndarray:
    if not path.is_file():
        raise LineError(f"{field} not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise LineError(f"{field} could not be decoded as an image: {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def parse_line(text: str, base: Path) -> Tuple[Any, Dict[str, Any]]:
    """(id, fields) of one JSONL line, image paths resolved against ``base``; LineError when malformed."""
    try:
        rec = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LineError(f"not valid JSON: {exc}") from exc
    if not isinstance(rec, dict):
        raise LineError(f"expected a JSON object, got {type(rec).__name__}")
    pid = rec.get("id")
    missing = [k for k in REQUIRED if k not in rec]
    if missing:
        raise LineError(f"missing field(s): {', '.join(missing)}")
    pg = rec["pose_guess"]
    if not isinstance(pg, dict) or any(k not in pg for k in ("x", "y", "yaw")):
        raise LineError('pose_guess must be an object {"x": m, "y": m, "yaw": rad}')
    vals = []
    for k in ("x", "y", "yaw"):
        v = pg[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise LineError(f"pose_guess.{k} must be a finite number, got {v!r}")
        vals.append(float(v))
    h = rec["camera_height"]
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not math.isfinite(h) or h <= 0:
        raise LineError(f"camera_height must be a finite positive number of metres, got {h!r}")
    paths = {}
    for k in ("anchor_image", "secondary_image"):
        if not isinstance(rec[k], str) or not rec[k]:
            raise LineError(f"{k} must be a non-empty path string")
        p = Path(rec[k])
        paths[k] = p if p.is_absolute() else base / p
    return pid, {"paths": paths, "pose": vals, "camera_height": float(h)}


def _write_atomic(path: Path, lines: Sequence[str]) -> None:
    with atomic_open(path, "w") as f:
        for line in lines:
            f.write(line + "\n")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="psmnet-infer", description=__doc__.split("\n\n")[0])
    ap.add_argument("pairs", type=Path, help="input JSON Lines file, one pair per line")
    ap.add_argument("--out", type=Path, required=True, help="output JSON Lines file (written atomically)")
    ap.add_argument("--checkpoint", type=Path, default=None, help="PSMNet checkpoint (default: the shipped one)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    ap.add_argument("--batch-size", type=int, default=1, help="pairs per network run (default 1)")
    ap.add_argument("--num-threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--mask-threshold", type=float, default=0.5)
    ap.add_argument("--manhattan-threshold-deg", type=float, default=10.0)
    ap.add_argument("--method", choices=("mostly_manhattan", "douglas_peucker"), default="mostly_manhattan")
    ap.add_argument("--pose-refinement", choices=POSE_REFINEMENTS, default=DEFAULT_POSE_REFINEMENT,
                    help="sp2: the network's pose; sp2+align: then register the predicted floor boundaries "
                         f"(default {DEFAULT_POSE_REFINEMENT}; docs/pose_align.md); none: the pose guess is exact")
    ap.add_argument("--two-way", action="store_true",
                    help="a second network pass with B as the anchor; the layout comes from a top-down view twice "
                         "as wide, so big rooms are not cut at its edge (twice the network time)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from .checkpoint import CheckpointError
    from .inference import PSMNetEstimator

    if args.batch_size < 1:
        print("psmnet-infer: --batch-size must be >= 1", file=sys.stderr)
        return 2
    if not args.pairs.is_file():
        print(f"psmnet-infer: input file not found: {args.pairs}", file=sys.stderr)
        return 2
    try:
        est = PSMNetEstimator(
            args.checkpoint, device=args.device, manhattan_threshold_deg=args.manhattan_threshold_deg,
            mask_threshold=args.mask_threshold, polygon_method=args.method, num_threads=args.num_threads,
            pose_refinement=args.pose_refinement, two_way=args.two_way,
        )
    except (CheckpointError, FileNotFoundError, ValueError) as exc:
        print(f"psmnet-infer: {exc}", file=sys.stderr)
        return 2

    base = args.pairs.resolve().parent
    lines = args.pairs.read_text(encoding="utf-8").splitlines()
    out: List[Optional[str]] = [None] * len(lines)
    pending: List[Tuple[int, Any, Any, float]] = []  # (line index, id, prepared pair, decode ms)
    failed: set = set()

    def fail(idx: int, pid: Any, reason: str) -> None:
        out[idx] = json.dumps({"id": pid, "error": reason})
        failed.add(idx)

    def flush() -> None:
        if not pending:
            return
        try:
            results = est.run_prepared([p for _, _, p, _ in pending])
        except Exception as exc:  # noqa: BLE001 - a failing batch must not stop the run
            for idx, pid, _, _ in pending:
                fail(idx, pid, f"inference failed: {type(exc).__name__}: {exc}")
        else:
            for (idx, pid, _, dec_ms), res in zip(pending, results):
                res.timing_ms = {"decode_ms": dec_ms, **res.timing_ms, "total_ms": res.timing_ms["total_ms"] + dec_ms}
                out[idx] = json.dumps(res.to_json(pid))
        pending.clear()

    for idx, text in enumerate(tqdm(lines, desc="psmnet-infer", unit="pair", disable=args.no_progress)):
        pid = None
        try:
            if not text.strip():
                raise LineError("empty line")
            try:
                pid = json.loads(text).get("id")
            except (json.JSONDecodeError, AttributeError):
                pid = None
            pid, rec = parse_line(text, base)
            t0 = time.perf_counter()
            a = _read_image(rec["paths"]["anchor_image"], "anchor_image")
            b = _read_image(rec["paths"]["secondary_image"], "secondary_image")
            dec_ms = (time.perf_counter() - t0) * 1e3
            prepared = est.prepare(a, b, rec["pose"], rec["camera_height"])
        except (LineError, ValueError) as exc:
            fail(idx, pid, str(exc))
            continue
        pending.append((idx, pid, prepared, dec_ms))
        if len(pending) >= args.batch_size:
            flush()
    flush()
    _write_atomic(args.out, [line for line in out if line is not None])
    print(f"psmnet-infer: {len(lines) - len(failed)} pair(s) estimated, {len(failed)} error(s); wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
