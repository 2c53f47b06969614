"""Pictures of the pairs an evaluation scores worst (``psmnet-eval --pictures N``).

One row per pair: a top-down plot in metres (ground truth, PSMNet with the true and with the noisy
pose, the single-view union with the true pose; camera B where it is and where PSMNet put it) beside
both panoramas, one above the other, with the ground-truth joint layout and PSMNet's noisy-pose layout drawn on them, each
through the true pose. Failures are easier to see than to read from a table: floor called beyond a
doorway, a sunlit floor patch called wall, a pose refined into the wrong room corner.
"""
from __future__ import annotations

import math
from typing import Any, List, Mapping, Sequence

import cv2
import numpy as np

from .datasets.augment import units_per_metre_at
from .geometry import pose2d
from .viz import draw_layout_on_pano, label, plot_topdown

GREEN, BLUE, MAGENTA, ORANGE = (30, 170, 30), (40, 90, 230), (220, 30, 200), (240, 140, 0)
WORST_BY = "psmnet/noisy/mostly_manhattan/iou"  # the product's case: a rough pose guess
PANO_SCALE = 3  # panoramas are drawn this many times the model's input size


def worst_pairs(per_pair: Sequence[Mapping[str, Any]], n: int, key: str = WORST_BY) -> List[int]:
    """Indices of the ``n`` pairs with the lowest ``key`` (pairs without a finite value are left out)."""
    scored = [(float(r[key]), i) for i, r in enumerate(per_pair) if key in r and math.isfinite(float(r[key]))]
    return [i for _, i in sorted(scored)[: max(0, int(n))]]


def _pano(tensor) -> np.ndarray:
    img = (np.clip(tensor.permute(1, 2, 0).numpy(), 0.0, 1.0) * 255.0).round().astype(np.uint8)
    return cv2.resize(img, (img.shape[1] * PANO_SCALE, img.shape[0] * PANO_SCALE), interpolation=cv2.INTER_CUBIC)


def pair_picture(item: Mapping[str, Any], layouts: Mapping[str, Any], scores: Mapping[str, Any]) -> np.ndarray:
    """The picture row (RGB) of one pair: ``item`` is the dataset's item, ``layouts`` the pair's entry of
    ``evaluate(..., keep_layouts=True)["layouts"]`` (camera-height units, A's frame), ``scores`` its per-pair row."""
    a, b = _pano(item["anchor"]), _pano(item["secondary"])
    h_m = 1.0 / units_per_metre_at(float(item["camera_height"]))  # metres per camera height, as psmnet-eval's pose errors
    ceiling = float(item["ceiling_height"])
    ceiling = ceiling if math.isfinite(ceiling) and ceiling > 1.0 else None
    true = np.asarray(layouts["pose_true"], np.float64)
    empty = np.zeros((0, 2))

    def get(key: str) -> np.ndarray:
        return np.asarray(layouts.get(key, empty), np.float64).reshape(-1, 2)

    def in_b(poly: np.ndarray) -> np.ndarray:
        return pose2d.apply_inverse(true, poly) if len(poly) else poly

    gt, noisy = get("joint"), get("psmnet/noisy")
    for poly, colour in ((gt, GREEN), (noisy, MAGENTA)):
        a = draw_layout_on_pano(a, poly, 1.0, ceiling, color=colour, thickness=2)
        b = draw_layout_on_pano(b, in_b(poly), 1.0, ceiling, color=colour, thickness=2)
    label(a, f"anchor  {item['id']}")
    label(b, "secondary (layouts through the true pose)")

    def pct(key: str) -> str:
        v = scores.get(key, float("nan"))
        return "-" if not math.isfinite(float(v)) else f"{100.0 * float(v):.0f}%"

    metres = np.array([h_m, h_m, 1.0])
    cams = [("A", np.zeros(3)), ("B", true * metres)]
    if "pose_refined/noisy" in layouts:
        cams.append(("B refined", np.asarray(layouts["pose_refined/noisy"], np.float64) * metres))
    top = plot_topdown(None, [
        ("ground truth", gt * h_m, GREEN),
        (f"PSMNet, true pose {pct('psmnet/gt/mostly_manhattan/iou')}", get("psmnet/gt") * h_m, BLUE),
        (f"PSMNet, noisy pose {pct('psmnet/noisy/mostly_manhattan/iou')}", noisy * h_m, MAGENTA),
        (f"union, true pose {pct('union/gt/mostly_manhattan/iou')}", get("union/gt") * h_m, ORANGE),
    ], cams, size=a.shape[0] + b.shape[0])
    return np.concatenate([top, np.concatenate([a, b], 0)], 1)


def worst_pairs_picture(dataset, res: Mapping[str, Any], n: int) -> np.ndarray:
    """The rows of the ``n`` pairs PSMNet scores worst with the noisy pose, stacked (RGB)."""
    layouts = res.get("layouts")
    if layouts is None:
        raise ValueError("worst_pairs_picture needs evaluate(..., keep_layouts=True)")
    picks = worst_pairs(res["per_pair"], n)
    if not picks:
        raise ValueError("no pair has a PSMNet noisy-pose IoU to rank by")
    rows = [pair_picture(dataset[i], layouts[i], res["per_pair"][i]) for i in picks]
    return np.concatenate(rows, 0)


__all__ = ["worst_pairs", "pair_picture", "worst_pairs_picture", "WORST_BY"]
