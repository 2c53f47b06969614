"""Geometric pose refinement (psmnet_core.pose.pose_align) and the estimator's "sp2+align" option."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from psmnet_core.geometry import pose2d
from psmnet_core.inference import PSMNetEstimator
from psmnet_core.model import PSMNet
from psmnet_core.pose.pose_align import (UNCONFIRMED_SPREAD, AlignConfig, align_pose, boundary_spread,
                                         extract_boundary, grid_offsets, search_translation)
from psmnet_core.synth import make_pair
from psmnet_core.synth.visibility import floor_mask_among_walls

# the first eight seeds whose overlap is high or medium (low-overlap pairs are not expected to align)
SEEDS = (0, 1, 3, 5, 6, 8, 9, 10)
TOL_M, TOL_DEG = 0.10, 2.0


def _perturbation(seed: int, h: float) -> np.ndarray:
    """0.5 m in a seed-dependent direction and 20 degrees, in camera-height units."""
    return np.array([0.5 * math.cos(seed) / h, 0.5 * math.sin(seed) / h, math.radians(20.0) * (1 if seed % 2 else -1)])


def _mask_from_walls(segments: np.ndarray, width: int) -> np.ndarray:
    """Equirect floor mask (H, W) of a camera at the origin among wall segments (S, 4), camera heights."""
    return floor_mask_among_walls(np.zeros(2), 0.0, segments, width)


@pytest.fixture(scope="module")
def gt_pairs():
    return [make_pair(s, width=256) for s in SEEDS]


def test_recovers_true_pose_from_gt_masks(gt_pairs):
    within, better = 0, 0
    for pair in gt_pairs:
        h = pair.camera_height
        true = np.array([pair.pose[0] / h, pair.pose[1] / h, pair.pose[2]])
        init = true + _perturbation(pair.seed, h)
        init[2] = pose2d.wrap_angle(init[2])
        res = align_pose(pair.floor_mask_anchor.astype(np.float32), pair.floor_mask_secondary.astype(np.float32), init)
        assert res.reliable, f"seed {pair.seed}: {res.reason}"
        t, r = pose2d.pose_error(res.pose, true)
        t0, r0 = pose2d.pose_error(init, true)
        within += (t * h <= TOL_M) and (r <= TOL_DEG)
        better += (t < t0) and (r < r0)
        assert res.covariance.shape == (3, 3) and np.isfinite(res.covariance).all()
        assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
        assert 0.0 < res.inlier_fraction <= 1.0
    # measured: 6 of 8 within 0.10 m / 2 deg at 128x256 (the other two 0.17 m each), all 8 better
    assert within >= 6
    assert better == len(gt_pairs)


def test_fixed_yaw_recovers_the_translation_and_keeps_the_yaw(gt_pairs):
    """With the yaw known (the wall lines), the registration moves only the translation."""
    cfg = AlignConfig(fix_yaw=True)
    within = 0
    for pair in gt_pairs:
        h = pair.camera_height
        true = np.array([pair.pose[0] / h, pair.pose[1] / h, pair.pose[2]])
        init = true + _perturbation(pair.seed, h) * np.array([1.0, 1.0, 0.0]) + np.array([0.0, 0.0, 0.01])
        res = align_pose(pair.floor_mask_anchor.astype(np.float32), pair.floor_mask_secondary.astype(np.float32), init, cfg)
        assert res.reliable, f"seed {pair.seed}: {res.reason}"
        assert res.pose[2] == init[2]  # held exactly, even 0.01 rad off
        t, _ = pose2d.pose_error(res.pose, true)
        t0, _ = pose2d.pose_error(init, true)
        assert t < t0
        within += t * h <= TOL_M
        # the registration says nothing of the yaw: only the translation block is filled
        assert np.all(res.covariance[2] == 0.0) and np.all(res.covariance[:, 2] == 0.0)
        assert np.all(np.linalg.eigvalsh(res.covariance[:2, :2]) > 0)
    # measured: 6 of 8 within 0.10 m (the other two 0.19 and 0.28 m), all 8 better
    assert within >= 6


def test_boundary_points_lie_on_the_walls():
    """A square room 2 x 2 camera heights around the camera: boundary ranges match the walls."""
    sq = np.array([[2, 2], [-2, 2], [-2, -2], [2, -2]], float)
    seg = np.concatenate([sq, np.roll(sq, -1, 0)], 1)
    mask = _mask_from_walls(seg, 512)
    bnd = extract_boundary(mask.astype(np.float32), AlignConfig())
    assert len(bnd.points) == 512
    # every point on the square's boundary: max(|x|, |y|) = 2, to within the row quantisation
    cheb = np.abs(bnd.points).max(1)
    rng = np.hypot(*bnd.points.T)
    dr = (1 + rng**2) * (math.pi / 256)  # one row's range step
    assert np.all(np.abs(cheb - 2.0) <= dr)
    # normals point back towards the camera
    assert np.all((bnd.normals * bnd.points).sum(1) < 0)


def test_empty_and_full_masks_are_unreliable():
    init = np.array([0.3, -0.2, 0.4])
    empty = np.zeros((128, 256), np.float32)
    good = make_pair(SEEDS[0], width=256).floor_mask_anchor.astype(np.float32)
    for a, b in ((empty, good), (good, empty), (np.ones_like(empty), good)):
        res = align_pose(a, b, init)
        assert not res.reliable and res.reason and "boundary points" in res.reason
        assert np.array_equal(res.pose, init)
        assert np.isnan(res.covariance).all()


def test_corridor_is_degenerate():
    """Two long parallel walls: sliding along the corridor costs nothing, so the result is unreliable."""
    seg = np.array([[-60.0, 1.5, 60.0, 1.5], [-60.0, -1.2, 60.0, -1.2]])
    m = _mask_from_walls(seg, 256).astype(np.float32)
    init = np.array([0.8, 0.1, 0.05])
    res = align_pose(m, m, init)
    assert not res.reliable
    assert "degenerate" in res.reason
    assert np.array_equal(res.pose, init)


def test_bad_inputs_raise():
    m = np.zeros((64, 128), np.float32)
    with pytest.raises(ValueError, match="pose_init_units"):
        align_pose(m, m, [0.0, 1.0])
    with pytest.raises(ValueError, match="width = 2 x height"):
        align_pose(np.zeros((64, 64)), m, [0.0, 0.0, 0.0])


# ---------------------------------------------------------------------------------------------
class _MaskModel(torch.nn.Module):
    """The tiny network with its equirect floor logits replaced by fixed (ground-truth) masks."""

    def __init__(self, net: PSMNet, mask_a: np.ndarray, mask_b: np.ndarray):
        super().__init__()
        self.net, self.cfg = net, net.cfg
        self.logit_a = torch.from_numpy(np.where(mask_a, 8.0, -8.0).astype(np.float32))[None, None]
        self.logit_b = torch.from_numpy(np.where(mask_b, 8.0, -8.0).astype(np.float32))[None, None]

    def pose_stage(self, a, b, guess):
        return dataclasses.replace(self.net.pose_stage(a, b, guess),
                                   equi_logits_anchor=self.logit_a.expand(len(a), -1, -1, -1),
                                   equi_logits_secondary=self.logit_b.expand(len(a), -1, -1, -1),
                                   pose=guess)  # an SP2 that changes nothing

    def layout_stage(self, stage, b, pose):
        return self.net.layout_stage(stage, b, pose)


def test_estimator_sp2_align_end_to_end(tiny_ckpt):
    pair = make_pair(SEEDS[0], width=128)  # the tiny model's input size
    est = PSMNetEstimator(tiny_ckpt, pose_refinement="sp2+align")
    res = est.estimate(pair.anchor_rgb, pair.secondary_rgb, (0.4, -0.3, 0.3), pair.camera_height)
    assert np.isfinite(res.pose).all() and np.isfinite(res.covariance).all()
    assert res.covariance.shape == (3, 3)
    assert "align" in res.timing_ms and res.timing_ms["align"] >= 0
    assert res.refinement is not None and res.refinement["method"] in ("align", "sp2")
    assert "pose_refinement" in res.to_json("p")
    sp2 = PSMNetEstimator(tiny_ckpt, pose_refinement="sp2", yaw_from_lines=False).estimate(
        pair.anchor_rgb, pair.secondary_rgb, (0.4, -0.3, 0.3), pair.camera_height)
    assert sp2.refinement is None and "align" not in sp2.timing_ms
    # "none": the guess is taken as exact, the layout is drawn through it
    known = PSMNetEstimator(tiny_ckpt, pose_refinement="none").estimate(
        pair.anchor_rgb, pair.secondary_rgb, (0.4, -0.3, 0.3), pair.camera_height)
    assert known.pose == pytest.approx([0.4, -0.3, 0.3], abs=1e-6)
    assert not np.allclose(sp2.pose, known.pose, atol=1e-6)  # the (untrained) SP2 moves the guess
    with pytest.raises(ValueError, match="pose_refinement"):
        PSMNetEstimator(tiny_ckpt, pose_refinement="icp")


def _pair_with_true_masks(tiny_ckpt):
    """A synthetic pair, its camera height and a network whose floor logits are the pair's true masks (the
    registration then sees clean boundaries)."""
    pair = make_pair(SEEDS[0], width=128)
    net = PSMNetEstimator(tiny_ckpt, pose_refinement="sp2").model
    return pair, pair.camera_height, _MaskModel(net, pair.floor_mask_anchor, pair.floor_mask_secondary)


def test_estimator_uses_alignment_when_reliable(tiny_ckpt):
    pair, h, model = _pair_with_true_masks(tiny_ckpt)
    est = PSMNetEstimator(model=model, pose_refinement="sp2+align")
    guess = pair.pose + _perturbation(pair.seed, 1.0)  # metres
    res = est.estimate(pair.anchor_rgb, pair.secondary_rgb, guess, h)
    assert res.refinement["reliable"] and res.refinement["method"] == "align"
    t, r = pose2d.pose_error(res.pose, pair.pose)
    t0, r0 = pose2d.pose_error(guess, pair.pose)
    assert t < 0.5 * t0 and r < 0.5 * r0
    # the alignment's covariance (metres), not the network's diagonal one
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
    assert not np.allclose(res.covariance, np.diag(np.diag(res.covariance)))


def test_the_windowed_nearest_grid_matches_the_whole_square_within_reach():
    """The nearest-point grid spans only the points' box plus ``reach``: inside that reach it names
    the same nearest point as a grid over the whole square, beyond it no point (-1)."""
    from psmnet_core.pose.pose_align import _NearestGrid

    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-3.0, 2.0, (150, 2)), [[0.5, 0.5], [0.5, 0.5]]])  # one cell twice
    full = _NearestGrid(pts, 0.04, 9.0)
    small = _NearestGrid(pts, 0.04, 9.0, reach=1.0)
    assert small.index.size < 0.3 * full.index.size
    q = rng.uniform(-9.5, 9.5, (20000, 2))
    a, b = full.query(q), small.query(q)
    near = np.hypot(*(q[:, None, :] - pts[None]).transpose(2, 0, 1)).min(1)
    assert (a[near <= 1.0] == b[near <= 1.0]).all() and (a[near <= 1.0] >= 0).all()
    far = np.array([[8.5, 8.5], [-8.0, 0.0], [0.0, 6.0]])  # well beyond the box [-3, 2]^2 plus reach
    assert (small.query(far) == -1).all() and (full.query(far) >= 0).all()
    assert (b[(b >= 0)] == a[(b >= 0)]).all()  # where the window answers, it answers as the whole square
    outside = np.abs(q).max(1) > 9.0
    assert (a[outside] == -1).all() and (b[outside] == -1).all()
    # the last point of a shared cell is the one named, as before
    assert full.query(np.array([[0.5, 0.5]]))[0] == small.query(np.array([[0.5, 0.5]]))[0] == len(pts) - 1


def test_search_translation_finds_a_pose_beyond_the_registrations_reach(gt_pairs):
    """From 2 m off (beyond the 1-unit move one start allows), align_pose refuses and the wide search finds the
    true translation among its candidates, with the yaw held and every candidate reliable and distinct."""
    cfg = AlignConfig(fix_yaw=True)
    found = 0
    for pair in gt_pairs:
        h = pair.camera_height
        true = np.array([pair.pose[0] / h, pair.pose[1] / h, pair.pose[2]])
        off = np.array([2.0 * math.cos(pair.seed + 1) / h, 2.0 * math.sin(pair.seed + 1) / h, 0.0])
        init = true + off
        prob_a = pair.floor_mask_anchor.astype(np.float32)
        prob_b = pair.floor_mask_secondary.astype(np.float32)
        single = align_pose(prob_a, prob_b, init, cfg)
        assert not single.reliable or pose2d.pose_error(single.pose, true)[0] * h > TOL_M
        cands = search_translation(prob_a, prob_b, init, 2.5 / h, 0.5 / h, cfg)
        assert all(c.reliable and c.pose[2] == init[2] for c in cands)
        assert [c.score for c in cands] == sorted((c.score for c in cands), reverse=True)
        for i, c in enumerate(cands):
            assert all(np.hypot(*(c.pose[:2] - d.pose[:2])) > 0.5 / h / 3 for d in cands[:i])
        found += bool(cands) and pose2d.pose_error(cands[0].pose, true)[0] * h <= TOL_M
        if cands:  # a known place left out: the best fit goes, the others stay as they were
            rest = search_translation(prob_a, prob_b, init, 2.5 / h, 0.5 / h, cfg, exclude=[cands[0].pose])
            assert [r.pose.tolist() for r in rest] == [c.pose.tolist() for c in cands[1:]]
    # measured: the best candidate within 0.10 m in 6 of the 8 pairs (the other two 0.17 and 0.29 m); two
    # pairs have a second, wrong candidate 2.2 and 2.9 m away
    assert found >= 6


def test_search_translation_checks_its_arguments(gt_pairs):
    pair = gt_pairs[0]
    m = pair.floor_mask_anchor.astype(np.float32)
    with pytest.raises(ValueError, match="radius"):
        search_translation(m, m, np.zeros(3), -1.0, 0.5)
    with pytest.raises(ValueError, match="step"):
        search_translation(m, m, np.zeros(3), 1.0, 0.0)
    with pytest.raises(ValueError, match="three finite"):
        search_translation(m, m, np.array([0.0, np.nan, 0.0]), 1.0, 0.5)
    # no floor boundary: nothing to register, no candidate
    assert search_translation(np.zeros_like(m), m, np.zeros(3), 1.0, 0.5) == []


def test_estimator_searches_wider_where_the_registration_fails(tiny_ckpt):
    """``translation_search_m``: a guess 2 m off (beyond one registration's reach) fails the registration; the
    estimator's wide search then returns the true translation among its candidates, the yaw held."""
    from psmnet_core.inference import LINE_YAW_SIGMA_RAD

    pair, h, model = _pair_with_true_masks(tiny_ckpt)
    guess = np.asarray(pair.pose, np.float64) + np.array([1.6, -1.2, 0.0])
    res = PSMNetEstimator(model=model, pose_refinement="sp2+align", translation_search_m=2.5).estimate(
        pair.anchor_rgb, pair.secondary_rgb, guess, h)
    assert res.refinement["line_yaw"] and not res.refinement["reliable"]
    assert res.translation_candidates and res.timing_ms["translation_search"] > 0
    errors = [pose2d.pose_error(c.pose, pair.pose)[0] for c in res.translation_candidates]
    assert min(errors) < 0.15  # measured: one candidate, 0.06 m off, score 0.98
    for c in res.translation_candidates:
        assert c.pose[2] == pytest.approx(res.pose[2], abs=1e-9)
        assert c.covariance[2, 2] == pytest.approx(LINE_YAW_SIGMA_RAD ** 2)
        assert np.all(np.linalg.eigvalsh(c.covariance[:2, :2]) > 0)
    # off by default; refused beyond the largest pose the estimator takes
    plain = PSMNetEstimator(model=model, pose_refinement="sp2+align").estimate(pair.anchor_rgb, pair.secondary_rgb, guess, h)
    assert plain.translation_candidates == [] and "translation_search" not in plain.timing_ms
    np.testing.assert_allclose(plain.pose, res.pose)
    with pytest.raises(ValueError, match="translation_search_m"):
        PSMNetEstimator(model=model, translation_search_m=1e4)


def test_estimator_searches_around_registered_pairs_when_asked(tiny_ckpt):
    """``translation_search_registered``: a registered pair also gets the search's fits, its own fit first (the
    estimate's pose, the registration's score and covariance); off, a registered pair has none."""
    from psmnet_core.inference import LINE_YAW_SIGMA_RAD

    pair, h, model = _pair_with_true_masks(tiny_ckpt)
    guess = np.asarray(pair.pose, np.float64) + np.array([0.15, -0.1, 0.0])
    plain = PSMNetEstimator(model=model, pose_refinement="sp2+align", translation_search_m=2.5).estimate(
        pair.anchor_rgb, pair.secondary_rgb, guess, h)
    assert plain.refinement["reliable"] and plain.translation_candidates == []
    res = PSMNetEstimator(model=model, pose_refinement="sp2+align", translation_search_m=2.5,
                          translation_search_registered=True).estimate(pair.anchor_rgb, pair.secondary_rgb, guess, h)
    np.testing.assert_allclose(res.pose, plain.pose)  # the search changes no estimate
    own = res.translation_candidates[0]
    np.testing.assert_allclose(own.pose, res.pose, atol=1e-9)
    assert own.score == pytest.approx(res.refinement["score"])
    np.testing.assert_allclose(own.covariance[:2, :2], res.covariance[:2, :2], rtol=1e-9)
    assert own.covariance[2, 2] == pytest.approx(LINE_YAW_SIGMA_RAD ** 2) and own.covariance[0, 2] == 0.0
    # the search finds that place again from the grid's middle start; that fit is dropped, not listed twice
    assert all(np.hypot(*(c.pose[:2] - own.pose[:2])) > 0.5 / 3 for c in res.translation_candidates[1:])
    assert res.timing_ms["translation_search"] > 0


def test_the_search_grid_reaches_its_edge_at_every_camera_height():
    """2.5 m in 0.5 m steps is 11 starts a side whatever the camera height that turns metres into units."""
    for h in np.arange(1.0, 2.0, 0.01):
        offsets = grid_offsets(2.5 / h, 0.5 / h)
        assert len(offsets) == 11, h
        assert offsets[-1] * h == pytest.approx(2.5) and offsets[0] == -offsets[-1]
    assert len(grid_offsets(0.0, 0.5)) == 1 and len(grid_offsets(0.4, 0.5)) == 1


def _moved_wall(mask: np.ndarray, cols: slice, rows_up: int) -> np.ndarray:
    """The mask with the floor of some columns reaching ``rows_up`` rows further towards the horizon."""
    out = mask.copy().astype(np.float32)
    h = mask.shape[0]
    for c in range(mask.shape[1])[cols]:
        floor = np.nonzero(mask[h // 2:, c] < 0.5)[0]  # wall rows below the horizon, top to bottom
        if len(floor):
            top = h // 2 + floor[-1]  # the lowest wall row: the boundary
            out[max(h // 2 + 1, top - rows_up):top + 1, c] = 1.0
    return out


def test_boundary_spread_measures_where_the_members_disagree(gt_pairs):
    pair = gt_pairs[0]
    base = pair.floor_mask_anchor.astype(np.float32)
    cfg = AlignConfig()
    assert np.all(boundary_spread([base, base, base], cfg) == 0.0)
    moved = _moved_wall(base, slice(40, 80), 3)
    spread = boundary_spread([base, moved], cfg)
    r0 = extract_boundary(base, cfg).free_range
    r1 = extract_boundary(moved, cfg).free_range
    both = np.isfinite(r0) & np.isfinite(r1)
    assert np.allclose(spread[both], np.abs(np.log(np.minimum(r1, cfg.max_distance) / np.minimum(r0, cfg.max_distance)))[both])
    assert spread[45:75].min() > 0.05 and np.all(spread[100:] == 0.0)
    # a column only one member has a boundary in gets the largest spread any column has
    blank = moved.copy()
    blank[:, 200:210] = 0.0  # no floor under the camera: no boundary there
    s2 = boundary_spread([base, blank], cfg)
    assert np.all(s2[200:210] == s2.max()) and s2.max() == spread.max()
    # floor to the horizon counts as a boundary at max_distance
    gone = base.copy()
    gone[:, 200:210] = 1.0
    s3 = boundary_spread([base, gone], cfg)
    assert np.allclose(s3[200:210], np.log(cfg.max_distance / r0[200:210]))
    with pytest.raises(ValueError, match="one value per column"):
        extract_boundary(base, cfg, spread=np.zeros(7))


def test_the_boundary_spread_widens_the_covariance_not_the_pose(gt_pairs):
    """Where the members disagree the covariance grows, and more with a larger disagreement; the registered pose,
    score and reliability are those without the spread."""
    for pair in gt_pairs[:4]:
        h = pair.camera_height
        true = np.array([pair.pose[0] / h, pair.pose[1] / h, pair.pose[2]])
        init = true + _perturbation(pair.seed, h) * np.array([1.0, 1.0, 0.0])
        a = pair.floor_mask_anchor.astype(np.float32)
        b = pair.floor_mask_secondary.astype(np.float32)
        cfg = AlignConfig(fix_yaw=True)
        plain = align_pose(a, b, init, dataclasses.replace(cfg, spread_weight=0.0))
        assert plain.reliable, plain.reason
        zero = align_pose(a, b, init, cfg, np.zeros(a.shape[1]), np.zeros(b.shape[1]))
        # no disagreement: the plain covariance times spread_covariance_scale (up to where it is linearised: the
        # plain one at the fit's last step, this one at its end; measured within 3 %)
        ratio = np.trace(zero.covariance) / (cfg.spread_covariance_scale * np.trace(plain.covariance))
        assert abs(ratio - 1.0) < 0.1, (pair.seed, ratio)
        traces = []
        for rows in (2, 6):
            spread_a = boundary_spread([a, _moved_wall(a, slice(0, 128), rows)], cfg)
            spread_b = boundary_spread([b, _moved_wall(b, slice(128, 256), rows)], cfg)
            res = align_pose(a, b, init, cfg, spread_a, spread_b)
            off = align_pose(a, b, init, dataclasses.replace(cfg, spread_weight=0.0), spread_a, spread_b)
            assert res.reliable, res.reason
            assert np.array_equal(res.pose, plain.pose) and res.score == plain.score
            assert np.array_equal(off.covariance, plain.covariance)  # spread_weight 0: the spread is not used
            traces.append(np.trace(res.covariance))
        assert traces[1] > traces[0] > np.trace(zero.covariance), (pair.seed, traces)


def test_a_bad_boundary_spread_is_refused_and_unconfirmed_views_count_as_uncertain(gt_pairs):
    pair = gt_pairs[0]
    a = pair.floor_mask_anchor.astype(np.float32)
    cfg = AlignConfig()
    for bad, what in ((np.full(a.shape[1], np.nan), "finite"), (-np.ones(a.shape[1]), "finite and >= 0"),
                      (np.zeros((1, a.shape[1])), "one value per column")):
        with pytest.raises(ValueError, match=what):
            align_pose(a, a, np.zeros(3), cfg, bad, None)
    # members that share no boundary column confirm nothing: every column gets UNCONFIRMED_SPREAD, not 0
    blank = np.zeros_like(a)
    assert np.all(boundary_spread([a, blank], cfg) == UNCONFIRMED_SPREAD)
