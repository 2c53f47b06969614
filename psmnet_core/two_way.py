"""Top-down maps between the two cameras' grids, and the two-way fusion of PSMNet's output.

``warp_topdown`` resamples B's top-down map into A's grid through the pose of B in A
(zero outside B's grid); the single-view union baseline and the two-way fusion use it.

Two-way fusion: PSMNet sees the room from the anchor; the part near B is predicted from
B's features warped far across A's grid. A second pass with B as the anchor (and the
inverse pose) predicts that part from B's own viewpoint; its map, warped into A's grid,
is averaged with the first where it is defined. It needs a pose that is already right.
It helped a model whose layout branch was trained through SP2's rough pose (about 2
points of IoU with the true pose on synthetic validation pairs); the shipped model's
layout is trained through the true pose and uses B's features well on its own, and
there the fusion lost 0.5 points, so it is off by default (``two_way=True``);
docs/results.md.
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np
import torch

from .geometry import pose2d
from .geometry.topdown import TopDownGrid


def _b_pixels(pose: np.ndarray, grid: TopDownGrid):
    """Fractional (row, column) in B's grid of every cell centre of A's grid, through the pose of B in A."""
    pts_a = grid.floor_points()  # (S, S, 2)
    pts_b = pose2d.apply_inverse(np.asarray(pose, np.float64), pts_a.reshape(-1, 2)).reshape(pts_a.shape)
    r, c = grid.floor_to_pixel(pts_b)
    return r.astype(np.float32), c.astype(np.float32)


def _remap(prob_b: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    return cv2.remap(np.asarray(prob_b, np.float32), c, r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0.0)


def warp_topdown(prob_b: np.ndarray, pose: np.ndarray, grid: TopDownGrid) -> np.ndarray:
    """B's top-down map (S, S) resampled into A's top-down grid through the pose of B in A (camera heights);
    zero where A's cells fall outside B's grid."""
    return _remap(prob_b, *_b_pixels(pose, grid))


def fuse_two_way(prob_a: np.ndarray, prob_b: np.ndarray, pose: np.ndarray, grid: TopDownGrid) -> np.ndarray:
    """Average A-anchored and B-anchored top-down probabilities in A's grid where B's grid covers a cell."""
    r, c = _b_pixels(pose, grid)
    covered = _remap(np.ones_like(prob_b, dtype=np.float32), r, c) > 0.999  # no border zeros in the bilinear mix
    return np.where(covered, 0.5 * (prob_a + _remap(prob_b, r, c)), prob_a).astype(np.float32)


def reverse_pass_probs(model: torch.nn.Module, anchor: torch.Tensor, secondary: torch.Tensor,
                       pose: torch.Tensor) -> np.ndarray:
    """PSMNet run with B as the anchor through the inverse of ``pose`` (kept as given): (N, S, S) probabilities
    in B's grid."""
    inv = pose2d.invert(pose.detach().to(torch.float64)).to(anchor.dtype)
    keep: Callable = lambda p, *_: inv.to(p.dtype)  # noqa: E731  (no refinement of a pose taken as right)
    out = model(secondary, anchor, inv, pose_refiner=keep)
    return torch.sigmoid(out["topdown_logits"].float())[:, 0].cpu().numpy()


def two_way_probs(model: torch.nn.Module, anchor: torch.Tensor, secondary: torch.Tensor, pose: torch.Tensor,
                  prob_a: np.ndarray, grid: TopDownGrid) -> np.ndarray:
    """The first pass's maps ``prob_a`` (N, S, S) fused with a reverse pass through ``pose`` (N, 3)."""
    prob_b = reverse_pass_probs(model, anchor, secondary, pose)
    pose_np = pose.detach().double().cpu().numpy()
    return np.stack([fuse_two_way(prob_a[k], prob_b[k], pose_np[k], grid) for k in range(len(prob_a))])
