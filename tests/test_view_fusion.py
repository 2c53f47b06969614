"""The blend of PSMNet's joint map with the single-view model's floors (psmnet_core.layout.view_fusion), and the
estimator's single_view_blend option."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from psmnet_core.geometry.topdown import TopDownGrid
from psmnet_core.inference import PSMNetEstimator
from psmnet_core.layout.two_way import warp_topdown
from psmnet_core.layout.view_fusion import blend_with_single_views, single_view_union
from psmnet_core.model import PSMNet, PSMNetConfig


GRID = TopDownGrid(size=64, fov_deg=160.0)


def _square(r0: int, r1: int, c0: int, c1: int, value: float = 1.0) -> np.ndarray:
    m = np.zeros((GRID.size, GRID.size), np.float32)
    m[r0:r1, c0:c1] = value
    return m


def test_share_zero_is_psmnet_alone_and_share_one_the_union():
    rng = np.random.default_rng(0)
    joint, va, vb = (rng.random((64, 64)).astype(np.float32) for _ in range(3))
    pose = np.array([0.3, -0.2, 0.4])
    assert np.array_equal(blend_with_single_views(joint, va, vb, pose, GRID, share=0.0), joint)
    union = single_view_union(va, vb, pose, GRID)
    assert np.allclose(blend_with_single_views(joint, va, vb, pose, GRID, share=1.0), union)
    half = blend_with_single_views(joint, va, vb, pose, GRID, share=0.5)
    assert np.allclose(half, 0.5 * joint + 0.5 * union, atol=1e-6)


def test_b_floor_is_carried_through_the_pose():
    """B's floor lands in A's grid where the pose puts it: the pixels only B calls floor are raised by the share,
    the pixels nobody calls floor stay at PSMNet's value."""
    view_a = _square(20, 30, 20, 30)
    view_b = _square(20, 30, 20, 30)
    pose = np.array([GRID.pixel_size * 16, 0.0, 0.0])  # B stands 16 pixels along +x of A
    joint = np.zeros_like(view_a)
    fused = blend_with_single_views(joint, view_a, view_b, pose, GRID, share=0.4)
    warped = warp_topdown(view_b, pose, GRID)
    moved = np.argwhere(warped > 0.99)
    assert len(moved) > 50 and not np.array_equal(warped > 0.99, view_a > 0.99)
    assert np.allclose(fused[warped > 0.99], 0.4)  # B's floor at its place in A
    assert np.allclose(fused[view_a > 0.99], 0.4)  # A's own
    nobody = (warped < 1e-6) & (view_a < 1e-6)
    assert np.all(fused[nobody] == 0.0)


def test_blend_pulls_back_floor_that_only_the_single_views_claim():
    joint = _square(10, 40, 10, 40, 0.9)  # PSMNet: this room
    view_a = _square(10, 50, 10, 50, 0.9)  # A's single view also calls the next room floor
    fused = blend_with_single_views(joint, view_a, np.zeros_like(joint), np.zeros(3), GRID, share=0.5)
    assert np.all(fused[15:35, 15:35] > 0.6)  # both agree: above the default threshold
    assert np.all(fused[42:48, 42:48] < 0.6)  # the single view alone: below it


def test_bad_maps_and_shares_are_refused_by_name():
    m = np.zeros((64, 64), np.float32)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        blend_with_single_views(m, m, m, np.zeros(3), GRID, share=1.5)
    with pytest.raises(ValueError, match="64 x 64"):
        blend_with_single_views(m, np.zeros((32, 32)), m, np.zeros(3), GRID)


# ---- the estimator ----------------------------------------------------------------------------------

def _models():
    torch.manual_seed(0)
    psm = PSMNet(PSMNetConfig.tiny()).eval()
    torch.manual_seed(1)
    sv = PSMNet(PSMNetConfig.tiny(single_view=True)).eval()
    return psm, sv


