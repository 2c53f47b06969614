"""Contact sheet of synthetic pairs with their visible layouts drawn on them (docs/img/synth_contact_sheet.png).

Each row: anchor panorama | secondary panorama | top-down plan (room footprint, both
visible layouts, joint layout, cameras). Floor seen through an opening, outside the layout,
is outlined in magenta. Only synthetic data is drawn.

    python scripts/make_contact_sheet.py [--out docs/img/synth_contact_sheet.png] [--seeds 0 1 2 ...]
"""
from __future__ import annotations

import argparse
import os

import cv2
import numpy as np

from psmnet_core import viz
from psmnet_core.geometry import pose2d
from psmnet_core.synth import make_pair
from psmnet_core.synth.render import FLOOR_BEYOND

DEFAULT_SEEDS = [3, 14, 25, 36, 47, 58, 69, 80]


def _label(img: np.ndarray, text: str) -> None:
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)


def _outline_beyond(img: np.ndarray, surface: np.ndarray) -> None:
    contours, _ = cv2.findContours((surface == FLOOR_BEYOND).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, (255, 0, 255), 1, cv2.LINE_AA)


def row(seed: int, width: int) -> np.ndarray:
    p = make_pair(seed, width)
    h = width // 2
    a = viz.draw_layout_on_pano(p.anchor_rgb, p.layout_anchor, p.camera_height, p.ceiling_height,
                                color=(0, 255, 0), thickness=2)
    b = viz.draw_layout_on_pano(p.secondary_rgb, p.layout_secondary, p.camera_height, p.ceiling_height,
                                color=(255, 200, 0), thickness=2)
    _outline_beyond(a, p.surface_anchor)
    _outline_beyond(b, p.surface_secondary)
    _label(a, f"seed {seed}  anchor  {p.stratum} overlap {p.overlap:.2f}")
    _label(b, f"secondary  covis {p.covisibility:.2f}")
    plan = viz.plot_topdown(None, [("room", p.footprint, (150, 150, 150)),
                                   ("joint", p.joint_layout, (255, 80, 80)),
                                   ("A", p.layout_anchor, (0, 200, 0)),
                                   ("B", pose2d.apply(p.pose, p.layout_secondary), (230, 170, 0))],
                            [("A", np.zeros(3)), ("B", p.pose)])
    plan = cv2.resize(plan, (h, h), interpolation=cv2.INTER_AREA)
    return np.hstack([a, b, plan])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=os.path.join("docs", "img", "synth_contact_sheet.png"))
    ap.add_argument("--seeds", type=int, nargs="*", default=DEFAULT_SEEDS)
    ap.add_argument("--width", type=int, default=560, help="panorama width in the sheet")
    ap.add_argument("--max-mb", type=float, default=1.45, help="size budget of the PNG")
    args = ap.parse_args()
    sheet = np.vstack([row(s, args.width) for s in args.seeds])
    # keep the PNG small: drop low bits (sensor noise) until it fits the size budget
    for mask in (0xFF, 0xFC, 0xF8, 0xF0):
        small = sheet & np.uint8(mask)
        ok, buf = cv2.imencode(".png", small)
        if ok and len(buf) < args.max_mb * 1e6:
            break
    viz.write_png(args.out, small)
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]}, {os.path.getsize(args.out) / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
