"""A tiny analytic pair source: two cameras in a textured box room, rendered by ray casting.

Independent of the synthetic-scene generator on purpose: tests of the loaders,
the augmentations and the training loop use it as a fast, exactly known scene
(the room is convex, so each camera sees the whole floor: visible layouts =
joint layout = the room). Kind ``toy`` in training configs.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from ..geometry import equirect, pose2d
from ..geometry.topdown import TopDownGrid
from .augment import AugmentConfig
from .base import PairDataset
from .common import PairRecord, ccw


def _floor_colour(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    checker = ((np.floor(x / 0.5) + np.floor(y / 0.5)) % 2).astype(np.float64)
    r = 0.35 + 0.35 * checker + 0.15 * np.sin(1.3 * x)
    g = 0.30 + 0.25 * checker + 0.15 * np.cos(0.9 * y)
    b = 0.25 + 0.10 * checker + 0.10 * np.sin(0.7 * (x + y))
    return np.stack([r, g, b], -1)


def render_box_room(room: np.ndarray, position: np.ndarray, yaw: float, cam_h: float, ceiling: float,
                    height: int) -> np.ndarray:
    """Equirect RGB (H, 2H) uint8 of a camera at ``position`` (world, m) with heading ``yaw``."""
    width = 2 * height
    ii, jj = equirect.pixel_grid(width, height)
    phi, eps = equirect.pixel_to_angles(ii, jj, width, height)
    phw = phi + yaw
    dx, dy = np.cos(phw), np.sin(phw)
    (x0, y0), (x1, y1) = room
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 0, (x1 - position[0]) / dx, (x0 - position[0]) / dx)
        ty = np.where(dy > 0, (y1 - position[1]) / dy, (y0 - position[1]) / dy)
    tx = np.where(np.isfinite(tx) & (tx > 0), tx, np.inf)
    ty = np.where(np.isfinite(ty) & (ty > 0), ty, np.inf)
    t_wall = np.minimum(tx, ty)
    wall_id = np.where(tx < ty, np.where(dx > 0, 0, 1), np.where(dy > 0, 2, 3))
    z = np.tan(eps) * t_wall
    img = np.zeros((height, width, 3))
    floor = z < -cam_h
    ceil = z > ceiling - cam_h
    wall = ~floor & ~ceil
    d = equirect.elevation_to_floor_distance(eps[floor], cam_h)
    fx, fy = position[0] + d * dx[floor], position[1] + d * dy[floor]
    img[floor] = _floor_colour(fx, fy)
    img[ceil] = 0.92
    base = np.array([[0.75, 0.55, 0.45], [0.45, 0.6, 0.75], [0.6, 0.75, 0.5], [0.8, 0.75, 0.5]])
    hx = position[0] + t_wall * dx
    hy = position[1] + t_wall * dy
    stripe = 0.85 + 0.15 * (np.floor((hx + hy) / 0.3) % 2)
    img[wall] = base[wall_id[wall]] * stripe[wall][:, None] * (0.8 + 0.2 * ((z[wall] + cam_h) / ceiling))[:, None]
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def toy_pair(seed: int, height: int = 64) -> PairRecord:
    """A deterministic pair from ``seed``: box room 3-6 m a side, cameras 0.4 m or more from the walls."""
    rng = np.random.default_rng([int(seed), 4242])
    wx, wy = rng.uniform(3.0, 6.0, size=2)
    room = np.array([[-wx / 2, -wy / 2], [wx / 2, wy / 2]])
    cam_h = float(rng.uniform(1.3, 1.6))
    ceiling = float(rng.uniform(2.4, 2.9))
    margin = 0.4
    pa = rng.uniform(room[0] + margin, room[1] - margin)
    pb = rng.uniform(room[0] + margin, room[1] - margin)
    ya, yb = rng.uniform(-math.pi, math.pi, size=2)
    a_img = render_box_room(room, pa, float(ya), cam_h, ceiling, height)
    b_img = render_box_room(room, pb, float(yb), cam_h, ceiling, height)
    corners = np.array([[room[0, 0], room[0, 1]], [room[1, 0], room[0, 1]], [room[1, 0], room[1, 1]], [room[0, 0], room[1, 1]]])
    world_a = np.array([pa[0], pa[1], ya])
    world_b = np.array([pb[0], pb[1], yb])
    pose_m = pose2d.compose(pose2d.invert(world_a), world_b)
    lay_a = pose2d.apply_inverse(world_a, corners) / cam_h
    lay_b = pose2d.apply_inverse(world_b, corners) / cam_h
    return PairRecord(
        id=f"toy_{int(seed)}",
        anchor_rgb=a_img,
        secondary_rgb=b_img,
        pose=np.array([pose_m[0] / cam_h, pose_m[1] / cam_h, pose_m[2]]),
        layout_anchor=ccw(lay_a),
        layout_secondary=ccw(lay_b),
        joint_layout=ccw(lay_a),
        camera_height=cam_h,
        ceiling_height=ceiling / cam_h,
        overlap=1.0,
        covisibility=1.0,
    )


class ToyPairDataset(PairDataset):
    """``length`` toy pairs, index i from seed ``base_seed + i``."""

    def __init__(self, height: int, grid: TopDownGrid, length: int = 64, base_seed: int = 0,
                 augment: Optional[AugmentConfig] = None, seed: int = 0):
        super().__init__(height, grid, augment, seed)
        self.length, self.base_seed = int(length), int(base_seed)

    def __len__(self) -> int:
        return self.length

    def record(self, index: int) -> PairRecord:
        return toy_pair(self.base_seed + index, self.height)
