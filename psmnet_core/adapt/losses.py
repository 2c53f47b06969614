"""Losses without labels for fitting PSMNet to unlabeled panorama pairs.

Every pair (A, B) with a guessed pose runs the network twice, A-anchored and B-anchored (the guess
inverted), giving for each direction a refined pose, both views' equirect floor logits and the joint
top-down floor map in the anchor's grid (CONVENTIONS 5). The losses compare what the two directions
and the two views must agree on; all lengths are camera heights, as inside the model.

- ``cross_view_loss``: B-anchored top-down floor map warped into A's grid through A->B's refined pose
  agrees with A-anchored's map, where both are confident (and the other way round): each map learns the
  other's warped decision, the pose learns to line the two up.
- ``cycle_loss``: A->B composed with B->A is the identity (``pose2d.compose``).
- ``photometric_loss``: A's E2P view and B's CP2 view through the refined pose show the same floor where
  both views' floor probability (their equirect floor maps projected the same way) says floor.
- ``weight_pull_loss`` and ``floor_area``: the guards against collapse (an L2 pull towards the
  starting weights; the predicted floor area the run checks against the start's).

Each loss is zero for a perfect prediction up to the resampling of mask edges and of image noise,
and grows with a wrong pose or a wrong mask (tests/test_adapt.py).
"""
from __future__ import annotations

import math
from typing import Any, Dict, Mapping, Optional

import torch
import torch.nn.functional as F

from ..geometry import pose2d
from ..geometry.projections import cp2, e2p, floor_points
from ..geometry.topdown import TopDownGrid


