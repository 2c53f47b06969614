"""Draw the ground truth of ZInD pairs on their panoramas (check a loader and the frames by eye).

    python -m psmnet_core.datasets.overlay --data TOUR_DIR --out zind_gt_overlay.png [--pairs 3]

Each row is one pair: the anchor with its ``layout_visible`` (green) and the joint
layout of the pair (yellow, the union of both visible layouts in the anchor frame),
then the secondary with its own ``layout_visible`` (green) and the secondary's layout
mapped through the ground-truth pose into the anchor (magenta, drawn on the anchor):
green and magenta agree where both panoramas see the same walls. Works for real ZInD
tours and for ZInD-format synthetic tours (``psmnet-synth --format zind``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional

import cv2
import numpy as np

from ..viz import write_png
from .zind import index_tours, load_pano_image, pair_geometry, tour_dirs

GREEN, YELLOW, MAGENTA = (40, 230, 40), (255, 220, 0), (255, 40, 255)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (min(out.shape[1], 9 * len(text) + 10), 22), (0, 0, 0), -1)
    cv2.putText(out, text, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def overlay_pairs(data: Path, pairs: int = 3, height: int = 256, first: int = 0) -> np.ndarray:
    """The picture (RGB) for ``pairs`` pairs of the tour(s), spread over the tour's pairs."""
    from ..viz import draw_layout_on_pano

    idx = index_tours(tour_dirs(data))
    if not idx.pairs:
        raise ValueError(f"{data}: no pairs with layout_visible")
    picks = np.linspace(first, len(idx.pairs) - 1, num=min(pairs, len(idx.pairs))).round().astype(int)
    rows: List[np.ndarray] = []
    for k in picks:
        pair = idx.pairs[int(k)]
        g = pair_geometry(pair)
        ceil = g["ceiling_height"] if np.isfinite(g["ceiling_height"]) else 1.7
        a = load_pano_image(pair.a, height)
        b = load_pano_image(pair.b, height)
        a = draw_layout_on_pano(a, g["joint_layout"], 1.0, ceil, color=YELLOW, thickness=1, corners=False)
        a = draw_layout_on_pano(a, g["layout_secondary_in_anchor"], 1.0, ceil, color=MAGENTA, thickness=1, corners=False)
        a = draw_layout_on_pano(a, g["layout_anchor"], 1.0, ceil, color=GREEN, thickness=2)
        b = draw_layout_on_pano(b, g["layout_secondary"], 1.0, ceil, color=GREEN, thickness=2)
        rows.append(np.concatenate([_label(a, f"anchor {pair.a.stem}"), _label(b, f"secondary {pair.b.stem}")], 1))
    return np.concatenate(rows, 0)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description="Draw ZInD ground-truth layouts on the panoramas of some pairs.")
    p.add_argument("--data", required=True, help="a ZInD tour folder (or a folder of tours)")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--pairs", type=int, default=3)
    p.add_argument("--height", type=int, default=256, help="panorama height in the picture")
    a = p.parse_args(argv)
    try:
        img = overlay_pairs(Path(a.data), a.pairs, a.height)
    except (FileNotFoundError, ValueError) as exc:
        print(f"overlay: {exc}", file=sys.stderr)
        return 2
    write_png(a.out, img)
    print(f"wrote {a.out} ({img.shape[1]}x{img.shape[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
