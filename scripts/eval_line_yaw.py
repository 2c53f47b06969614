"""Accuracy of the yaw from wall lines (psmnet_core.pose.manhattan) on a ZInD tour, against the true relative pose.

    python scripts/eval_line_yaw.py                       # the shared sample tour, lines from 256 x 512
    python scripts/eval_line_yaw.py --height 128          # from the network's input size
    python scripts/eval_line_yaw.py --height 512 --width 1024

For every same-room pair: the error of the nearest of the four candidates (the yaw modulo 90 degrees);
with the paper's guesses (within 40 degrees) the estimator picks that candidate.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from psmnet_core.datasets.zind import index_tours, load_pano_image, pair_geometry
from psmnet_core.geometry import pose2d
from psmnet_core.pose.manhattan import ManhattanConfig, manhattan_yaw, relative_yaw_candidates


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zind", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "zind_sample_000"))
    ap.add_argument("--height", type=int, default=256, help="rows of the images the lines come from (default 256)")
    ap.add_argument("--width", type=int, default=ManhattanConfig().width, help="the line detector's working width")
    args = ap.parse_args(argv)
    idx = index_tours([Path(args.zind)])
    cfg = ManhattanConfig(width=args.width)
    cache, ms = {}, []

    def yaw_of(pano):
        if pano.image_path not in cache:
            img = load_pano_image(pano, args.height)
            t0 = time.perf_counter()
            cache[pano.image_path] = manhattan_yaw(img, cfg)
            ms.append((time.perf_counter() - t0) * 1e3)
        return cache[pano.image_path]

    errors, unanswered = [], 0
    for pair in idx.pairs:
        cand = relative_yaw_candidates(yaw_of(pair.a), yaw_of(pair.b))
        if cand is None:
            unanswered += 1
            continue
        true_yaw = pair_geometry(pair)["pose"][2]
        errors.append(math.degrees(float(np.abs(pose2d.wrap_angle(cand - true_yaw)).min())))
    if not errors:
        print("no pair answered", file=sys.stderr)
        return 1
    e = np.array(errors)
    print(f"{len(idx.pairs)} pairs, lines from {2 * args.height} x {args.height} at working width {args.width}: "
          f"{unanswered} without an answer; yaw error modulo 90 deg: median {np.median(e):.2f}, "
          f"90th percentile {np.percentile(e, 90):.2f}, worst {e.max():.2f}, under 3 deg {np.mean(e < 3):.0%}; "
          f"{np.median(ms):.0f} ms a panorama (median of {len(ms)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
