"""Two-way fusion: B's top-down map reaches A's grid (and the wider canvas) through the pose; the reverse pass swaps the views."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from psmnet_core.geometry import pose2d
from psmnet_core.geometry.topdown import TopDownGrid
from psmnet_core.inference import PSMNetEstimator
from psmnet_core.synth import make_pair
from psmnet_core.layout.postprocess import mask_to_polygon
from psmnet_core.layout.two_way import canvas_grid, embed_in_canvas, fuse_two_way, reverse_pass_probs, warp_topdown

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


def test_canvas_has_a_s_pixels_at_its_centre():
    canvas = canvas_grid(GRID)
    assert canvas.size == 2 * GRID.size and canvas.pixel_size == pytest.approx(GRID.pixel_size)
    assert canvas.half_extent == pytest.approx(2 * GRID.half_extent)
    ones = embed_in_canvas(np.ones((64, 64), np.float32), GRID) > 0.5
    inner = canvas.floor_points()[ones].reshape(64, 64, 2)
    assert np.allclose(inner, GRID.floor_points())
    with pytest.raises(ValueError, match="whole pixels"):
        canvas_grid(TopDownGrid(63, 160.0))


def test_fusion_keeps_a_s_map_in_a_s_grid_and_extends_it_with_b_s_beyond():
    pose = np.array([3.0, 0.0, 0.0])  # B's grid reaches 3 camera heights past A's in +x
    fused = fuse_two_way(np.zeros((64, 64), np.float32), np.ones((64, 64), np.float32), pose, GRID)
    pts = canvas_grid(GRID).floor_points()
    e, px = GRID.half_extent, GRID.pixel_size
    in_a = (np.abs(pts) < e - px).all(-1)
    beyond_a_in_b = (pts[..., 0] > e + px) & (pts[..., 0] < 3.0 + e - px) & (np.abs(pts[..., 1]) < e - px)
    beyond_both = (pts[..., 0] > 3.0 + e + px) | (np.abs(pts[..., 1]) > e + px)
    assert fused.shape == (128, 128)
    assert np.all(fused[in_a] == 0.0) and np.allclose(fused[beyond_a_in_b], 1.0) and np.all(fused[beyond_both] == 0.0)
    assert in_a.any() and beyond_a_in_b.any() and beyond_both.any()


def test_a_room_longer_than_a_s_view_is_recovered_from_b_s_pass():
    """A room reaching past A's view (cut there in A's map) but inside B's: the fused layout has all of it."""
    from psmnet_core.layout import metrics
    from psmnet_core.layout.postprocess import mask_to_polygon

    room = np.array([[-2.0, -1.5], [8.0, -1.5], [8.0, 1.5], [-2.0, 1.5]])  # e = 5.67: cut at x = 5.67 in A's view
    pose = np.array([4.0, 0.5, 0.4])
    prob_a = GRID.rasterize(room).astype(np.float32)
    prob_b = GRID.rasterize(pose2d.apply_inverse(pose, room)).astype(np.float32)
    a_only = mask_to_polygon(prob_a, GRID).polygon
    fused = mask_to_polygon(fuse_two_way(prob_a, prob_b, pose, GRID), canvas_grid(GRID)).polygon
    assert metrics.iou_2d(a_only, room) < 0.8
    assert metrics.iou_2d(fused, room) > 0.95 and fused[:, 0].max() > GRID.half_extent + 1.0
    # the union baseline's canvas: B's map warped onto it reaches as far
    warped = warp_topdown(prob_b, pose, GRID, canvas_grid(GRID))
    merged = mask_to_polygon(np.maximum(embed_in_canvas(prob_a, GRID), warped), canvas_grid(GRID)).polygon
    assert metrics.iou_2d(merged, room) > 0.95


class _Recorder(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.calls = []

    def pose_stage(self, anchor, secondary, guess):
        self.calls.append([anchor, secondary, guess])
        return SimpleNamespace(pose=guess + 0.3)  # an SP2 that moves the pose

    def layout_stage(self, stage, secondary, pose):
        self.calls[-1].append(pose)
        return torch.zeros(len(secondary), 1, 8, 8)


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
    auto = PSMNetEstimator(tiny_ckpt, pose_refinement="none", two_way=True, mask_threshold=0.5)
    assert all(PSMNetEstimator(tiny_ckpt, pose_refinement=m).two_way for m in ("none", "sp2"))  # on by default
    one = PSMNetEstimator(tiny_ckpt, pose_refinement="none", two_way=False, mask_threshold=0.5).estimate(*args)
    two = auto.estimate(*args)
    assert two.pose == pytest.approx(one.pose)
    assert np.allclose(one.topdown_prob, two.topdown_prob, atol=1e-6)  # A's own map, as before
    # by hand: the second pass with B as the anchor, fused on the canvas, post-processed there
    prep = auto.prepare(*args)
    units = torch.as_tensor(prep.pose_units[None], dtype=torch.float32)
    with torch.inference_mode():
        prob_b = reverse_pass_probs(auto.model, prep.anchor[None], prep.secondary[None], units)
    fused = fuse_two_way(one.topdown_prob, prob_b[0], units[0].double().numpy(), auto.grid)
    want = mask_to_polygon(fused, canvas_grid(auto.grid)).polygon * prep.camera_height
    assert len(want) >= 3 and two.layout.shape == want.shape and np.allclose(two.layout, want, atol=1e-4)
