"""2D rigid poses (x, y, yaw) and how they act on points (CONVENTIONS section 3).

A pose (x, y, yaw) is frame B expressed in frame A:  p_A = R(yaw) @ p_B + (x, y).
Poses are arrays of shape (..., 3); numpy and torch both work.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from .equirect import _atan2, _lib

Array = Any


def wrap_angle(a: Array) -> Array:
    """Wrap angles to (-pi, pi]."""
    xp = _lib(a)
    if xp is np and np.isscalar(a):
        a = float(a)
        w = a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))
        return math.pi if w == -math.pi else w
    w = a - 2.0 * math.pi * xp.floor((a + math.pi) / (2.0 * math.pi))
    return xp.where(w <= -math.pi, w + 2.0 * math.pi, w)


def rot2(yaw: Array) -> Array:
    """Rotation matrices (..., 2, 2) for angles ``yaw`` (CCW)."""
    xp = _lib(yaw)
    c, s = xp.cos(yaw), xp.sin(yaw)
    return xp.stack([xp.stack([c, -s], -1), xp.stack([s, c], -1)], -2)


def apply(pose: Array, points: Array) -> Array:
    """Map points (..., N, 2) from frame B to frame A with pose (..., 3) of B in A."""
    xp = _lib(points)
    pose = xp.asarray(pose) if xp is np else pose
    x, y, yaw = pose[..., 0:1], pose[..., 1:2], pose[..., 2:3]
    c, s = xp.cos(yaw), xp.sin(yaw)
    px, py = points[..., 0], points[..., 1]
    return xp.stack([c * px - s * py + x, s * px + c * py + y], -1)


def apply_inverse(pose: Array, points: Array) -> Array:
    """Map points (..., N, 2) from frame A to frame B: p_B = R(yaw)^T (p_A - t)."""
    xp = _lib(points)
    pose = xp.asarray(pose) if xp is np else pose
    x, y, yaw = pose[..., 0:1], pose[..., 1:2], pose[..., 2:3]
    c, s = xp.cos(yaw), xp.sin(yaw)
    dx, dy = points[..., 0] - x, points[..., 1] - y
    return xp.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def compose(a_b: Array, b_c: Array) -> Array:
    """Pose of C in A from the pose of B in A and of C in B."""
    xp = _lib(a_b)
    t = apply(a_b, b_c[..., None, 0:2])[..., 0, :]
    return xp.concatenate([t, wrap_angle(a_b[..., 2:3] + b_c[..., 2:3])], -1)


def invert(a_b: Array) -> Array:
    """Pose of A in B from the pose of B in A."""
    xp = _lib(a_b)
    zero = a_b[..., None, 0:2] * 0.0
    t = apply_inverse(a_b, zero)[..., 0, :]
    return xp.concatenate([t, wrap_angle(-a_b[..., 2:3])], -1)


def mirror_y(pose: Array) -> Array:
    """The pose of B in A (..., 3) with both frames mirrored left-right (y -> -y in each, as a panorama whose
    columns are flipped): (x, -y, -yaw). The yaw is not wrapped (-pi stays -pi)."""
    xp = _lib(pose)
    pose = xp.asarray(pose) if xp is np else pose
    return xp.stack([pose[..., 0], -pose[..., 1], -pose[..., 2]], -1)


def add_delta(guess: Array, delta: Array) -> Array:
    """Refined pose = guess + (dx, dy, dyaw), yaw wrapped (CONVENTIONS section 3)."""
    xp = _lib(guess)
    out = guess + delta
    return xp.concatenate([out[..., 0:2], wrap_angle(out[..., 2:3])], -1)


def pose_error(pred: Array, true: Array) -> tuple[Array, Array]:
    """Translation error (same unit as the poses) and absolute rotation error in degrees."""
    xp = _lib(pred)
    d = pred[..., 0:2] - true[..., 0:2]
    trans = xp.sqrt((d * d).sum(-1))
    rot = xp.abs(wrap_angle(pred[..., 2] - true[..., 2])) * (180.0 / math.pi)
    return trans, rot


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about +z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def quaternion_to_yaw_roll_pitch(x: float, y: float, z: float, w: float) -> tuple[float, float, float]:
    """Yaw, roll and pitch (radians, ZYX) of a quaternion; it need not be normalised."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion ({x}, {y}, {z}, {w}) has no valid rotation (norm {n})")
    x, y, z, w = x / n, y / n, z / n, w / n
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    return yaw, roll, pitch


def heading(points_xy: Array) -> Array:
    """Angle of 2D vectors (..., 2)."""
    return _atan2(points_xy[..., 1], points_xy[..., 0])
