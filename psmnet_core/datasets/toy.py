"""A tiny analytic pair source: two cameras in a textured box room, rendered by ray casting.

Independent of the synthetic-scene generator on purpose: tests of the loaders,
the augmentations and the training loop use it as a fast, exactly known scene
(the room is convex, so each camera sees the whole floor: visible layouts =
joint layout = the room). Kind ``toy`` in training configs.

The box-room ray caster here (:func:`cast_box_room`, :func:`render_box_room`) is the one the
geometry demo and the model tests render their analytic rooms with, each with a shading of its own.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import numpy as np

from ..geometry import equirect, pose2d
from ..geometry.topdown import TopDownGrid
from .augment import AugmentConfig
from .base import PairDataset
from .common import PairRecord, ccw


# A room as (x0, x1, y0, y1): the axis-aligned rectangle [x0, x1] x [y0, y1] of its frame.
Box = Tuple[float, float, float, float]


@dataclass(frozen=True)
class BoxRoomRays:
    """Where the ray of each pixel (H, W) of an equirectangular camera inside a box room meets the room.

    Angles and directions are in the room's frame; lengths in the unit of the box. ``wall_*`` hold
    for every pixel (the wall its azimuth faces); ``floor_xy`` is meaningful where ``floor``.
    """

    phi: np.ndarray  # azimuth, CCW from the room's +x
    eps: np.ndarray  # elevation
    dx: np.ndarray  # horizontal unit direction of the ray
    dy: np.ndarray
    wall_distance: np.ndarray  # horizontal distance to the wall
    wall: np.ndarray  # which wall: 0 x = x1, 1 x = x0, 2 y = y1, 3 y = y0
    wall_z: np.ndarray  # height above the floor where the ray's vertical plane meets that wall
    wall_xy: np.ndarray  # (H, W, 2) that point of the wall
    floor_xy: np.ndarray  # (H, W, 2) the floor point the ray would meet
    floor: np.ndarray  # bool: the ray meets the floor first
    ceiling: np.ndarray  # bool: the ray meets the ceiling first

    @property
    def walls(self) -> np.ndarray:
        return ~self.floor & ~self.ceiling


def cast_box_room(box: Box, pose: np.ndarray, height: int, ceiling: float, camera_height: float = 1.0,
                  offset: Tuple[float, float] = (0.0, 0.0)) -> BoxRoomRays:
    """Cast the rays of an H x 2H panorama taken at ``pose`` = (x, y, yaw) inside ``box``.

    ``ceiling`` is the floor-to-ceiling height and ``camera_height`` the camera's height above the
    floor, both in the box's unit. ``offset`` (columns, rows) moves the sample inside each pixel
    (supersampling). Pixels follow CONVENTIONS 2 through ``geometry.equirect``.
    """
    width = 2 * height
    ii, jj = equirect.pixel_grid(width, height)
    phi_cam, eps = equirect.pixel_to_angles(ii + offset[0], jj + offset[1], width, height)
    phi = phi_cam + pose[2]
    dx, dy = np.cos(phi), np.sin(phi)
    x0, x1, y0, y1 = box
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 0, (x1 - pose[0]) / dx, (x0 - pose[0]) / dx)
        ty = np.where(dy > 0, (y1 - pose[1]) / dy, (y0 - pose[1]) / dy)
        tx = np.where(np.isfinite(tx) & (tx > 0), tx, np.inf)
        ty = np.where(np.isfinite(ty) & (ty > 0), ty, np.inf)
        t_wall = np.minimum(tx, ty)
        z = np.tan(eps) * t_wall  # height of the wall hit relative to the camera
        d_floor = equirect.elevation_to_floor_distance(eps, camera_height)
    return BoxRoomRays(
        phi=phi, eps=eps, dx=dx, dy=dy, wall_distance=t_wall,
        wall=np.where(tx < ty, np.where(dx > 0, 0, 1), np.where(dy > 0, 2, 3)),
        wall_z=z + camera_height,
        wall_xy=np.stack([pose[0] + t_wall * dx, pose[1] + t_wall * dy], -1),
        floor_xy=np.stack([pose[0] + d_floor * dx, pose[1] + d_floor * dy], -1),
        floor=z < -camera_height,
        ceiling=z > ceiling - camera_height,
    )


def render_box_room(box: Box, pose: np.ndarray, height: int, ceiling: float,
                    shade: Callable[[BoxRoomRays], np.ndarray], camera_height: float = 1.0,
                    supersample: int = 1) -> np.ndarray:
    """Float RGB (H, 2H, 3) of a box room: ``shade`` colours the rays of :func:`cast_box_room`, averaged
    over ``supersample`` x ``supersample`` samples per pixel."""
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5 if supersample > 1 else np.zeros(1)
    acc = np.zeros((height, 2 * height, 3))
    for dj in offs:
        for di in offs:
            acc += shade(cast_box_room(box, pose, height, ceiling, camera_height, (di, dj)))
    return acc / supersample**2


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Float RGB in [0, 1] to uint8, rounded."""
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _floor_colour(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    checker = ((np.floor(x / 0.5) + np.floor(y / 0.5)) % 2).astype(np.float64)
    r = 0.35 + 0.35 * checker + 0.15 * np.sin(1.3 * x)
    g = 0.30 + 0.25 * checker + 0.15 * np.cos(0.9 * y)
    b = 0.25 + 0.10 * checker + 0.10 * np.sin(0.7 * (x + y))
    return np.stack([r, g, b], -1)


_WALL_COLOURS = np.array([[0.75, 0.55, 0.45], [0.45, 0.6, 0.75], [0.6, 0.75, 0.5], [0.8, 0.75, 0.5]])


def _toy_shade(rays: BoxRoomRays, ceiling: float) -> np.ndarray:
    """Checkered floor, plain ceiling, one colour per wall with diagonal stripes, darker low down."""
    img = np.zeros(rays.floor.shape + (3,))
    floor, wall = rays.floor, rays.walls
    img[floor] = _floor_colour(rays.floor_xy[..., 0][floor], rays.floor_xy[..., 1][floor])
    img[rays.ceiling] = 0.92
    hx, hy = rays.wall_xy[..., 0], rays.wall_xy[..., 1]
    stripe = 0.85 + 0.15 * (np.floor((hx + hy) / 0.3) % 2)
    img[wall] = _WALL_COLOURS[rays.wall[wall]] * stripe[wall][:, None] * (0.8 + 0.2 * (rays.wall_z[wall] / ceiling))[:, None]
    return img


def render_toy_view(room: np.ndarray, position: np.ndarray, yaw: float, cam_h: float, ceiling: float,
                    height: int) -> np.ndarray:
    """Equirect RGB (H, 2H) uint8 of a camera at ``position`` (world, m) with heading ``yaw`` in the toy
    room ``room`` = [[x0, y0], [x1, y1]] (m)."""
    (x0, y0), (x1, y1) = room
    pose = np.array([position[0], position[1], yaw])
    return to_uint8(render_box_room((x0, x1, y0, y1), pose, height, ceiling,
                                    lambda rays: _toy_shade(rays, ceiling), camera_height=cam_h))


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
    a_img = render_toy_view(room, pa, float(ya), cam_h, ceiling, height)
    b_img = render_toy_view(room, pb, float(yb), cam_h, ceiling, height)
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
