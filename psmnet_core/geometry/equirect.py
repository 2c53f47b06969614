"""Equirectangular pixels <-> angles <-> rays <-> floor points (CONVENTIONS section 2).

This module owns these formulas; everything else calls it. Every function is
batched (any leading shape) and works on numpy arrays and torch tensors alike.

Pano frame: x forward (centre column), y left, z up. Distances are in whatever
unit ``h`` (the camera height) is given in; pass ``h=1`` for camera-height units.
"""
from __future__ import annotations

import math
from typing import Any, Tuple

import numpy as np

try:  # torch is optional for the pure-numpy users of this module
    import torch
except ImportError:  # pragma: no cover - torch is a hard dependency of the package
    torch = None

Array = Any  # np.ndarray or torch.Tensor


def _lib(x: Array):
    """The array library (numpy or torch) that ``x`` belongs to."""
    if torch is not None and isinstance(x, torch.Tensor):
        return torch
    return np


def _atan2(y: Array, x: Array) -> Array:
    return torch.atan2(y, x) if _lib(y) is torch else np.arctan2(y, x)


def pixel_to_uv(i: Array, j: Array, width: int, height: int) -> Tuple[Array, Array]:
    """Column ``i`` and row ``j`` (0-based, may be fractional) to texture coordinates of pixel centres."""
    return (i + 0.5) / width, (j + 0.5) / height


def uv_to_pixel(u: Array, v: Array, width: int, height: int) -> Tuple[Array, Array]:
    """Inverse of :func:`pixel_to_uv`."""
    return u * width - 0.5, v * height - 0.5


def uv_to_angles(u: Array, v: Array) -> Tuple[Array, Array]:
    """Texture coordinates to (azimuth phi, elevation eps) in radians."""
    return (0.5 - u) * (2.0 * math.pi), (0.5 - v) * math.pi


def angles_to_uv(phi: Array, eps: Array) -> Tuple[Array, Array]:
    """(azimuth, elevation) to texture coordinates; u is wrapped to [0, 1)."""
    u = 0.5 - phi / (2.0 * math.pi)
    u = u - _lib(u).floor(u)
    return u, 0.5 - eps / math.pi


def pixel_to_angles(i: Array, j: Array, width: int, height: int) -> Tuple[Array, Array]:
    return uv_to_angles(*pixel_to_uv(i, j, width, height))


def angles_to_pixel(phi: Array, eps: Array, width: int, height: int) -> Tuple[Array, Array]:
    return uv_to_pixel(*angles_to_uv(phi, eps), width, height)


def angles_to_ray(phi: Array, eps: Array) -> Array:
    """Unit ray (..., 3) for azimuth and elevation."""
    xp = _lib(phi)
    ce = xp.cos(eps)
    return xp.stack([ce * xp.cos(phi), ce * xp.sin(phi), xp.sin(eps)], -1)


def ray_to_angles(ray: Array) -> Tuple[Array, Array]:
    """Azimuth and elevation of rays (..., 3); rays need not be unit length."""
    xp = _lib(ray)
    x, y, z = ray[..., 0], ray[..., 1], ray[..., 2]
    horiz = xp.sqrt(x * x + y * y)
    return _atan2(y, x), _atan2(z, horiz)


def pixel_to_ray(i: Array, j: Array, width: int, height: int) -> Array:
    return angles_to_ray(*pixel_to_angles(i, j, width, height))


def ray_to_pixel(ray: Array, width: int, height: int) -> Tuple[Array, Array]:
    return angles_to_pixel(*ray_to_angles(ray), width, height)


def elevation_to_floor_distance(eps: Array, h: float | Array = 1.0) -> Array:
    """Horizontal distance to the floor point seen at elevation ``eps`` < 0 (inf/negative above the horizon)."""
    return h / _lib(eps).tan(-eps)


def floor_distance_to_elevation(d: Array, h: float | Array = 1.0) -> Array:
    """Elevation of the floor point at horizontal distance ``d`` for a camera at height ``h``."""
    return -_atan2(h + 0.0 * d, d)


def pixel_to_floor(i: Array, j: Array, width: int, height: int, h: float | Array = 1.0) -> Array:
    """Floor point (..., 2) seen by a pixel below the horizon, for camera height ``h``.

    Pixels at or above the horizon have no floor point; their result is not finite
    or lies behind the camera, so callers mask them with ``eps < 0`` first.
    """
    xp = _lib(i)
    phi, eps = pixel_to_angles(i, j, width, height)
    d = elevation_to_floor_distance(eps, h)
    return xp.stack([d * xp.cos(phi), d * xp.sin(phi)], -1)


def floor_to_angles(points: Array, h: float | Array = 1.0) -> Tuple[Array, Array]:
    """Azimuth and elevation of floor points (..., 2) seen from a camera at height ``h``."""
    xp = _lib(points)
    x, y = points[..., 0], points[..., 1]
    d2 = x * x + y * y
    # The camera's own foot point (d = 0) has a well-defined value (phi = 0, eps = -pi/2) but sqrt and
    # atan2 have NaN gradients there; substitute a harmless point inside the where so gradients stay finite.
    at_foot = d2 == 0
    x_safe = xp.where(at_foot, xp.ones_like(x), x)
    y_safe = xp.where(at_foot, xp.zeros_like(y), y)
    d = xp.where(at_foot, xp.zeros_like(d2), xp.sqrt(xp.where(at_foot, xp.ones_like(d2), d2)))
    return _atan2(y_safe, x_safe), floor_distance_to_elevation(d, h)


def floor_to_uv(points: Array, h: float | Array = 1.0) -> Tuple[Array, Array]:
    return angles_to_uv(*floor_to_angles(points, h))


def floor_to_pixel(points: Array, width: int, height: int, h: float | Array = 1.0) -> Tuple[Array, Array]:
    """Pixel (column, row) of floor points (..., 2) for camera height ``h``."""
    return uv_to_pixel(*floor_to_uv(points, h), width, height)


def height_to_elevation(d: Array, z: float | Array) -> Array:
    """Elevation of a point at horizontal distance ``d`` and height ``z`` relative to the camera."""
    return _atan2(z + 0.0 * d, d)


def roll_to_yaw(columns: float, width: int) -> float:
    """Yaw (radians, CCW) of a pano frame after ``np.roll(image, columns, axis=1)``, relative to before.

    Rolling right by k columns shows each direction k columns further right, i.e. at an
    azimuth 2 pi k / W smaller: the new frame is the old one turned by +2 pi k / W.
    """
    return 2.0 * math.pi * columns / width


def pixel_grid(width: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
    """Column and row index arrays (H, W) of an equirectangular image."""
    jj, ii = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    return ii, jj


def check_equirect_shape(width: int, height: int, what: str = "image") -> None:
    """Raise ValueError unless ``width == 2 * height`` (the 2:1 equirectangular aspect)."""
    if width != 2 * height or height <= 0:
        raise ValueError(
            f"{what} is {width}x{height} (WxH); an equirectangular panorama must have width = 2 x height"
        )
