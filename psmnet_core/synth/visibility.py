"""Visible layouts: the floor area a camera sees, bounded by full-height walls.

The visibility polygon is exact up to a 1e-7 rad angular offset: rays are cast at
every wall endpoint's azimuth (and just either side of it); between two such
azimuths the nearest wall does not change, so joining the hit points in azimuth
order traces the visible region's boundary exactly.

Full-height walls (the room boundary and partitions) occlude. Furniture, kitchen
islands, half walls and headers above openings do not change the layout (as in
ZInD, whose layouts are drawn on the walls behind furniture).
"""
from __future__ import annotations

import math
from typing import Tuple

import numpy as np
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

_ANGLE_EPS = 1e-7


def ray_segment_distances(origin: np.ndarray, azimuth: np.ndarray, segments: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Distance along each horizontal ray (R,) from ``origin`` (2,) to the nearest segment (S, 4).

    Returns (distance (R,), index of the segment hit (R,)); inf / -1 where a ray hits nothing.
    """
    d = np.stack([np.cos(azimuth), np.sin(azimuth)], -1)  # (R, 2)
    a = segments[:, :2] - origin  # (S, 2)
    e = segments[:, 2:4] - segments[:, :2]  # (S, 2)
    # origin + t d = a + s e  ->  t d - s e = a ; Cramer's rule
    den = d[:, None, 0] * (-e[None, :, 1]) - d[:, None, 1] * (-e[None, :, 0])  # (R, S)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 0] * (-e[None, :, 1]) - a[None, :, 1] * (-e[None, :, 0])) / den
        s = (d[:, None, 0] * a[None, :, 1] - d[:, None, 1] * a[None, :, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t > 1e-9) & (s >= -1e-9) & (s <= 1.0 + 1e-9)
    t = np.where(ok, t, np.inf)
    idx = np.argmin(t, axis=1)
    dist = t[np.arange(len(azimuth)), idx]
    return dist, np.where(np.isfinite(dist), idx, -1)


def visibility_polygon(origin: np.ndarray, segments: np.ndarray, min_rays: int = 64) -> Polygon:
    """Region of the plane visible from ``origin`` among opaque ``segments`` (S, 4); CCW shapely polygon.

    ``origin`` must lie strictly inside a closed ring of segments (it does for a camera in a room).
    """
    origin = np.asarray(origin, dtype=np.float64)
    ends = segments.reshape(-1, 2) - origin
    ang = np.arctan2(ends[:, 1], ends[:, 0])
    crit = np.concatenate([ang - _ANGLE_EPS, ang, ang + _ANGLE_EPS,
                           np.linspace(-math.pi, math.pi, min_rays, endpoint=False)])
    crit = np.unique(np.mod(crit + math.pi, 2 * math.pi) - math.pi)
    dist, _ = ray_segment_distances(origin, crit, segments)
    if not np.all(np.isfinite(dist)):
        raise ValueError(f"point {origin.tolist()} is not enclosed by the walls (a ray escaped)")
    pts = origin + np.stack([np.cos(crit), np.sin(crit)], -1) * dist[:, None]
    poly = Polygon(pts)
    if not poly.is_valid:
        poly = poly.buffer(0)
        if poly.geom_type == "MultiPolygon":
            poly = max(poly.geoms, key=lambda g: g.area)
    poly = poly.simplify(1e-6, preserve_topology=True)
    return orient(Polygon(poly.exterior), 1.0)


def polygon_array(poly: Polygon) -> np.ndarray:
    """(N, 2) CCW vertices without the closing repeat."""
    poly = orient(poly, 1.0)
    xy = np.asarray(poly.exterior.coords, dtype=np.float64)[:-1]
    # drop vertices within a micrometre of their predecessor (the ring is closed implicitly)
    keep = np.linalg.norm(xy - np.roll(xy, 1, axis=0), axis=1) > 1e-6
    return xy[keep].copy() if keep.sum() >= 3 else xy.copy()


def spatial_overlap(a: Polygon, b: Polygon) -> float:
    """IoU of two visible layouts in one frame."""
    union = a.union(b).area
    return float(a.intersection(b).area / union) if union > 0 else 0.0


def covisibility(a: Polygon, b: Polygon) -> float:
    """Mean over the two cameras of the share of its visible floor area that the other camera also sees."""
    inter = a.intersection(b).area
    if a.area <= 0 or b.area <= 0:
        return 0.0
    return float(0.5 * (inter / a.area + inter / b.area))


def floor_mask_among_walls(origin: np.ndarray, yaw: float, segments: np.ndarray, width: int) -> np.ndarray:
    """(H, W) bool equirect floor mask of a camera at ``origin`` (camera-height units, heading ``yaw``) among wall
    segments (S, 4): a pixel sees floor when its floor point is nearer than the first wall in its column."""
    from ..geometry import equirect

    hgt = width // 2
    i = np.arange(width, dtype=np.float64)
    j = np.arange(hgt, dtype=np.float64)
    phi, _ = equirect.pixel_to_angles(i, np.zeros_like(i), width, hgt)
    _, eps = equirect.pixel_to_angles(np.zeros_like(j), j, width, hgt)
    d_wall, _ = ray_segment_distances(np.asarray(origin, dtype=np.float64), phi + yaw, segments)
    with np.errstate(divide="ignore"):
        d_floor = np.where(eps < 0, equirect.elevation_to_floor_distance(eps), np.inf)
    return (eps < 0)[:, None] & (d_floor[:, None] < d_wall[None, :])
