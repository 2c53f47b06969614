"""Layout and pose metrics: 2D IoU, per-pixel layout depth and delta_i, pose errors, spatial overlap.

Polygons are (N, 2) arrays in one frame and one unit (metres or camera heights);
either orientation is accepted. Depth and delta_i follow DuLa-Net: the room is
the floor polygon extruded from the floor to the ceiling, seen from the camera
of the panorama whose frame the polygon is in (CONVENTIONS sections 1-2).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
from shapely.geometry import MultiPolygon, Polygon
from shapely.validation import make_valid

from ..geometry import equirect, pose2d

DELTA_THRESHOLDS = (1.25, 1.25 ** 2, 1.25 ** 3)


def _as_ring(poly) -> np.ndarray:
    p = np.asarray(poly, dtype=np.float64)
    if p.size == 0:
        return np.zeros((0, 2), np.float64)
    p = p.reshape(-1, 2)
    if len(p) > 1 and np.allclose(p[0], p[-1]):
        p = p[:-1]
    return p


def to_shape(poly) -> Optional[Polygon | MultiPolygon]:
    """A valid shapely area for a vertex array (self-intersections repaired), or None if it has no area."""
    if isinstance(poly, (Polygon, MultiPolygon)):
        shape = poly
    else:
        p = _as_ring(poly)
        if len(p) < 3 or not np.isfinite(p).all():
            return None
        shape = Polygon(p)
    if not shape.is_valid:
        fixed = make_valid(shape)
        # keep only the areal parts (make_valid may return lines and points too)
        parts = []
        for g in getattr(fixed, "geoms", [fixed]):
            if isinstance(g, Polygon):
                parts.append(g)
            elif isinstance(g, MultiPolygon):
                parts.extend(g.geoms)
        shape = MultiPolygon(parts).buffer(0) if parts else None
    if shape is None or shape.is_empty or shape.area <= 0:
        return None
    return shape


def iou_2d(a, b) -> float:
    """Intersection over union of two floor polygons (arrays (N, 2) or shapely); 0 if either has no area."""
    sa, sb = to_shape(a), to_shape(b)
    if sa is None or sb is None:
        return 0.0
    union = sa.union(sb).area
    return float(sa.intersection(sb).area / union) if union > 0 else 0.0


def spatial_overlap(layout_a, layout_b_in_a) -> float:
    """Spatial overlap of a pair: IoU of A's and B's visible layouts, both in A's frame (ZIND.md)."""
    return iou_2d(layout_a, layout_b_in_a)


def wall_distance(polygon, azimuth: np.ndarray) -> np.ndarray:
    """Horizontal distance from the origin to the first wall along each azimuth (inf where none is hit).

    Vectorised ray casting against every polygon edge. With the camera inside the
    polygon every azimuth hits a wall; outside it, the nearest wall in front is
    taken and azimuths that miss the polygon get inf.
    """
    p = _as_ring(polygon)
    phi = np.asarray(azimuth, dtype=np.float64)
    if len(p) < 3:
        return np.full(phi.shape, np.inf)
    a = p  # (E, 2) edge starts
    e = np.roll(p, -1, axis=0) - p  # (E, 2) edge vectors
    d = np.stack([np.cos(phi), np.sin(phi)], -1)[..., None, :]  # (..., 1, 2)
    den = d[..., 0] * e[:, 1] - d[..., 1] * e[:, 0]  # cross(d, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[:, 0] * e[:, 1] - a[:, 1] * e[:, 0]) / den  # cross(a, e) / cross(d, e)
        s = (a[:, 0] * d[..., 1] - a[:, 1] * d[..., 0]) / den  # cross(a, d) / cross(d, e)
    eps = 1e-12
    ok = (np.abs(den) > eps) & (t > eps) & (s >= -1e-9) & (s <= 1.0 + 1e-9)
    return np.where(ok, t, np.inf).min(axis=-1)


