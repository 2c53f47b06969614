"""An analytic two-view scene for the model tests: a textured box room cast by ``datasets.toy.cast_box_room``.

The room is the axis-aligned rectangle [x0, x1] x [y0, y1] of the anchor frame
(camera-height units, floor z = -1, ceiling z = +ceiling). Both cameras see the
whole (convex) room, so the joint visible layout is the rectangle itself.
"""
from __future__ import annotations

import numpy as np
import torch

from psmnet_core.datasets import toy
from psmnet_core.geometry import equirect, pose2d
from psmnet_core.geometry.topdown import TopDownGrid


def _shade(rays: toy.BoxRoomRays) -> np.ndarray:
    """Checkered floor, white ceiling, blue x walls and green y walls with stripes, the far sides darker."""
    img = np.zeros(rays.floor.shape + (3,))
    floor, ceil = rays.floor, rays.ceiling
    fx, fy = rays.floor_xy[..., 0], rays.floor_xy[..., 1]
    hx, hy = rays.wall_xy[..., 0], rays.wall_xy[..., 1]
    checker = ((np.floor(fx * 2) + np.floor(fy * 2)) % 2)[..., None]
    img[floor] = (np.array([0.55, 0.35, 0.2]) + 0.25 * checker[floor])
    img[ceil] = 0.92
    wall_x = rays.walls & (rays.wall <= 1)
    wall_y = rays.walls & (rays.wall >= 2)
    stripe_x = (0.5 + 0.4 * np.sin(hy * 6.0 + 1.0 * np.sign(rays.dx)))[..., None]
    stripe_y = (0.5 + 0.4 * np.sin(hx * 5.0 + 2.0 * np.sign(rays.dy)))[..., None]
    img[wall_x] = (np.array([0.2, 0.5, 0.8]) * stripe_x + 0.1)[wall_x] * np.where(rays.dx > 0, 1.0, 0.7)[wall_x, None]
    img[wall_y] = (np.array([0.3, 0.75, 0.35]) * stripe_y + 0.1)[wall_y] * np.where(rays.dy > 0, 1.0, 0.7)[wall_y, None]
    return img


def render_box_view(rect, pose, height: int, ceiling: float = 1.8):
    """RGB float (H, 2H, 3) in [0, 1] and floor mask (H, 2H) of the room seen by a camera at ``pose`` (in A).

    ``ceiling`` is the ceiling's height above the cameras (camera heights)."""
    rays = toy.cast_box_room(rect, pose, height, ceiling + 1.0)
    return np.clip(_shade(rays), 0, 1).astype(np.float32), rays.floor


def box_pair(seed: int, height: int, grid: TopDownGrid):
    """One pair as model-ready tensors (batch of 1): images, masks, true pose, and the room rectangle."""
    rng = np.random.default_rng(seed)
    rect = (-rng.uniform(1.5, 3.0), rng.uniform(1.5, 3.0), -rng.uniform(1.5, 3.0), rng.uniform(1.5, 3.0))
    pose = np.array([rng.uniform(0.3, 0.7) * rect[1], rng.uniform(0.3, 0.7) * rect[3], rng.uniform(-1.0, 1.0)])
    img_a, floor_a = render_box_view(rect, np.zeros(3), height)
    img_b, floor_b = render_box_view(rect, pose, height)
    poly = np.array([[rect[0], rect[2]], [rect[1], rect[2]], [rect[1], rect[3]], [rect[0], rect[3]]])
    td = grid.rasterize(poly)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    return {
        "anchor": t(img_a).permute(2, 0, 1)[None],
        "secondary": t(img_b).permute(2, 0, 1)[None],
        "equi_mask_anchor": t(floor_a)[None, None],
        "equi_mask_secondary": t(floor_b)[None, None],
        "topdown_mask": t(td)[None, None],
        "pose_true": t(pose)[None],
        "rect": rect,
    }


def test_box_room_floor_mask_matches_the_floor_formula():
    """The rendered floor mask is where the pixel's floor point lies inside the room (anchor at the origin)."""
    rect = (-2.0, 2.5, -1.5, 3.0)
    h = 32
    _, floor = render_box_view(rect, np.zeros(3), h)
    ii, jj = equirect.pixel_grid(2 * h, h)
    _, eps = equirect.pixel_to_angles(ii, jj, 2 * h, h)
    pts = equirect.pixel_to_floor(ii, jj, 2 * h, h)
    inside = (eps < 0) & (pts[..., 0] > rect[0]) & (pts[..., 0] < rect[1]) & (pts[..., 1] > rect[2]) & (pts[..., 1] < rect[3])
    assert (floor == inside).mean() > 0.99
    assert 0.1 < floor.mean() < 0.5


def test_box_room_secondary_view_is_the_room_seen_through_the_pose():
    """A floor point seen by B maps with the pose into the room rectangle of A's frame."""
    rect = (-2.0, 2.5, -1.5, 3.0)
    pose = np.array([0.8, 1.0, 0.6])
    h = 32
    _, floor_b = render_box_view(rect, pose, h)
    ii, jj = equirect.pixel_grid(2 * h, h)
    pts_b = equirect.pixel_to_floor(ii, jj, 2 * h, h)[floor_b]
    pts_a = pose2d.apply(pose, pts_b)
    assert (pts_a[:, 0] >= rect[0] - 1e-6).all() and (pts_a[:, 0] <= rect[1] + 1e-6).all()
    assert (pts_a[:, 1] >= rect[2] - 1e-6).all() and (pts_a[:, 1] <= rect[3] + 1e-6).all()


def test_box_room_rays_meet_the_named_wall_and_the_ceiling_above_it():
    """Each ray's wall hit lies on the wall it names; ceiling pixels are those whose wall hit is above the ceiling."""
    rect = (-2.0, 2.5, -1.5, 3.0)
    pose = np.array([0.8, 1.0, 0.6])
    rays = toy.cast_box_room(rect, pose, 32, ceiling=2.2, camera_height=1.0)
    on = [rays.wall_xy[..., 0] - rect[1], rays.wall_xy[..., 0] - rect[0],
          rays.wall_xy[..., 1] - rect[3], rays.wall_xy[..., 1] - rect[2]]
    for k in range(4):
        assert np.abs(on[k][rays.wall == k]).max() < 1e-9
    assert np.array_equal(rays.ceiling, rays.wall_z > 2.2) and np.array_equal(rays.floor, rays.wall_z < 0.0)
    assert rays.ceiling.any() and rays.floor.any() and rays.walls.any()
    # supersampling averages the samples: a shade of 1 where a sample sees the floor gives its coverage
    cover = toy.render_box_room(rect, pose, 32, 2.2, lambda r: np.repeat(r.floor[..., None], 3, -1).astype(float),
                                supersample=2)[..., 0]
    assert set(np.unique(cover)) <= {0.0, 0.25, 0.5, 0.75, 1.0} and ((cover > 0) & (cover < 1)).any()