def _pano(h: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.resize(rng.integers(0, 256, (h // 8, h // 4, 3), dtype=np.uint8), (2 * h, h))


def test_estimator_blends_the_single_views_through_its_refined_pose():
    psm, sv = _models()
    a, b, guess, h = _pano(128, 1), _pano(128, 2), np.array([0.8, -0.4, 0.3]), 1.5
    # one pass each (mirror_tta off), so that the blend can be recomputed by hand below
    alone = PSMNetEstimator(model=psm, single_view_blend=0.0, mirror_tta=False).estimate(a, b, guess, h)
    est = PSMNetEstimator(model=psm, single_view_model=sv, single_view_blend=0.5, mirror_tta=False)
    res = est.estimate(a, b, guess, h)
    assert np.allclose(res.pose, alone.pose)  # the blend changes the layout only
    ta, tb = (est.prepare(a, b, guess, h).anchor[None], est.prepare(a, b, guess, h).secondary[None])
    with torch.no_grad():
        views = torch.sigmoid(sv(torch.cat([ta, tb]))["topdown_logits"])[:, 0].numpy()
    pose_units = np.array([res.pose[0] / h, res.pose[1] / h, res.pose[2]])
    expect = blend_with_single_views(alone.topdown_prob, views[0], views[1], pose_units, est.grid, 0.5)
    assert np.allclose(res.topdown_prob, expect, atol=1e-5)
    assert not np.allclose(res.topdown_prob, alone.topdown_prob, atol=1e-3)
    assert res.timing_ms["single_view"] > 0 and "single_view" not in alone.timing_ms


def test_a_model_passed_alone_runs_alone():
    psm, _ = _models()
    est = PSMNetEstimator(model=psm)
    assert est.single_view_blend == 0.0 and est.single_view_model is None


def test_mismatched_single_view_models_are_refused_naming_what_differs():
    psm, sv = _models()
    with pytest.raises(ValueError, match="two-view PSMNet"):
        PSMNetEstimator(model=psm, single_view_model=psm)
    big = PSMNet(PSMNetConfig.tiny(single_view=True, topdown_size=32)).eval()
    with pytest.raises(ValueError, match=r"top-down grid \(32 px"):
        PSMNetEstimator(model=psm, single_view_model=big)
    with pytest.raises(ValueError, match=r"single_view_blend must be in \[0, 1\]"):
        PSMNetEstimator(model=psm, single_view_model=sv, single_view_blend=-0.1)


def test_the_registration_aligns_the_blended_boundaries():
    """run_stages registers (1 - s) x PSMNet's + s x the single view's equirect logits: the single view's logits
    equal to PSMNet's leave the pose as it was; true floor boundaries in their place pull it to the true pose."""
    from psmnet_core.inference import run_stages
    from psmnet_core.synth import make_pair

    psm, _ = _models()
    est = PSMNetEstimator(model=psm, single_view_blend=0.0)
    p = make_pair(11, width=128)
    h = p.camera_height
    guess_m = p.pose + np.array([0.25 * h, -0.2 * h, 0.0])
    prep = est.prepare(p.anchor_rgb, p.secondary_rgb, guess_m, h)
    a, b = prep.anchor[None], prep.secondary[None]
    guess = torch.as_tensor(prep.pose_units[None], dtype=torch.float32)

    def logits(mask):
        return torch.as_tensor(np.where(mask, 8.0, -8.0), dtype=torch.float32)[None, None]

    with torch.no_grad():
        stage = psm.pose_stage(a, b, guess)
        base, _ = run_stages(psm, a, b, guess, "sp2+align")
        same, _ = run_stages(psm, a, b, guess, "sp2+align",
                             single_view_equi=(stage.equi_logits_anchor, stage.equi_logits_secondary),
                             single_view_share=0.7)
        truth = (logits(p.floor_mask_anchor), logits(p.floor_mask_secondary))
        fitted, _ = run_stages(psm, a, b, guess, "sp2+align", single_view_equi=truth, single_view_share=1.0)
    assert torch.allclose(same["pose"], base["pose"], atol=1e-5)
    true_units = np.array([p.pose[0] / h, p.pose[1] / h, p.pose[2]])
    err = np.hypot(*(fitted["pose"][0, :2].double().numpy() - true_units[:2]))
    err_base = np.hypot(*(base["pose"][0, :2].double().numpy() - true_units[:2]))
    assert err < 0.08 and err < 0.5 * err_base


def test_single_view_layout_is_the_blend_s_single_view_polygon_in_metres():
    from psmnet_core.layout.postprocess import mask_to_polygon
    from psmnet_core.layout.view_fusion import single_view_outputs

    psm, sv = _models()
    est = PSMNetEstimator(model=psm, single_view_model=sv, mask_threshold=0.5)  # the random model's maps sit near 0.5
    img, h = _pano(128, 7), 1.4
    x = est.prepare(img, img, np.zeros(3), h).anchor[None]
    with torch.no_grad():
        prob = single_view_outputs(sv, x, mirror=True)["topdown_prob"][0][0]
    expect = mask_to_polygon(prob, est.grid, threshold=est.mask_threshold).polygon * h
    got = est.single_view_layout(img, h)
    assert len(got) >= 3 and got.shape == expect.shape and np.allclose(got, expect)
    # a floor plan's own level: the same map cut at another threshold (the random model's map lies in 0.575-0.6)
    level = float(np.median(prob))
    tight = mask_to_polygon(prob, est.grid, threshold=level).polygon * h
    assert not (tight.shape == expect.shape and np.allclose(tight, expect))  # a different polygon
    got = est.single_view_layout(img, h, mask_threshold=level)
    assert got.shape == tight.shape and np.allclose(got, tight)
    with pytest.raises(ValueError, match="mask_threshold"):
        est.single_view_layout(img, h, mask_threshold=1.0)
    with pytest.raises(ValueError, match="no single-view model"):
        PSMNetEstimator(model=psm).single_view_layout(img, h)


def test_single_view_passes_are_the_plain_and_the_mirrored_pass():
    """``equi_passes``: the plain pass and the mirrored one turned back, whose mean is ``equi_logits``; and the
    registration's members are PSMNet's logits with both."""
    from psmnet_core.inference import boundary_members
    from psmnet_core.layout.mirror import mirror_panoramas, unmirror_equirect
    from psmnet_core.layout.view_fusion import single_view_outputs

    psm, sv = _models()
    est = PSMNetEstimator(model=psm, single_view_model=sv)
    pairs = [est.prepare(_pano(128, s), _pano(128, s + 1), np.zeros(3), 1.4) for s in (3, 5)]
    a = torch.stack([p.anchor for p in pairs])
    b = torch.stack([p.secondary for p in pairs])
    with torch.no_grad():
        out = single_view_outputs(sv, a, b, mirror=True)
        plain = sv(a)["equi_logits_anchor"]
        mirrored = unmirror_equirect(sv(mirror_panoramas(b))["equi_logits_anchor"])
        stage = psm.pose_stage(a, b, torch.zeros(2, 3))
        alone = single_view_outputs(sv, a, mirror=False)
    (pa, pa_m), (pb, pb_m) = out["equi_passes"]
    assert pa.shape == (2, 1) + a.shape[2:] and torch.allclose(pa, plain, atol=1e-5)
    assert torch.allclose(pb_m, mirrored, atol=1e-5)
    assert not torch.allclose(pb, pb_m)  # a random model is no mirror image of itself
    assert torch.allclose(out["equi_logits"][1], 0.5 * (pb + pb_m))
    members = boundary_members(stage, out["equi_passes"], 0.5)
    assert [len(m) for m in members] == [3, 3] and members[0][0] is stage.equi_logits_anchor
    assert boundary_members(stage, out["equi_passes"], 0.0) is None  # nothing blended: nothing to compare
    assert len(alone["equi_passes"][0]) == 1 and alone["equi_passes"][1] is None
    assert torch.allclose(alone["equi_passes"][0][0], plain, atol=1e-5)


def test_the_refiner_widens_the_covariance_where_the_members_disagree():
    """BoundaryPoseRefiner with members: the same poses as without, a larger covariance where they disagree."""
    from psmnet_core.pose.pose_align import AlignConfig, BoundaryPoseRefiner
    from psmnet_core.synth import make_pair

    pairs = [make_pair(s, width=256) for s in (0, 1)]
    logit = lambda m: torch.from_numpy(np.where(m, 6.0, -6.0).astype(np.float32))[None, None]
    la = torch.cat([logit(p.floor_mask_anchor) for p in pairs])
    lb = torch.cat([logit(p.floor_mask_secondary) for p in pairs])
    # a member that puts the floor of every column 4 rows further out
    shifted = la.clone()
    for k, p in enumerate(pairs):
        m = p.floor_mask_anchor
        for c in range(m.shape[1]):
            wall = np.nonzero(~m[64:, c])[0]  # the wall rows below the horizon
            if len(wall):
                top = 64 + wall[-1]  # the lowest wall row: the boundary
                shifted[k, 0, top - 3:top + 1, c] = 6.0
    pose = torch.tensor([[p.pose[0] / p.camera_height + 0.2, p.pose[1] / p.camera_height, p.pose[2]] for p in pairs])
    cfg = AlignConfig(fix_yaw=True)
    ref = BoundaryPoseRefiner(cfg)
    out0 = ref(pose, la, lb).clone()
    res0 = [r for r, _ in ref.results]
    out1 = ref(pose, la, lb, members=([la, shifted], [lb, lb]))
    res1 = [r for r, _ in ref.results]
    out2 = ref(pose, la, lb, members=([la, la], [lb, lb]))  # members that agree
    res2 = [r for r, _ in ref.results]
    assert torch.equal(out0, out1) and torch.equal(out0, out2)
    for r0, r1, r2 in zip(res0, res1, res2):
        assert r0.reliable and r1.reliable and r0.score == r1.score == r2.score
        # agreeing members: about the plain covariance times the scale; disagreeing ones: more
        assert abs(np.trace(r2.covariance) / (cfg.spread_covariance_scale * np.trace(r0.covariance)) - 1) < 0.1
        assert np.trace(r1.covariance) > 1.2 * np.trace(r2.covariance)
