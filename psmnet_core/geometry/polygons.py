"""Polygon helpers every part shares: vertex arrays, orientation, the largest part of a shape, unions.

One owner for these (the datasets, the post-processing and the evaluation call them); shapely does
the set operations.
"""
from __future__ import annotations

from typing import Any, List, Optional

import numpy as np
from shapely.geometry import MultiPolygon, Polygon


def as_polygon_array(points: Any, what: str = "polygon") -> np.ndarray:
    """(N, 2) float64 array, the closing vertex dropped when repeated; raises ValueError on bad shapes."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 2))
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{what}: expected a list of [x, y] vertices, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: vertices must be finite")
    if len(arr) > 1 and np.allclose(arr[0], arr[-1]):
        arr = arr[:-1]
    return arr


def signed_area(poly: np.ndarray) -> float:
    """Shoelace area of a ring (N, 2); positive when counter-clockwise (x right, y up)."""
    p = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
    if len(p) < 3:
        return 0.0
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def ccw(poly: np.ndarray) -> np.ndarray:
    """The polygon with counter-clockwise vertex order (sources differ: ZInD visible layouts are CW)."""
    poly = as_polygon_array(poly)
    if len(poly) >= 3 and signed_area(poly) < 0:
        return poly[::-1].copy()
    return poly


def largest_polygon(geom: Any) -> Optional[Polygon]:
    """The polygon of largest area in a shapely geometry (polygons inside collections too), or None when it
    holds no polygon of positive area."""
    if geom is None or geom.is_empty:
        return None
    if isinstance(geom, Polygon):
        return geom
    polys: List[Polygon] = []
    if isinstance(geom, MultiPolygon):
        polys = list(geom.geoms)
    elif hasattr(geom, "geoms"):
        for g in geom.geoms:
            if isinstance(g, Polygon):
                polys.append(g)
            elif isinstance(g, MultiPolygon):
                polys.extend(g.geoms)
    polys = [g for g in polys if g.area > 0]
    return max(polys, key=lambda g: g.area) if polys else None


def polygon_union(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Union of two polygons as one CCW polygon (the largest part when they do not touch; holes dropped)."""
    pa, pb = Polygon(a).buffer(0), Polygon(b).buffer(0)
    poly = largest_polygon(pa.union(pb))
    if poly is not None:
        # unions of (near-)identical outlines carry repeated and collinear vertices
        poly = largest_polygon(poly.simplify(1e-6, preserve_topology=True))
    if poly is None:
        return np.zeros((0, 2))
    return ccw(np.asarray(poly.exterior.coords)[:-1])
