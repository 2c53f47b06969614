"""Pseudo-labels for adaptation: the estimator's own answer on the unlabeled pairs, before adapting.

The estimator does more than the network it wraps: the wall lines' yaw, the boundary registration, the
single-view model's floors blended in and the mirrored pass (docs/results.md, "Levers for real rooms"). On
real rooms that answer is better than the network's own map and pose, so the starting checkpoint, run
through the estimator with its default options, is a teacher the network can learn from without labels
(self-training). The targets are made once, at the start of a run, in both orders of each pair, and depend
only on the starting checkpoint and the input, so a resumed run makes the same ones.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from ..checkpoint import Checkpoint
from ..geometry import pose2d
from ..inference import PreparedPair, PSMNetEstimator
from .data import UnlabeledSet


@dataclass
class TeacherTargets:
    """Per pair and order (index 0: A-anchored, 1: B-anchored): the estimator's top-down floor probability in
    the anchor's grid (N, 2, S, S), its refined pose in camera heights (N, 2, 3) and whether the boundary
    registration gave that pose (N, 2) (else it is SP2's, with the line yaw)."""

    prob: torch.Tensor
    pose: torch.Tensor
    registered: torch.Tensor

    def take(self, indices: Sequence[int]) -> "TeacherTargets":
        i = torch.as_tensor(list(indices), dtype=torch.long)
        return TeacherTargets(self.prob[i], self.pose[i], self.registered[i])


def _prepared(anchor: torch.Tensor, secondary: torch.Tensor, guess: np.ndarray, h: float,
              lines: Optional[np.ndarray]) -> PreparedPair:
    return PreparedPair(anchor.float().div(255.0), secondary.float().div(255.0), np.asarray(guess, np.float64), h, 0.0,
                        lines)


@torch.no_grad()
def teacher_targets(data: UnlabeledSet, start: Checkpoint, batch: int = 4, progress: bool = False) -> TeacherTargets:
    """The estimator's answer (the starting checkpoint ``start`` with the estimator's default options and the
    shipped single-view model) on every pair of ``data`` in both orders. The B-anchored order gets the guess
    inverted and the line candidates inverted with it."""
    # two-way changes neither the map in the anchor's grid nor the pose: left out, it only costs time
    est = PSMNetEstimator(start, two_way=False)
    probs, poses, regs = [], [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(data), desc="teacher targets", unit="pair", dynamic_ncols=True)
    for k in range(0, len(data), batch):
        chunk = data.pairs[k:k + batch]
        prepared = []
        for p in chunk:
            back = None  # the candidate yaws of A in B: each candidate pose of B in A inverted
            if p.line_candidates is not None:
                c = np.asarray(p.line_candidates, np.float64)
                back = pose2d.invert(np.stack([np.zeros_like(c), np.zeros_like(c), c], -1))[:, 2]
            prepared += [_prepared(p.anchor, p.secondary, p.pose_guess, p.camera_height, p.line_candidates),
                         _prepared(p.secondary, p.anchor, pose2d.invert(p.pose_guess), p.camera_height, back)]
        for p, e in zip([q for q in chunk for _ in (0, 1)], est.run_prepared(prepared)):
            h = p.camera_height
            probs.append(torch.as_tensor(np.asarray(e.topdown_prob, np.float32)))
            poses.append(torch.tensor([e.pose[0] / h, e.pose[1] / h, e.pose[2]], dtype=torch.float32))
            regs.append(bool(e.refinement and e.refinement.get("reliable")))
        if bar is not None:
            bar.update(len(chunk))
    if bar is not None:
        bar.close()
    n = len(data)
    s = probs[0].shape[-1]
    return TeacherTargets(torch.stack(probs).reshape(n, 2, s, s), torch.stack(poses).reshape(n, 2, 3),
                          torch.tensor(regs).reshape(n, 2))


__all__ = ["TeacherTargets", "teacher_targets"]
