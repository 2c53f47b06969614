"""The top-down (perspective floor) view of the anchor camera (CONVENTIONS section 5).

A virtual pinhole camera at A's centre looks straight down; its S x S image
covers the square [-e, e]^2 (camera-height units) with e = tan(FoV / 2).
Image up is +x (forward), image right is -y.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .equirect import _lib

Array = Any


@dataclass(frozen=True)
class TopDownGrid:
    """Size in pixels and field of view in degrees of the top-down view."""

    size: int = 512
    fov_deg: float = 160.0

    def __post_init__(self) -> None:
        if self.size <= 0:
            raise ValueError(f"top-down size must be positive, got {self.size}")
        if not 0.0 < self.fov_deg < 180.0:
            raise ValueError(f"top-down field of view must be in (0, 180) degrees, got {self.fov_deg}")

    @property
    def half_extent(self) -> float:
        """Half side of the covered square, in camera heights."""
        return math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def pixel_size(self) -> float:
        """Side of one pixel, in camera heights."""
        return 2.0 * self.half_extent / self.size

    def pixel_to_floor(self, r: Array, c: Array) -> Array:
        """Pixel (row r, column c), fractional allowed, to floor points (..., 2) in camera heights."""
        xp = _lib(r)
        e, s = self.half_extent, self.size
        x = (1.0 - 2.0 * (r + 0.5) / s) * e
        y = (1.0 - 2.0 * (c + 0.5) / s) * e
        return xp.stack([x, y], -1)

    def floor_to_pixel(self, points: Array) -> tuple[Array, Array]:
        """Floor points (..., 2) in camera heights to fractional (row, column)."""
        e, s = self.half_extent, self.size
        r = (1.0 - points[..., 0] / e) * s / 2.0 - 0.5
        c = (1.0 - points[..., 1] / e) * s / 2.0 - 0.5
        return r, c

    def floor_points(self) -> np.ndarray:
        """Floor point of every pixel centre, shape (S, S, 2), camera heights."""
        rr, cc = np.meshgrid(np.arange(self.size, dtype=np.float64), np.arange(self.size, dtype=np.float64), indexing="ij")
        return self.pixel_to_floor(rr, cc)

    def rasterize(self, polygon_units: np.ndarray) -> np.ndarray:
        """Boolean (S, S) mask of a polygon given in camera-height units (pixel centres inside)."""
        mask = np.zeros((self.size, self.size), np.uint8)
        poly = np.asarray(polygon_units, dtype=np.float64).reshape(-1, 2)
        if len(poly) < 3:
            return mask.astype(bool)
        r, c = self.floor_to_pixel(poly)
        # fillPoly works on pixel-corner integer coordinates with sub-pixel shift bits
        shift = 8
        pts = np.stack([c, r], -1) * (1 << shift)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=shift)
        return mask.astype(bool)

    def mask_contour_to_floor(self, contour_rc: np.ndarray) -> np.ndarray:
        """(row, col) pixel coordinates (N, 2) of a contour to floor points in camera heights."""
        contour_rc = np.asarray(contour_rc, dtype=np.float64)
        return self.pixel_to_floor(contour_rc[..., 0], contour_rc[..., 1])
