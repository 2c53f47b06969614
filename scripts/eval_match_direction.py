"""How well feature matches give the direction of the translation between two real panoramas, the rotation known.

    python scripts/eval_match_direction.py [--zind ../shared/data/zind_sample_000] [--height 512] [--features 4000]

For every same-room pair of a ZInD tour: SIFT keypoints on both panoramas (OpenCV), matched with Lowe's ratio
test and a mutual check; each match's rays r_A and R r_B (R: the true relative yaw) and the translation t are
coplanar, t . (r_A x R r_B) = 0, so with both cameras at one height each match fixes the direction of t modulo
180 degrees. A kernel vote (1 degree) over all matches gives the direction; its confidence is the vote's peak
over the best peak more than 10 degrees away. Prints the error of the voted direction against the true one
per part of the tour's split and for confidence levels. Measurement only (docs/results.md): the estimator does
not use it.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from psmnet_core.datasets.zind import index_tours, load_pano_image, pair_geometry
from psmnet_core.datasets.zind_split import split_pairs
from psmnet_core.geometry.equirect import pixel_to_ray


def _features(img: np.ndarray, sift) -> tuple:
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    kp, des = sift.detectAndCompute(gray, None)
    pts = np.array([k.pt for k in kp], np.float64).reshape(-1, 2)
    return pixel_to_ray(pts[:, 0], pts[:, 1], gray.shape[1], gray.shape[0]), des


def voted_direction(rays_a: np.ndarray, rays_b: np.ndarray, yaw: float) -> tuple:
    """(direction of t in [0, pi), confidence) from matched rays, B's rotated into A by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    rb = rays_b @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    n = np.cross(rays_a, rb)[:, :2]
    theta = np.arctan2(-n[:, 0], n[:, 1]) % np.pi
    grid = np.linspace(0.0, np.pi, 720, endpoint=False)
    d = np.abs((grid[:, None] - theta[None] + np.pi / 2) % np.pi - np.pi / 2)
    score = np.exp(-0.5 * (d / math.radians(1.0)) ** 2).sum(1)
    best = grid[int(np.argmax(score))]
    away = np.abs((grid - best + np.pi / 2) % np.pi - np.pi / 2) > math.radians(10.0)
    return float(best), float(score.max() / max(score[away].max(), 1e-9))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zind", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "zind_sample_000"))
    ap.add_argument("--height", type=int, default=512, help="rows of the panoramas the features come from")
    ap.add_argument("--features", type=int, default=4000, help="SIFT keypoints per panorama")
    ap.add_argument("--ratio", type=float, default=0.9, help="Lowe's ratio test")
    args = ap.parse_args(argv)
    idx = index_tours([Path(args.zind)])
    part = {i: k for k, v in split_pairs(idx.pairs).items() for i in v}
    sift = cv2.SIFT_create(nfeatures=args.features)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    cache: dict = {}

    def feats(pano):
        if pano.image_path not in cache:
            cache[pano.image_path] = _features(load_pano_image(pano, args.height), sift)
        return cache[pano.image_path]

    rows = []
    for i, pair in enumerate(idx.pairs):
        tx, ty, yaw = pair_geometry(pair)["pose"]
        (ra, da), (rb, db) = feats(pair.a), feats(pair.b)
        back = {m.queryIdx: m.trainIdx for m in matcher.match(db, da)}
        good = [m[0] for m in matcher.knnMatch(da, db, k=2)
                if len(m) == 2 and m[0].distance < args.ratio * m[1].distance and back.get(m[0].trainIdx) == m[0].queryIdx]
        if len(good) < 5:
            rows.append((part[i], 90.0, 0.0))
            continue
        ia = np.array([m.queryIdx for m in good])
        ib = np.array([m.trainIdx for m in good])
        theta, conf = voted_direction(ra[ia], rb[ib], yaw)
        err = abs((theta - math.atan2(ty, tx) % np.pi + np.pi / 2) % np.pi - np.pi / 2)
        rows.append((part[i], math.degrees(err), conf))
    err = np.array([r[1] for r in rows])
    conf = np.array([r[2] for r in rows])
    for p in ("select", "report", "across"):
        e = np.array([r[1] for r in rows if r[0] == p])
        print(f"{p:7s} {len(e):3d} pairs: median direction error {np.median(e):5.1f} deg, under 3 deg {np.mean(e < 3):.0%}")
    print(f"all     {len(err):3d} pairs: median {np.median(err):.1f} deg, under 3 deg {np.mean(err < 3):.0%}")
    for c in (1.5, 2.0, 3.0):
        sel = conf >= c
        if sel.any():
            print(f"confidence >= {c}: {sel.mean():.0%} of pairs, median error {np.median(err[sel]):.2f} deg, "
                  f"90th percentile {np.percentile(err[sel], 90):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