def warp_topdown(map_b: torch.Tensor, pose: torch.Tensor, grid: TopDownGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """B's top-down maps (N, C, S, S) resampled into A's grid through the pose of B in A (N, 3), and the
    (N, 1, S, S) share of each A cell that falls inside B's grid (1 inside, 0 outside).

    The differentiable (torch) counterpart of ``two_way.warp_topdown``: the floor point of each A cell goes
    to B's frame by ``pose2d.apply_inverse`` and to B's pixels by ``TopDownGrid.floor_to_pixel``; the
    gradient reaches both the map and the pose."""
    n, _, s, _ = map_b.shape
    pts_a = floor_points(grid, map_b.device, map_b.dtype).reshape(1, -1, 2).expand(n, -1, -1)
    pts_b = pose2d.apply_inverse(pose.to(map_b.dtype), pts_a)
    r, c = grid.floor_to_pixel(pts_b)
    # grid_sample (align_corners=False) addresses pixel centres at (2 p + 1) / S - 1
    g = torch.stack([(2.0 * c + 1.0) / s - 1.0, (2.0 * r + 1.0) / s - 1.0], -1).reshape(n, s, s, 2)
    warped = F.grid_sample(map_b, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    inside = F.grid_sample(torch.ones_like(map_b[:, :1]), g.detach(), mode="bilinear", padding_mode="zeros",
                           align_corners=False)
    return warped, inside


def confidence(prob: torch.Tensor) -> torch.Tensor:
    """How sure a floor probability is: 0 at 0.5, 1 at 0 or 1."""
    return (2.0 * prob - 1.0).abs()


def _one_way(logits_a: torch.Tensor, prob_b: torch.Tensor, pose_ab: torch.Tensor, grid: TopDownGrid,
             min_confidence: float, layout_gate: Optional[torch.Tensor]) -> torch.Tensor:
    prob_a = torch.sigmoid(logits_a)
    # where both are confident, weighted by how confident (detached: the weight must not be the way to
    # lower the loss, or both maps would flee to 0.5)
    warped_fixed, inside = warp_topdown(prob_b.detach(), pose_ab.detach(), grid)
    w = (confidence(prob_a) * confidence(warped_fixed)).detach()
    w = w * (w >= min_confidence) * (inside.detach() > 0.999)
    norm = w.flatten(1).sum(1).clamp_min(1.0)
    # the layout: A's map learns the other view's decision (a squared difference of probabilities would pull
    # two disagreeing maps towards 0.5 instead, which blurs the layout)
    target = (warped_fixed > 0.5).to(logits_a.dtype)
    layout = F.binary_cross_entropy_with_logits(logits_a, target, weight=w, reduction="none").flatten(1).sum(1) / norm
    # the pose: the two fixed maps line up through it
    warped, _ = warp_topdown(prob_b.detach(), pose_ab, grid)
    pose = (w * (prob_a.detach() - warped) ** 2).flatten(1).sum(1) / norm
    if layout_gate is not None:
        layout = layout * layout_gate
    return layout + pose


def cross_view_loss(logits_a: torch.Tensor, logits_b: torch.Tensor, pose_ab: torch.Tensor, pose_ba: torch.Tensor,
                    grid: TopDownGrid, min_confidence: float = 0.0, layout_gate: Optional[torch.Tensor] = None
                    ) -> torch.Tensor:
    """Disagreement of the A-anchored top-down floor map (``logits_a``, A's grid) with the B-anchored one
    (``logits_b``, B's grid) warped into A's grid through ``pose_ab`` (B in A), and the same the other way
    round through ``pose_ba`` (A in B), weighted by both maps' confidence (cells whose confidence product is
    below ``min_confidence`` left out, and cells outside the other grid). Two parts: each map's binary cross
    entropy against the other's warped decision (the layout learns; the other map and the pose fixed), and
    the squared difference of the two fixed maps through the pose (the pose learns). ``layout_gate`` (N,)
    scales the first part per pair (``cycle_gate``: maps warped through a pose that is likely wrong teach
    the layout wrong floor). Mean over both ways, then over the batch."""
    pa, pb = torch.sigmoid(logits_a), torch.sigmoid(logits_b)
    return 0.5 * (_one_way(logits_a, pb, pose_ab, grid, min_confidence, layout_gate)
                  + _one_way(logits_b, pa, pose_ba, grid, min_confidence, layout_gate)).mean()


def cycle_gate(pose_ab: torch.Tensor, pose_ba: torch.Tensor, max_translation: float, max_yaw_deg: float) -> torch.Tensor:
    """1 for the pairs whose two refined poses compose to within ``max_translation`` camera heights and
    ``max_yaw_deg`` of the identity, else 0 (N,), detached: a pose that disagrees with its own inverse is
    likely wrong. A limit of 0 leaves that axis unchecked."""
    c = pose2d.compose(pose_ab, pose_ba).detach()
    ok = torch.ones(c.shape[0], dtype=torch.bool, device=c.device)
    if max_translation > 0:
        ok &= c[:, :2].norm(dim=1) <= max_translation
    if max_yaw_deg > 0:
        ok &= c[:, 2].abs() <= math.radians(max_yaw_deg)
    return ok.to(pose_ab.dtype)


def cycle_loss(pose_ab: torch.Tensor, pose_ba: torch.Tensor, mu: float = 0.5) -> torch.Tensor:
    """L1 distance of A->B composed with B->A from the identity: ``mu`` |yaw| + (1 - mu) (|x| + |y|) / 2,
    the pose loss's weighting of rotation and translation (model.losses)."""
    c = pose2d.compose(pose_ab, pose_ba)
    return mu * c[:, 2].abs().mean() + (1.0 - mu) * c[:, :2].abs().mean()


def _normalised(img: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Each image channel less its weighted mean, over its weighted std: exposure and white balance
    differ between the two shots, the floor's pattern does not."""
    total = w.flatten(1).sum(1).clamp_min(1e-6)[:, None, None, None]
    mean = (img * w).sum((2, 3), keepdim=True) / total
    var = (((img - mean) ** 2) * w).sum((2, 3), keepdim=True) / total
    return (img - mean) / (var + 1e-4).sqrt()


def photometric_loss(anchor: torch.Tensor, secondary: torch.Tensor, equi_logits_anchor: torch.Tensor,
                     equi_logits_secondary: torch.Tensor, pose_ab: torch.Tensor, grid: TopDownGrid,
                     max_distance: float = 3.0) -> torch.Tensor:
    """Mean L1 difference of A's E2P view and B's CP2 view through ``pose_ab`` (each channel normalised over
    the compared floor), where both views see floor: the weight is the product of the two views' floor
    probabilities projected the same way (detached), within ``max_distance`` camera heights of A (far floor is
    stretched over many pixels and blurred). The gradient reaches the pose through CP2."""
    td_a = e2p(anchor, grid)
    td_b = cp2(secondary, pose_ab, grid)
    fa = e2p(torch.sigmoid(equi_logits_anchor), grid)
    fb = cp2(torch.sigmoid(equi_logits_secondary), pose_ab.detach(), grid)
    near = (floor_points(grid, anchor.device, anchor.dtype).norm(dim=-1) <= max_distance).to(anchor.dtype)
    w = (fa * fb).detach() * near
    diff = (_normalised(td_a, w) - _normalised(td_b, w)).abs().mean(1, keepdim=True)
    return ((w * diff).flatten(1).sum(1) / w.flatten(1).sum(1).clamp_min(1.0)).mean()


def teacher_layout_loss(logits: torch.Tensor, teacher_prob: torch.Tensor, threshold: float) -> torch.Tensor:
    """Binary cross entropy of top-down floor logits (N, 1, S, S) against the teacher's decision
    (``teacher_prob`` (N, S, S) above ``threshold``, the estimator's mask threshold), each cell weighted by how
    far the teacher's probability is from the threshold, scaled to [0, 1] on each side: the cells the teacher
    is unsure of teach little."""
    p = teacher_prob.to(logits)
    target = (p > threshold).to(logits)
    w = torch.where(p > threshold, (p - threshold) / (1.0 - threshold), (threshold - p) / threshold).clamp(0.0, 1.0)
    bce = F.binary_cross_entropy_with_logits(logits[:, 0], target, reduction="none")
    return (w * bce).sum() / w.sum().clamp_min(1e-6)


def teacher_pose_loss(pose: torch.Tensor, teacher_pose: torch.Tensor, use: torch.Tensor, mu: float = 0.5) -> torch.Tensor:
    """SP2's pose (N, 3) against the teacher's (camera heights, radians) on the pairs ``use`` (N,) marks (those
    the boundary registration refined): ``mu |dyaw| + (1 - mu) mean(|dx|, |dy|)``, as the cycle term; zero
    when no pair is marked."""
    d = pose - teacher_pose.to(pose)
    dyaw = torch.atan2(torch.sin(d[:, 2]), torch.cos(d[:, 2]))
    per = mu * dyaw.abs() + (1.0 - mu) * d[:, :2].abs().mean(1)
    m = use.to(pose)
    return (per * m).sum() / m.sum().clamp_min(1.0)


def weight_pull_loss(model: torch.nn.Module, start: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Sum of squared differences of the trainable weights from ``start`` (name -> tensor), L2-SP style."""
    terms = [((p - start[name]) ** 2).sum() for name, p in model.named_parameters() if p.requires_grad]
    return torch.stack(terms).sum() if terms else torch.zeros(())


def floor_area(logits: torch.Tensor, grid: TopDownGrid) -> torch.Tensor:
    """Expected floor area (N,) of top-down floor logits (N, 1, S, S), in square camera heights."""
    return torch.sigmoid(logits).flatten(1).sum(1) * grid.pixel_size ** 2


LOSS_NAMES = ("cross_view", "cycle", "photometric", "teacher", "teacher_pose", "synthetic", "weight_pull")


def unlabeled_losses(both: Mapping[str, Dict[str, torch.Tensor]], anchor: torch.Tensor, secondary: torch.Tensor,
                     grid: TopDownGrid, weights: Mapping[str, float], min_confidence: float = 0.0,
                     photometric_max_distance: float = 3.0, mu: float = 0.5, gate_translation: float = 0.0,
                     gate_yaw_deg: float = 0.0) -> Dict[str, torch.Tensor]:
    """The label-free terms with a non-zero weight, from the outputs of both directions (``both["ab"]``,
    ``both["ba"]``: the keys of ``PSMNet.forward``'s output)."""
    ab, ba = both["ab"], both["ba"]
    out: Dict[str, torch.Tensor] = {}
    if weights.get("cross_view", 0.0):
        gate = None
        if gate_translation > 0 or gate_yaw_deg > 0:
            gate = cycle_gate(ab["pose"], ba["pose"], gate_translation, gate_yaw_deg)
        out["cross_view"] = cross_view_loss(ab["topdown_logits"], ba["topdown_logits"], ab["pose"], ba["pose"], grid,
                                            min_confidence, gate)
    if weights.get("cycle", 0.0):
        out["cycle"] = cycle_loss(ab["pose"], ba["pose"], mu)
    if weights.get("photometric", 0.0):
        # both directions: each anchor's view against the other's through its own refined pose
        out["photometric"] = 0.5 * (
            photometric_loss(anchor, secondary, ab["equi_logits_anchor"], ab["equi_logits_secondary"], ab["pose"], grid,
                             photometric_max_distance)
            + photometric_loss(secondary, anchor, ba["equi_logits_anchor"], ba["equi_logits_secondary"], ba["pose"],
                               grid, photometric_max_distance))
    return out


def teacher_losses(both: Mapping[str, Dict[str, torch.Tensor]], targets: Any, weights: Mapping[str, float],
                   threshold: float, mu: float = 0.5) -> Dict[str, torch.Tensor]:
    """The pseudo-label terms with a non-zero weight, both orders averaged: the layout against the teacher's
    map (``teacher``; the layout ran through the teacher's pose), SP2's pose against the teacher's
    registered pose (``teacher_pose``). ``targets``: ``adapt.teacher.TeacherTargets`` of the batch."""
    out: Dict[str, torch.Tensor] = {}
    orders = (("ab", 0), ("ba", 1))
    if weights.get("teacher", 0.0):
        out["teacher"] = 0.5 * sum(teacher_layout_loss(both[o]["topdown_logits"], targets.prob[:, k], threshold)
                                   for o, k in orders)
    if weights.get("teacher_pose", 0.0):
        out["teacher_pose"] = 0.5 * sum(teacher_pose_loss(both[o]["pose"], targets.pose[:, k], targets.registered[:, k], mu)
                                        for o, k in orders)
    return out


def weighted_total(parts: Mapping[str, torch.Tensor], weights: Mapping[str, float],
                   like: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Sum of ``weights[k] * parts[k]``."""
    total = torch.zeros((), dtype=torch.float32) if like is None else like.new_zeros(())
    for k, v in parts.items():
        total = total + float(weights.get(k, 0.0)) * v
    return total
