"""Mirror test-time augmentation: the networks also see the pair mirrored left-right, and the floor maps of
both passes are averaged.

Mirroring a panorama's columns turns its frame's y into -y (psmnet_core.datasets.augment.mirror, which
training uses as an augmentation, so the networks know mirrored rooms as well as the originals). The pose
of B in A mirrors to (x, -y, -yaw), and a top-down map in A's grid mirrors back by flipping its columns
(the grid's column axis is y, psmnet_core.geometry.topdown). The average of the two passes cancels part of
each pass's own errors; measured in docs/results.md ("Mirror test-time augmentation").
"""
from __future__ import annotations

import numpy as np
import torch

from ..geometry import pose2d


def mirror_panoramas(images: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) panoramas mirrored left-right."""
    return torch.flip(images, [-1])


def mirror_pose(pose: torch.Tensor) -> torch.Tensor:
    """(N, 3) poses of B in A (x, y, yaw) in the mirrored frames: (x, -y, -yaw) (``pose2d.mirror_y``, the
    formula training's mirror uses too)."""
    return pose2d.mirror_y(pose)


def unmirror_topdown(prob: np.ndarray) -> np.ndarray:
    """(..., S, S) top-down maps of the mirrored pass back in the original frame (y -> -y: the columns)."""
    return np.ascontiguousarray(np.flip(prob, -1))


def unmirror_equirect(logits: torch.Tensor) -> torch.Tensor:
    """(..., H, W) equirect maps of the mirrored pass back in the original frame (the columns)."""
    return torch.flip(logits, [-1])


def mirrored_joint_probs(model: torch.nn.Module, anchor: torch.Tensor, secondary: torch.Tensor,
                         pose: torch.Tensor) -> np.ndarray:
    """PSMNet's joint floor probabilities (N, S, S) of the mirrored pair through the mirrored ``pose`` (the
    pose the first pass's layout used, kept as given), back in A's original grid."""
    am, bm = mirror_panoramas(anchor), mirror_panoramas(secondary)
    pm = mirror_pose(pose.detach()).to(anchor.dtype)
    if hasattr(model, "layout_given_pose"):  # PyTorch: no SP2, each top-down view encoded once
        logits = model.layout_given_pose(am, bm, pm)
    else:  # the stage interface alone (ONNX Runtime): the same logits
        logits = model.layout_stage(model.pose_stage(am, bm, pm), bm, pm)
    return unmirror_topdown(torch.sigmoid(logits.float())[:, 0].cpu().numpy())
