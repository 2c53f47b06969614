"""Weights between two checkpoints of one model: (1 - alpha) x START + alpha x TUNED (batch-norm statistics too).

    python scripts/interpolate_weights.py psmnet_core/weights/psmnet_default.pt runs/psmnet_appearance/last.pt \
        --alpha 0.5 --out runs/soup/psmnet_a0.5.pt

TUNED must be a fine-tune of START (the same architecture, every tensor of the same shape); integer buffers
(batch norm's batch counter) are TUNED's. The config and metadata are TUNED's, with the interpolation noted.
Measured in docs/results.md ("Appearance randomisation", nearer the shipped weights).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from psmnet_core.checkpoint import load_checkpoint, save_checkpoint


def interpolate(start: dict, tuned: dict, alpha: float) -> dict:
    if start.keys() != tuned.keys():
        raise SystemExit(f"the checkpoints hold other tensors: {sorted(start.keys() ^ tuned.keys())[:5]}")
    out = {}
    for k, a in start.items():
        b = tuned[k]
        if a.shape != b.shape:
            raise SystemExit(f"{k}: shape {tuple(a.shape)} in START, {tuple(b.shape)} in TUNED")
        out[k] = ((1.0 - alpha) * a.double() + alpha * b.double()).to(b.dtype) if b.is_floating_point() else b
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("start", type=Path)
    ap.add_argument("tuned", type=Path)
    ap.add_argument("--alpha", type=float, required=True, help="share of TUNED (0: START, 1: TUNED)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    a, b = load_checkpoint(args.start), load_checkpoint(args.tuned)
    sd = interpolate(a.state_dict, b.state_dict, args.alpha)
    meta = {**b.metadata, "interpolated": {"start": str(args.start), "tuned": str(args.tuned), "alpha": args.alpha}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(args.out, b.config, sd, meta)
    print(args.out)


if __name__ == "__main__":
    main()
