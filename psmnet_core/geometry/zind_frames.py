"""ZInD local / global frames <-> our pano frame (CONVENTIONS section 6).

ZInD's local 2D frame is left-handed (x to the left of the centre column, y along
it); our pano frame is right-handed (x forward, y left). All lengths here are in
camera-height units unless a name says metres.
"""
from __future__ import annotations

import math
from typing import Mapping, Optional

import numpy as np

from . import pose2d


def zind_local_to_pano(points: np.ndarray) -> np.ndarray:
    """ZInD local (xz, yz) points (..., 2) to pano-frame (x, y): a swap of the axes."""
    p = np.asarray(points, dtype=np.float64)
    return p[..., ::-1].copy()


def pano_to_zind_local(points: np.ndarray) -> np.ndarray:
    """Inverse of :func:`zind_local_to_pano` (the swap is its own inverse)."""
    return zind_local_to_pano(points)


def _rccw(theta_rad: float) -> np.ndarray:
    return pose2d.rot2(np.float64(theta_rad))


def zind_local_to_global(points: np.ndarray, transform: Mapping) -> np.ndarray:
    """ZInD local points to the floor's global frame: g = s * Rccw(theta) @ p + t."""
    s = float(transform["scale"])
    t = np.asarray(transform["translation"], dtype=np.float64)
    r = _rccw(math.radians(float(transform["rotation"])))
    return s * (np.asarray(points, dtype=np.float64) @ r.T) + t


def zind_global_to_local(points: np.ndarray, transform: Mapping) -> np.ndarray:
    s = float(transform["scale"])
    t = np.asarray(transform["translation"], dtype=np.float64)
    r = _rccw(math.radians(float(transform["rotation"])))
    return ((np.asarray(points, dtype=np.float64) - t) @ r) / s


def zind_relative_pose(transform_a: Mapping, transform_b: Mapping) -> np.ndarray:
    """Pose (x, y, yaw) of panorama B in A's pano frame, in A's camera-height units."""
    s = float(transform_a["scale"])
    theta_a = float(transform_a["rotation"])
    theta_b = float(transform_b["rotation"])
    t_a = np.asarray(transform_a["translation"], dtype=np.float64)
    t_b = np.asarray(transform_b["translation"], dtype=np.float64)
    t_rel = _rccw(math.radians(-theta_a)) @ (t_b - t_a) / s
    yaw = -math.radians(theta_b - theta_a)
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    if yaw == -math.pi:
        yaw = math.pi
    return np.array([t_rel[1], t_rel[0], yaw])


def metres_per_unit(transform: Mapping, scale_meters_per_coordinate: Optional[float]) -> Optional[float]:
    """Metres per camera-height unit, or None when the tour has no metric scale."""
    if scale_meters_per_coordinate is None:
        return None
    return float(transform["scale"]) * float(scale_meters_per_coordinate)


def pano_pose_to_zind_transform(pose: np.ndarray, scale: float, reference: Optional[Mapping] = None) -> dict:
    """A ``floor_plan_transformation`` that places a pano at ``pose`` (x, y, yaw) in the reference pano's frame.

    Used to write ZInD-format tours of synthetic scenes. With no reference the pose
    is taken relative to a reference pano at the global origin with rotation 0.
    The result inverts :func:`zind_relative_pose`.
    """
    ref = reference or {"translation": [0.0, 0.0], "rotation": 0.0, "scale": scale}
    theta_a = float(ref["rotation"])
    t_a = np.asarray(ref["translation"], dtype=np.float64)
    x, y, yaw = (float(v) for v in pose)
    t_rel = np.array([y, x])  # back to ZInD's (x, y) order
    # the pose is in the reference pano's camera-height units, so its own scale maps it to global units
    t_b = _rccw(math.radians(theta_a)) @ (t_rel * float(ref["scale"])) + t_a
    theta_b = theta_a - math.degrees(yaw)
    return {"translation": [float(t_b[0]), float(t_b[1])], "rotation": float(theta_b), "scale": float(scale)}
