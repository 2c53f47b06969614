"""The top-down (perspective floor) view of the anchor camera (CONVENTIONS section 5).

A virtual pinhole camera at A's centre looks straight down; its S x S image
covers the square [-e, e]^2 (camera-height units) with e = tan(FoV / 2).
Image up is +x (forward), image right is -y.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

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

    def widened(self, factor: int) -> "TopDownGrid":
        """A view ``factor`` times as wide with the same pixels, this one at its centre: pixel (r, c) here is
        pixel (r + o, c + o) there, o = ``widened_offset(factor)``."""
        self.widened_offset(factor)  # refuses a size the wider view cannot centre on whole pixels
        return TopDownGrid(self.size * factor, 2.0 * math.degrees(math.atan(factor * self.half_extent)))

    def widened_offset(self, factor: int) -> int:
        """Row (and column) of ``widened(factor)`` where this view's pixel 0 lies."""
        if factor < 1 or (factor - 1) * self.size % 2:
            raise ValueError(f"a top-down view of {self.size} pixels cannot be widened {factor} times around its "
                             "centre on whole pixels (factor >= 1, and (factor - 1) x size even)")
        return (factor - 1) * self.size // 2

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
        """Boolean (S, S) mask of a polygon given in camera-height units (pixel centres inside).

        Exact even-odd scanline fill at pixel centres (half-open on the upper side, so
        that polygons sharing an edge do not both claim its pixels). OpenCV's fillPoly
        would also fill pixels whose centres lie up to half a pixel outside.
        """
        s = self.size
        poly = np.asarray(polygon_units, dtype=np.float64).reshape(-1, 2)
        if len(poly) < 3 or not np.isfinite(poly).all():
            return np.zeros((s, s), bool)
        r0, c0 = self.floor_to_pixel(poly)
        r1, c1 = np.roll(r0, -1), np.roll(c0, -1)
        rows = np.arange(s, dtype=np.float64)[:, None]
        crosses = ((r0 <= rows) & (rows < r1)) | ((r1 <= rows) & (rows < r0))
        with np.errstate(divide="ignore", invalid="ignore"):
            cx = c0 + (rows - r0) * (c1 - c0) / (r1 - r0)
        cx = np.sort(np.where(crosses, cx, np.inf), axis=1)
        if cx.shape[1] % 2:
            cx = np.concatenate([cx, np.full((s, 1), np.inf)], 1)
        a, b = cx[:, 0::2], cx[:, 1::2]
        ok = np.isfinite(a) & np.isfinite(b)
        rr = np.broadcast_to(np.arange(s)[:, None], a.shape)[ok]
        start = np.clip(np.ceil(a[ok]), 0, s).astype(np.int64)
        end = np.clip(np.ceil(b[ok]), 0, s).astype(np.int64)
        diff = np.zeros((s, s + 1), np.int32)
        np.add.at(diff, (rr, start), 1)
        np.add.at(diff, (rr, end), -1)
        return np.cumsum(diff[:, :s], axis=1) > 0

    def mask_contour_to_floor(self, contour_rc: np.ndarray) -> np.ndarray:
        """(row, col) pixel coordinates (N, 2) of a contour to floor points in camera heights."""
        contour_rc = np.asarray(contour_rc, dtype=np.float64)
        return self.pixel_to_floor(contour_rc[..., 0], contour_rc[..., 1])
