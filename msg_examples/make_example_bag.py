#!/usr/bin/env python3
"""Make the example bag: a few synthetic panorama pairs with noisy pose guesses and their ground truth.

    python msg_examples/make_example_bag.py [--out msg_examples/example_bag] [--pairs 5] [--width 1024]

Writes an mcap bag (JPEG CompressedImage on /anchor/image/compressed and /secondary/image/compressed,
PoseStamped on /pose_guess, ground truth on /ground_truth/pose and /ground_truth/layout) and
ground_truth.json beside it (true pose, joint layout in metres, camera and ceiling heights, overlap).
The guess is the true pose plus the paper's noise: |t| ~ U(0, 1 m), yaw ~ U(-40, 40 deg).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # run from a source checkout without installing

from psmnet_core.synth import SynthConfig, make_pair  # noqa: E402
from psmnet_ros.example_bag import BagLayout, BagPair, paper_style_guess, write_pair_bag  # noqa: E402


def _arr(a) -> list:
    return [[round(float(x), 6), round(float(y), 6)] for x, y in np.asarray(a).reshape(-1, 2)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=HERE / "example_bag")
    p.add_argument("--pairs", type=int, default=5)
    p.add_argument("--width", type=int, default=1024, help="panorama width (height = width / 2)")
    p.add_argument("--seed", type=int, default=20220619, help="first scene seed (scene i uses seed + i)")
    p.add_argument("--camera-height", type=float, default=1.5, help="one rig height for every pair (m)")
    p.add_argument("--max-trans", type=float, default=1.0, help="largest guess translation error (m)")
    p.add_argument("--max-rot-deg", type=float, default=40.0, help="largest guess rotation error (deg)")
    p.add_argument("--jpeg-quality", type=int, default=90)
    args = p.parse_args(argv)

    cfg = SynthConfig(camera_height_range=(args.camera_height, args.camera_height))
    rng = np.random.default_rng(args.seed)
    pairs = []
    for i in tqdm(range(args.pairs), desc="rendering pairs"):
        sp = make_pair(args.seed + i, width=args.width, config=cfg)
        guess = paper_style_guess(sp.pose, rng, args.max_trans, args.max_rot_deg)
        truth = {
            "seed": int(sp.seed),
            "pose_true": {"x": float(sp.pose[0]), "y": float(sp.pose[1]), "yaw": float(sp.pose[2])},
            "ceiling_height": float(sp.ceiling_height),
            "joint_layout": _arr(sp.joint_layout),
            "layout_anchor": _arr(sp.layout_anchor),
            "layout_secondary": _arr(sp.layout_secondary),
            "overlap": float(sp.overlap),
            "covisibility": float(sp.covisibility),
            "stratum": sp.stratum,
        }
        pairs.append(BagPair(sp.anchor_rgb, sp.secondary_rgb, guess, camera_height=float(sp.camera_height),
                             truth=truth))
    layout = BagLayout(compressed=True, jpeg_quality=args.jpeg_quality,
                       extra={"width": args.width, "height": args.width // 2, "seed": args.seed,
                              "noise": {"max_translation_m": args.max_trans, "max_rotation_deg": args.max_rot_deg},
                              "ceiling_height": float(np.mean([bp.truth["ceiling_height"] for bp in pairs]))})
    out = write_pair_bag(args.out, pairs, layout)
    size = sum(f.stat().st_size for f in out.iterdir())
    print(f"wrote {out} ({args.pairs} pairs, {size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
