"""Top-down maps between the two cameras' grids, and the two-way fusion of PSMNet's output.

``warp_topdown`` resamples B's top-down map into A's grid (or any grid in A's frame) through the
pose of B in A (zero outside B's grid); the single-view union baseline and the two-way fusion use it.

Two-way fusion: A's top-down view spans tan(80 deg) = 5.7 camera heights each way (about 9 m
at 1.6 m), and a joint layout that reaches past it is cut at its edge; that costs big rooms
most of what they lose (on the ZInD sample tour, 12 of 83 pairs reach past it and score 54 %
against 72 % for the rest). A second pass with B as the anchor (and the inverse pose) predicts
the joint layout in B's view. The fused map lives on a canvas twice as wide as A's grid, with
the same pixels: A's own map inside A's grid, B's pass warped in beyond it, where B's grid
reaches. The layout polygon is taken from the canvas, so it can reach past A's view. It runs
through the pose the first pass's layout used, and with the PyTorch model on the first pass's
panorama features (``PSMNet.reverse_layout``), so it costs only the top-down half of the network.
On by default (``two_way=False`` turns it off); docs/results.md has its figures.
"""
from __future__ import annotations

from typing import Any, Optional, Tuple

import cv2
import numpy as np
import torch

from ..geometry import pose2d
from ..geometry.topdown import TopDownGrid


CANVAS_FACTOR = 2  # the two-way canvas is this many times as wide as A's grid


def canvas_grid(grid: TopDownGrid) -> TopDownGrid:
    """A grid in A's frame ``CANVAS_FACTOR`` times as wide as ``grid``, with the same pixels and A's grid at its centre."""
    return grid.widened(CANVAS_FACTOR)


def _a_in_canvas(grid: TopDownGrid) -> Tuple[slice, slice]:
    """The (rows, columns) slices of the canvas that hold A's grid."""
    off = grid.widened_offset(CANVAS_FACTOR)
    return slice(off, off + grid.size), slice(off, off + grid.size)


def embed_in_canvas(prob_a: np.ndarray, grid: TopDownGrid) -> np.ndarray:
    """A's (S, S) map placed at the centre of its canvas (zero around it)."""
    out = np.zeros((CANVAS_FACTOR * grid.size, CANVAS_FACTOR * grid.size), np.float32)
    out[_a_in_canvas(grid)] = prob_a
    return out


def _b_pixels(pose: np.ndarray, grid: TopDownGrid, target: Optional[TopDownGrid] = None):
    """Fractional (row, column) in B's grid (``grid``) of every cell centre of ``target`` (default: A's grid,
    ``grid`` again), through the pose of B in A."""
    pts_a = (target or grid).floor_points()  # (S', S', 2)
    pts_b = pose2d.apply_inverse(np.asarray(pose, np.float64), pts_a.reshape(-1, 2)).reshape(pts_a.shape)
    r, c = grid.floor_to_pixel(pts_b)
    return r.astype(np.float32), c.astype(np.float32)


def _remap(prob_b: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    return cv2.remap(np.asarray(prob_b, np.float32), c, r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0.0)


def warp_topdown(prob_b: np.ndarray, pose: np.ndarray, grid: TopDownGrid,
                 target: Optional[TopDownGrid] = None) -> np.ndarray:
    """B's top-down map (S, S) on ``grid`` resampled into A's top-down grid (or ``target``, another grid in
    A's frame) through the pose of B in A (camera heights); zero where the cells fall outside B's grid."""
    return _remap(prob_b, *_b_pixels(pose, grid, target))


def fuse_two_way(prob_a: np.ndarray, prob_b: np.ndarray, pose: np.ndarray, grid: TopDownGrid) -> np.ndarray:
    """A-anchored and B-anchored (S, S) maps fused on the canvas (``canvas_grid(grid)``): A's map inside
    A's grid, B's warped in beyond it where B's grid reaches, zero elsewhere."""
    canvas = canvas_grid(grid)
    r, c = _b_pixels(pose, grid, canvas)
    covered = _remap(np.ones_like(prob_b, dtype=np.float32), r, c) > 0.999  # no border zeros in the bilinear mix
    out = np.where(covered, _remap(prob_b, r, c), 0.0).astype(np.float32)
    out[_a_in_canvas(grid)] = prob_a
    return out


def reverse_pass_probs(model: torch.nn.Module, anchor: torch.Tensor, secondary: torch.Tensor,
                       pose: torch.Tensor, stage: Optional[Any] = None) -> np.ndarray:
    """PSMNet run with B as the anchor through the inverse of ``pose`` (kept as given): (N, S, S) probabilities
    in B's grid. ``stage``: the first pass's pose stage (``model.pose_stage(anchor, secondary, .)``), whose
    equirect features the PyTorch model reuses (the same logits at a third of the time)."""
    if stage is not None and hasattr(model, "reverse_layout"):
        logits = model.reverse_layout(stage, anchor, secondary, pose)
        return torch.sigmoid(logits.float())[:, 0].cpu().numpy()
    inv = pose2d.invert(pose.detach().to(torch.float64)).to(anchor.dtype)
    stage = model.pose_stage(secondary, anchor, inv)
    logits = model.layout_stage(stage, anchor, inv)  # through the inverse as given: no refinement of it
    return torch.sigmoid(logits.float())[:, 0].cpu().numpy()


def two_way_probs(model: torch.nn.Module, anchor: torch.Tensor, secondary: torch.Tensor, pose: torch.Tensor,
                  prob_a: np.ndarray, grid: TopDownGrid, stage: Optional[Any] = None) -> np.ndarray:
    """The first pass's maps ``prob_a`` (N, S, S) fused with a reverse pass through ``pose`` (N, 3):
    (N, 2S, 2S) maps on ``canvas_grid(grid)``. ``stage``: the first pass's pose stage (see
    ``reverse_pass_probs``)."""
    prob_b = reverse_pass_probs(model, anchor, secondary, pose, stage)
    pose_np = pose.detach().double().cpu().numpy()
    return np.stack([fuse_two_way(prob_a[k], prob_b[k], pose_np[k], grid) for k in range(len(prob_a))])
