"""Two-way fusion: B's top-down map reaches A's grid through the pose; the reverse pass swaps the views."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from psmnet_core.geometry import pose2d
from psmnet_core.geometry.topdown import TopDownGrid
from psmnet_core.inference import PSMNetEstimator
from psmnet_core.synth import make_pair
from psmnet_core.two_way import fuse_two_way, reverse_pass_probs, warp_topdown

GRID = TopDownGrid(64, 160.0)


def _disc(centre_xy, radius: float, grid: TopDownGrid) -> np.ndarray:
    pts = grid.floor_points()
    return (np.hypot(pts[..., 0] - centre_xy[0], pts[..., 1] - centre_xy[1]) < radius).astype(np.float32)


def test_warp_puts_b_s_disc_where_the_pose_says():
    pose = np.array([1.5, -0.8, 0.7])  # B in A, camera heights
    target_b = pose2d.apply_inverse(pose, np.array([[2.0, -1.0]]))[0]  # a point of A's frame, seen from B
    warped = warp_topdown(_disc(target_b, 1.2, GRID), pose, GRID)
    want = _disc((2.0, -1.0), 1.2, GRID)
    inter = ((warped > 0.5) & (want > 0.5)).sum()
    union = ((warped > 0.5) | (want > 0.5)).sum()
    assert inter / union > 0.9


def test_fusion_averages_only_where_b_s_grid_reaches():
    pose = np.array([3.0, 0.0, 0.0])  # B's grid covers only part of A's
    prob_a = np.zeros((64, 64), np.float32)
    fused = fuse_two_way(prob_a, np.ones((64, 64), np.float32), pose, GRID)
    pts = GRID.floor_points()
    inside = np.abs(pts[..., 0] - 3.0) < GRID.half_extent - 2 * GRID.pixel_size
    outside = np.abs(pts[..., 0] - 3.0) > GRID.half_extent + 2 * GRID.pixel_size
    assert np.allclose(fused[inside], 0.5) and np.allclose(fused[outside], 0.0)
    assert inside.any() and outside.any()
    same = _disc((0.5, 0.5), 1.0, GRID)
    assert np.allclose(fuse_two_way(same, same, np.zeros(3), GRID), same, atol=1e-5)


class _Recorder(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.calls = []

    def forward(self, anchor, secondary, guess, pose_refiner=None):
        pose = pose_refiner(guess + 0.3, None, None) if pose_refiner is not None else guess + 0.3
        self.calls.append((anchor, secondary, guess, pose))
        return {"topdown_logits": torch.zeros(len(anchor), 1, 8, 8), "pose": pose}


def test_reverse_pass_swaps_the_views_and_keeps_the_inverse_pose():
    rec = _Recorder()
    a, b = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    pose = torch.tensor([[1.0, 0.5, 0.3], [-0.4, 2.0, -1.0]])
    probs = reverse_pass_probs(rec, a, b, pose)
    anchor, secondary, guess, used = rec.calls[0]
    assert anchor is b and secondary is a
    assert torch.allclose(guess.double(), pose2d.invert(pose.double()), atol=1e-6)
    assert torch.allclose(used, guess)  # not refined: the network's change (+0.3) is dropped
    assert probs.shape == (2, 8, 8) and np.allclose(probs, 0.5)


def test_estimator_fuses_two_ways_when_asked(tiny_ckpt):
    pair = make_pair(7, width=128)
    args = (pair.anchor_rgb, pair.secondary_rgb, (0.8, -0.4, 0.3), pair.camera_height)
    auto = PSMNetEstimator(tiny_ckpt, pose_refinement="none", two_way=True)
    assert not any(PSMNetEstimator(tiny_ckpt, pose_refinement=m).two_way for m in ("none", "sp2"))  # off by default
    one = PSMNetEstimator(tiny_ckpt, pose_refinement="none").estimate(*args)
    two = auto.estimate(*args)
    assert two.pose == pytest.approx(one.pose)
    assert not np.allclose(one.topdown_prob, two.topdown_prob, atol=1e-4)
    # by hand: the second pass with B as the anchor, warped into A's grid and averaged
    prep = auto.prepare(*args)
    units = torch.as_tensor(prep.pose_units[None], dtype=torch.float32)
    with torch.inference_mode():
        prob_b = reverse_pass_probs(auto.model, prep.anchor[None], prep.secondary[None], units)
    want = fuse_two_way(one.topdown_prob, prob_b[0], units[0].double().numpy(), auto.grid)
    assert np.allclose(two.topdown_prob, want, atol=1e-5)
