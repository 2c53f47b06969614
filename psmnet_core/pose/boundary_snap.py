"""The floor boundary at the image's own resolution: each column's boundary moved to the nearest strong edge.

The network sees 128 x 256 panoramas, where one row is 1.4 degrees: for a wall 2 camera heights away that is
about a tenth of its range, and the registration's translation inherits it. The camera's image, usually
512 x 1024 or larger, still holds the floor-wall line sharply. Per column of the predicted boundary, the row
with the strongest vertical intensity change within ``radius_deg`` of it (weighted by a Gaussian prior of
``prior_deg`` around the prediction, so that a nearer edge wins over a stronger far one) becomes the boundary,
to a fraction of a row. Measured on the real tour's `select` half and the synthetic validation pairs
(docs/pose_align.md, "The boundary at the image's resolution").
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import cv2
import numpy as np

from ..geometry import equirect

# rows of the edge map: the image is reduced to this height first (an image no larger is used as it is)
EDGE_HEIGHT = 512
EDGE_BLUR_PX = 1.5  # Gaussian blur of the luminance before the vertical gradient, in EDGE_HEIGHT rows


def edge_map(rgb: np.ndarray, height: int = EDGE_HEIGHT) -> np.ndarray:
    """(H, 2H) float32 strength of the vertical intensity change of one RGB panorama (uint8 or float in [0, 1]),
    reduced to ``height`` rows first when larger."""
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"edge map: expected an (H, W, 3) RGB panorama, got shape {img.shape}")
    equirect.check_equirect_shape(img.shape[1], img.shape[0], "edge map image")
    if img.dtype != np.uint8:
        img = (np.clip(img.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if img.shape[0] > height:
        img = cv2.resize(img, (2 * height, height), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY).astype(np.float32)
    blur = EDGE_BLUR_PX * img.shape[0] / EDGE_HEIGHT
    if blur > 0.3:
        grey = cv2.GaussianBlur(grey, (0, 0), blur, borderType=cv2.BORDER_REPLICATE)
    return np.abs(cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3))


def snap_ranges(columns: np.ndarray, ranges: np.ndarray, width: int, edges: np.ndarray, radius_deg: float,
                prior_deg: float, prob: Optional[np.ndarray] = None, band: Tuple[float, float] = (0.0, 1.0)
                ) -> np.ndarray:
    """The floor ranges (camera heights) of boundary points in ``columns`` of a ``width``-column equirect
    probability, each moved to the strongest edge of ``edges`` (:func:`edge_map`, any size) within
    ``radius_deg`` of its elevation, weighted by a Gaussian of ``prior_deg``; the window's rows outside the lower
    half (and outside ``band``) are left out, and a point that finds no edge there keeps its range (the strongest
    row may be the window's end, where an edge just outside it rises). ``prob``: the (H, ``width``) floor
    probability the boundary came from; an edge is then taken only where it lies within ``band``, the rows
    where the network is unsure, not where it is sure of floor or of wall."""
    ranges = np.asarray(ranges, np.float64)
    cols = np.asarray(columns, np.int64)
    if len(cols) == 0 or radius_deg <= 0:
        return ranges.copy()
    hgt, wdt = edges.shape
    el = -np.arctan(1.0 / ranges)
    _, row = equirect.angles_to_pixel(np.zeros_like(el), el, wdt, hgt)
    rad = max(1, int(round(math.radians(radius_deg) / math.pi * hgt)))
    sig = max(math.radians(prior_deg) / math.pi * hgt, 1e-3)
    offs = np.arange(-rad, rad + 1)
    rr = np.rint(row).astype(np.int64)[:, None] + offs[None]  # (N, K)
    inside = (rr > hgt // 2) & (rr < hgt)
    if prob is not None:
        ph = prob.shape[0]
        # the window's rows in the probability's rows, through their elevation
        _, eps = equirect.pixel_to_angles(np.zeros(rr.shape), np.clip(rr, 0, hgt - 1).astype(np.float64), wdt, hgt)
        _, y = equirect.angles_to_pixel(np.zeros(rr.shape), eps, width, ph)
        y = np.clip(y, 0, ph - 1)
        y0 = np.floor(y).astype(np.int64)
        y1 = np.minimum(y0 + 1, ph - 1)
        t = y - y0
        pv = (1 - t) * prob[y0, cols[:, None]] + t * prob[y1, cols[:, None]]
        inside &= (pv >= band[0]) & (pv <= band[1])
    # the strength of each window row over the image columns of the boundary column (any image width)
    strip = edges if wdt == width else cv2.resize(edges, (width, hgt), interpolation=cv2.INTER_AREA)
    g = strip[np.clip(rr, 0, hgt - 1), cols[:, None]] * np.exp(-0.5 * ((rr - row[:, None]) / sig) ** 2)
    g = np.where(inside, g, -1.0)
    k = np.argmax(g, 1)
    n = np.arange(len(cols))
    best = g[n, k]
    # a parabola through the peak and its neighbours places it between rows
    km, kp = np.clip(k - 1, 0, len(offs) - 1), np.clip(k + 1, 0, len(offs) - 1)
    gm, gp = g[n, km], g[n, kp]
    den = gm - 2.0 * best + gp
    interior = (k > 0) & (k < len(offs) - 1) & (gm >= 0) & (gp >= 0) & (den < 0)
    off = np.where(interior, 0.5 * (gm - gp) / np.where(den < 0, den, -1.0), 0.0)
    r_new = rr[n, k] + off
    _, e_new = equirect.pixel_to_angles(cols.astype(np.float64), r_new, width, hgt)
    ok = (best > 0) & (e_new < -1e-3)
    return np.where(ok, 1.0 / np.tan(-np.minimum(e_new, -1e-3)), ranges)


def pair_edge_maps(anchor_rgb: np.ndarray, secondary_rgb: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Both views' edge maps."""
    return edge_map(anchor_rgb), edge_map(secondary_rgb)


__all__ = ["EDGE_HEIGHT", "edge_map", "snap_ranges", "pair_edge_maps"]
