"""E2P and CP2: sampling grids from equirectangular maps into the anchor's top-down view.

Both return grids for ``torch.nn.functional.grid_sample`` with
``align_corners=False``, in which normalised coordinates address pixel centres
by texture coordinate (x = 2u - 1, y = 2v - 1), so one grid serves an
equirectangular input of any size. :func:`sample_equirect` adds the horizontal
wrap-around that plain ``grid_sample`` lacks.

- E2P: anchor panorama (or feature map) -> anchor top-down view. It does not
  depend on the pose and is cached per (size, FoV, device, dtype).
- CP2: secondary panorama -> anchor top-down view through the pose of B in A
  (camera-height units): a floor point p_A is seen by B at p_B = R(yaw)^T (p_A - t).
  Differentiable with respect to the pose.
"""
from __future__ import annotations

import functools
from typing import Optional

import torch
import torch.nn.functional as F

from . import equirect, pose2d
from .topdown import TopDownGrid


@functools.lru_cache(maxsize=32)
def _floor_points(size: int, fov_deg: float, device: str, dtype: torch.dtype) -> torch.Tensor:
    pts = TopDownGrid(size, fov_deg).floor_points()
    return torch.as_tensor(pts, dtype=dtype, device=device)


def floor_points(grid: TopDownGrid, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Floor point (S, S, 2) of each top-down pixel centre, camera-height units (cached)."""
    return _floor_points(grid.size, float(grid.fov_deg), str(device), dtype)


def _uv_to_grid(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return torch.stack([2.0 * u - 1.0, 2.0 * v - 1.0], -1)


@functools.lru_cache(maxsize=32)
def _e2p_grid(size: int, fov_deg: float, device: str, dtype: torch.dtype) -> torch.Tensor:
    pts = _floor_points(size, fov_deg, device, dtype)
    u, v = equirect.floor_to_uv(pts, 1.0)
    return _uv_to_grid(u, v)[None]


def e2p_grid(grid: TopDownGrid, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Sampling grid (1, S, S, 2) of the anchor's own top-down view (cached; expand for a batch)."""
    return _e2p_grid(grid.size, float(grid.fov_deg), str(device), dtype)


def cp2_grid(
    pose: torch.Tensor,
    grid: TopDownGrid,
    height_ratio: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Sampling grid (N, S, S, 2) of the secondary view B in A's top-down view.

    ``pose`` (N, 3): B in A, (x, y) in A's camera heights, yaw in radians.
    ``height_ratio`` (N,): B's camera height over A's (1 when omitted, as the
    paper assumes).
    """
    if pose.dim() != 2 or pose.shape[-1] != 3:
        raise ValueError(f"pose must have shape (N, 3), got {tuple(pose.shape)}")
    pts = floor_points(grid, pose.device, pose.dtype)  # (S, S, 2)
    n = pose.shape[0]
    # pose (N, 3) against points (N, S*S, 2): apply_inverse broadcasts pose[..., k:k+1] over the points
    pts_b = pose2d.apply_inverse(pose, pts.reshape(1, -1, 2).expand(n, -1, -1))
    h = 1.0 if height_ratio is None else height_ratio.to(pose.dtype)[:, None]
    u, v = equirect.floor_to_uv(pts_b, h)
    return _uv_to_grid(u, v).reshape(n, grid.size, grid.size, 2)


def sample_equirect(feature: torch.Tensor, grid: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample an equirectangular map (N, C, H, W) at grid (N or 1, S, S, 2), wrapping horizontally.

    The map is padded by one column on each side with the columns from the
    opposite edge, and the grid is remapped to the padded width, so samples near
    the seam blend both edges as they should.
    """
    n, _, _, w = feature.shape
    padded = torch.cat([feature[..., -1:], feature, feature[..., :1]], -1)
    # padded pixel coordinate u W + 0.5  ->  x' = 2 (u W + 1) / (W + 2) - 1 = x W / (W + 2)
    g = torch.stack([grid[..., 0] * (w / (w + 2.0)), grid[..., 1]], -1)
    if g.shape[0] != n:
        g = g.expand(n, -1, -1, -1)
    return F.grid_sample(padded, g, mode=mode, padding_mode="border", align_corners=False)


def e2p(feature: torch.Tensor, grid: TopDownGrid) -> torch.Tensor:
    """Anchor equirectangular map (N, C, H, W) -> its top-down view (N, C, S, S)."""
    return sample_equirect(feature, e2p_grid(grid, feature.device, feature.dtype))


def cp2(feature: torch.Tensor, pose: torch.Tensor, grid: TopDownGrid, height_ratio: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Secondary equirectangular map (N, C, H, W) -> anchor top-down view (N, C, S, S) through ``pose``."""
    return sample_equirect(feature, cp2_grid(pose.to(feature.dtype), grid, height_ratio))


def visible_floor_mask(grid: TopDownGrid, max_distance: float = float("inf")) -> torch.Tensor:
    """Top-down pixels (S, S) whose floor point lies within ``max_distance`` camera heights."""
    pts = floor_points(grid)
    return pts.norm(dim=-1) <= max_distance
