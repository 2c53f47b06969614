"""Big rooms with and without two-way fusion, drawn from above (docs/img/two_way_big_rooms.png).

For the ZInD pairs whose joint layout reaches past A's top-down view, PSMNet runs with the true
pose kept as given, once in one pass and once with two-way fusion; the pairs where two-way gains
most are drawn: the true joint layout, both predictions and the edge of A's view. Only polygons
and camera positions are drawn, no panorama pixels.

    python scripts/draw_two_way.py --data ../shared/data/zind_sample_000 [--out docs/img/two_way_big_rooms.png] [--pairs 3]
"""
from __future__ import annotations

import argparse
import os
import re

import numpy as np
import torch

from psmnet_core.layout import metrics
from psmnet_core import viz
from psmnet_core.datasets.zind import ZindPairDataset
from psmnet_core.inference import PSMNetEstimator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a ZInD tour or folder of tours")
    ap.add_argument("--out", default=os.path.join("docs", "img", "two_way_big_rooms.png"))
    ap.add_argument("--pairs", type=int, default=3, help="pairs to draw (those where two-way gains most)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    one = PSMNetEstimator(pose_refinement="none", two_way=False)
    two = PSMNetEstimator(pose_refinement="none", two_way=True)
    ds = ZindPairDataset(args.data, one.cfg.equi_height, one.grid)
    e = one.grid.half_extent
    found = []
    for i in range(len(ds)):
        rec = ds.record(i)
        if np.abs(rec.joint_layout).max() <= e:  # the layout fits A's view: two-way changes little
            continue
        h = float(rec.camera_height)
        pose_m = np.array([rec.pose[0] * h, rec.pose[1] * h, rec.pose[2]])
        r1 = one.estimate(rec.anchor_rgb, rec.secondary_rgb, pose_m, h)
        r2 = two.estimate(rec.anchor_rgb, rec.secondary_rgb, pose_m, h)
        gt = rec.joint_layout * h
        found.append((metrics.iou_2d(r2.layout, gt) - metrics.iou_2d(r1.layout, gt), rec.id, gt, r1.layout, r2.layout, pose_m, h))
    if not found:
        raise SystemExit(f"draw_two_way: no pair under {args.data} has a joint layout past A's top-down view")
    found.sort(key=lambda f: -f[0])
    tiles = []
    for gain, pid, gt, l1, l2, pose_m, h in found[: args.pairs]:
        view = e * h * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
        short = " / ".join(re.findall(r"pano_\d+", pid)) or pid[-24:]
        title = f"{short}: one pass {100 * metrics.iou_2d(l1, gt):.0f} %, two-way {100 * metrics.iou_2d(l2, gt):.0f} %"
        print(f"{pid}: one pass {100 * metrics.iou_2d(l1, gt):.1f} %, two-way {100 * metrics.iou_2d(l2, gt):.1f} %")
        tiles.append(viz.plot_topdown(None, [("A's top-down view", view, (170, 170, 170)),
                                             ("truth", gt, (0, 0, 0)),
                                             ("one pass", l1, (230, 60, 60)),
                                             ("two-way", l2, (40, 110, 240))],
                                      [("A", np.zeros(3)), ("B", pose_m)], size=520, title=title))
    viz.write_png(args.out, np.hstack(tiles))
    print(f"wrote {args.out}: {len(found)} pairs past A's view, drawn {min(args.pairs, len(found))}; "
          f"mean gain {100 * np.mean([f[0] for f in found]):+.1f} points")


if __name__ == "__main__":
    main()