def layout_depth(polygon, camera_height: float, ceiling_height: float, width: int, height: int) -> np.ndarray:
    """Per-pixel depth (H, W) of the room seen in an equirectangular panorama.

    polygon:        floor polygon (N, 2) in this panorama's frame (camera at the origin).
    camera_height:  camera above the floor; ceiling_height: floor to ceiling (same unit).
    Each pixel's ray (CONVENTIONS 2) ends at the first of: the wall (horizontal
    distance d(phi) from :func:`wall_distance`), the floor plane z = -camera_height,
    the ceiling plane z = ceiling_height - camera_height. Depth is the distance
    along the ray. Azimuths that hit no wall (camera outside the polygon) and
    degenerate polygons give inf.
    """
    equirect.check_equirect_shape(width, height, "layout depth map")
    if not camera_height > 0 or not ceiling_height > camera_height:
        raise ValueError(
            f"layout_depth: need 0 < camera_height < ceiling_height, got {camera_height} and {ceiling_height}"
        )
    cols = np.arange(width, dtype=np.float64)
    rows = np.arange(height, dtype=np.float64)
    phi, _ = equirect.pixel_to_angles(cols, np.zeros_like(cols), width, height)
    _, eps = equirect.pixel_to_angles(np.zeros_like(rows), rows, width, height)
    d_wall = wall_distance(polygon, phi)  # (W,)
    up = ceiling_height - camera_height
    # horizontal distance at which the ray meets the floor (below the horizon) or ceiling (above)
    with np.errstate(divide="ignore"):
        d_plane = np.where(eps < 0, equirect.elevation_to_floor_distance(eps, camera_height), up / np.tan(eps))  # (H,)
    d_hit = np.minimum(d_plane[:, None], d_wall[None, :])  # (H, W)
    depth = d_hit / np.cos(eps)[:, None]
    depth[:, ~np.isfinite(d_wall)] = np.inf
    return depth


def delta_i(
    pred_poly,
    gt_poly,
    camera_height: float,
    ceiling_height: float,
    width: int = 256,
    height: int = 128,
) -> Tuple[float, float, float]:
    """DuLa-Net's depth accuracy: fractions of pixels with max(d/d_gt, d_gt/d) < 1.25, 1.25^2, 1.25^3.

    Both layouts are rendered with :func:`layout_depth` (same camera and ceiling
    heights) and compared over the pixels where both depths are finite; an empty
    or degenerate prediction scores (0, 0, 0).
    """
    dp = layout_depth(pred_poly, camera_height, ceiling_height, width, height)
    dg = layout_depth(gt_poly, camera_height, ceiling_height, width, height)
    valid = np.isfinite(dp) & np.isfinite(dg) & (dp > 0) & (dg > 0)
    if not valid.any():
        return 0.0, 0.0, 0.0
    ratio = np.maximum(dp[valid] / dg[valid], dg[valid] / dp[valid])
    return tuple(float(np.mean(ratio < t)) for t in DELTA_THRESHOLDS)  # type: ignore[return-value]


def pose_errors(pred, true) -> Tuple[float, float] | Tuple[np.ndarray, np.ndarray]:
    """Translation error (unit of the poses, metres in the public API) and rotation error in degrees.

    Poses (x, y, yaw) of shape (3,) give two floats; batches (..., 3) give arrays.
    """
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape[-1:] != (3,) or t.shape[-1:] != (3,):
        raise ValueError(f"pose_errors: poses must be (..., 3) x, y, yaw; got {p.shape} and {t.shape}")
    trans, rot = pose2d.pose_error(p, t)
    if np.ndim(trans) == 0:
        return float(trans), float(rot)
    return np.asarray(trans), np.asarray(rot)


__all__ = [
    "DELTA_THRESHOLDS",
    "delta_i",
    "iou_2d",
    "layout_depth",
    "pose_errors",
    "spatial_overlap",
    "to_shape",
    "wall_distance",
]
