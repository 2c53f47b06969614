"""The wide translation search's candidates checked against the pose graph (psmnet_core.floorplan.candidates)."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from psmnet_core.estimate import TranslationCandidate
from psmnet_core.floorplan import cli
from psmnet_core.floorplan.candidates import (CandidateConfig, choose_candidates, demote_ambiguous, is_ambiguous,
                                            relative_translation_covariances)
from psmnet_core.floorplan.graph import GraphConfig, PairMeasurement, measurement_from_truth, optimise_tour
from psmnet_core.floorplan.rooms import RoomConfig
from psmnet_core.floorplan.tour import DriftModel, Tour, TourPano, drift_poses, relative_guess
from psmnet_core.geometry import pose2d

DRIFT = DriftModel(0.15, 2.0)
TRUE_SIGMA = 0.02  # the exact pairs' stated sigma (m); the candidates' too


def _two_rooms() -> Tour:
    """Four panoramas in one room, four in the next (4 m on), the step between the rooms drifted by 2 m."""
    xs = np.array([0.0, 1.0, 1.0, 0.0, 4.0, 5.0, 5.0, 4.0])
    ys = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0])
    true = np.stack([xs, ys, np.linspace(0.0, 0.7, 8)], -1)
    steps = [pose2d.compose(pose2d.invert(true[k]), true[k + 1]) for k in range(7)]
    steps[3] = steps[3] + np.array([1.2, -1.6, 0.0])  # 2 m off across the door
    guess = [true[0]]
    for s in steps:
        guess.append(pose2d.compose(guess[-1], s))
    panos = [TourPano(f"p{k}", Path(f"p{k}.png"), np.asarray(guess[k]), 1.5, true[k], "A" if k < 4 else "B")
             for k in range(8)]
    return Tour(panos, "synthetic")


def _measurements(tour: Tour, with_candidates: bool = True) -> list:
    """Exact pairs in each room; across the door only the yaw (the registration failed) and two candidates: the
    truth, and a better-scoring fit 5 m from where the graph places B."""
    ms = []
    for a in range(8):
        for b in range(a + 1, 8):
            m = measurement_from_truth(tour.true_poses, a, b, TRUE_SIGMA, 0.01)
            if (a < 4) == (b < 4):
                ms.append(m)
                continue
            guess = relative_guess(tour, a, b)
            cov = np.diag([TRUE_SIGMA ** 2, TRUE_SIGMA ** 2, 0.01 ** 2])
            wrong = guess.copy()
            wrong[0] += 5.0
            wrong[2] = m.pose[2]
            cands = (TranslationCandidate(wrong, cov, 0.9), TranslationCandidate(m.pose.copy(), cov, 0.7))
            ms.append(dataclasses.replace(m, pose=np.array([guess[0], guess[1], m.pose[2]]),
                                          translation_registered=False, candidates=cands if with_candidates else ()))
    return ms


def test_relative_covariance_of_an_odometry_chain_is_the_step_noise():
    """With odometry alone, B's position relative to A one step on is uncertain by exactly that step's noise."""
    true = np.stack([np.arange(5.0), np.zeros(5), np.linspace(0, 1, 5)], -1)
    guess = drift_poses(true, DRIFT, 1)
    res = optimise_tour(guess, [], DRIFT)
    covs = relative_translation_covariances(guess, [], res.poses, [(1, 2), (2, 3)], DRIFT)
    for (a, b), cov in zip([(1, 2), (2, 3)], covs):
        step = pose2d.compose(pose2d.invert(guess[a]), guess[b])
        s = DRIFT.step_sigmas(step)
        np.testing.assert_allclose(cov, np.diag([s[0] ** 2, s[1] ** 2]), rtol=1e-6, atol=1e-12)
    # two steps on: more than either step alone (both steps' noise, the first's turned by the yaw between)
    two = relative_translation_covariances(guess, [], res.poses, [(1, 3)], DRIFT)[0]
    assert np.trace(two) > max(np.trace(c) for c in covs)


def test_the_gate_takes_the_candidate_that_fits_the_graph_not_the_best_score():
    tour = _two_rooms()
    ms = _measurements(tour)
    first = optimise_tour(tour.guesses, ms, DRIFT)
    chosen_ms, changed = choose_candidates(tour.guesses, ms, first.poses, DRIFT)
    cross = [i for i, m in enumerate(ms) if m.candidates]
    assert changed == cross  # every pair across the door took one
    for i in cross:
        m, c = ms[i], chosen_ms[i]
        assert c.from_search and c.translation_registered and not m.from_search
        np.testing.assert_allclose(c.pose[:2], m.candidates[1].pose[:2])  # the truth, not the 0.9 fit
        assert c.pose[2] == m.pose[2]  # the yaw stays the pair's
        np.testing.assert_allclose(c.covariance[:2, :2], m.candidates[1].covariance[:2, :2])
    for i in set(range(len(ms))) - set(cross):
        assert chosen_ms[i] is ms[i]
    # a gate too tight for the 2 m drift takes nothing
    _, none = choose_candidates(tour.guesses, ms, first.poses, DRIFT, cfg=CandidateConfig(gate=0.1))
    assert none == []


def test_solve_with_candidates_puts_the_second_room_in_place():
    tour = _two_rooms()
    rooms = RoomConfig()
    searched = cli.solve(tour, _measurements(tour), [], DRIFT, GraphConfig(), rooms)
    once = cli.solve(tour, _measurements(tour), [], DRIFT, GraphConfig(), rooms, candidate_cfg=None)
    plain = cli.solve(tour, _measurements(tour, with_candidates=False), [], DRIFT, GraphConfig(), rooms)
    t_search, _ = pose2d.pose_error(searched[0].poses, tour.true_poses)
    t_once, _ = pose2d.pose_error(once[0].poses, tour.true_poses)
    t_plain, _ = pose2d.pose_error(plain[0].poses, tour.true_poses)
    assert t_search.max() < 0.05  # measured 0.003 m
    assert t_once[4:].min() > 1.0 and t_plain[4:].min() > 1.0  # the second room stays where the drift put it
    np.testing.assert_allclose(t_once, t_plain)
    assert sum(m.from_search for m in searched[3]) == 16 and not any(m.from_search for m in once[3])


def test_candidate_config_checks_its_values():
    with pytest.raises(ValueError, match="gate"):
        CandidateConfig(gate=0.0)
    with pytest.raises(ValueError, match="sigma_floor_m"):
        CandidateConfig(sigma_floor_m=-1.0)


def test_cli_reports_the_search(tmp_path):
    """psmnet-floorplan records the search's settings and which pair factors took a searched translation."""
    tour = _two_rooms()
    lines = []
    for k, p in enumerate(tour.panos):
        lines.append(json.dumps({"id": p.id, "image": f"p{k}.png", "camera_height": 1.5,
                                 "pose_guess": dict(zip("xy", map(float, p.pose_guess[:2])), yaw=float(p.pose_guess[2])),
                                 "pose_true": dict(zip("xy", map(float, p.pose_true[:2])), yaw=float(p.pose_true[2]))}))
        (tmp_path / f"p{k}.png").write_bytes(b"")  # the stub below never reads them
    path = tmp_path / "tour.jsonl"
    path.write_text("\n".join(lines) + "\n")
    by_pair = {(m.a, m.b): m for m in _measurements(tour)}

    def measure(t, a, b, guess):
        return PairMeasurement(a, a, np.zeros(3), np.eye(3)) if a == b else by_pair[(a, b)]

    out = tmp_path / "out"
    rc = cli.main([str(path), "--out", str(out), "--no-progress", "--no-single-views", "--room-layouts", "pairs",
                   "--drift-translation", "0.15", "--search-gate", "16"], measure=measure)
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    search = s["pairs"]["translation_search"]
    cross = sum((int(f["a"][1:]) < 4) != (int(f["b"][1:]) < 4) for f in s["pair_factors"])  # within 6 m: 10
    assert cross >= 8
    assert search == {"radius_m": cli.TRANSLATION_SEARCH_M, "gate": 16.0, "with_candidates": cross, "chosen": cross}
    assert sum(f["from_search"] for f in s["pair_factors"]) == cross
    assert s["pairs"]["yaw_only"] == 0 and s["pairs"]["registration_failed"] == cross
    assert s["trajectory_error"]["optimised"]["translation_rmse_m"] < 0.05


def test_the_incremental_graph_takes_the_candidates_as_keyframes_arrive():
    """The node's path: each new keyframe's candidates are checked against the graph as it stands; the second room
    lands in place, and the converged graph is the batch graph of the measurements it holds."""
    from psmnet_core.floorplan.incremental import IncrementalFloorplan

    tour = _two_rooms()
    by_pair = {(m.a, m.b): m for m in _measurements(tour)}
    fp = IncrementalFloorplan(lambda t, a, b, g: by_pair[(a, b)], drift=DRIFT, single_views=False,
                              room_cfg=RoomConfig(layouts="pairs"))
    reports = [fp.add_keyframe(p) for p in tour.panos]
    taken = sum(r.from_search for r in reports)
    assert reports[4].from_search == len(reports[4].pairs) > 0  # all its pairs cross the door
    result, _ = fp.solve()
    t, _ = pose2d.pose_error(result.poses, tour.true_poses)
    assert t.max() < 0.05
    held = fp.graph.measurements
    assert sum(m.from_search for m in held) == taken
    batch = optimise_tour(tour.guesses, held, DRIFT)
    np.testing.assert_allclose(result.poses, batch.poses, atol=1e-4)
    # the swapped-out yaw-only factors are gone from iSAM2, not left beside their replacements
    factors = fp.graph.isam.getFactorsUnsafe()
    live = sum(factors.at(i) is not None for i in range(factors.size()))
    assert live == 1 + (len(tour) - 1) + len(held)  # the prior, the odometry, one factor per pair
    assert result.error_final == pytest.approx(batch.error_final, rel=1e-6)
    # without the check the second room stays off
    off = IncrementalFloorplan(lambda t, a, b, g: by_pair[(a, b)], drift=DRIFT, single_views=False,
                               room_cfg=RoomConfig(layouts="pairs"), candidate_cfg=None)
    for p in tour.panos:
        assert off.add_keyframe(p).from_search == 0
    t_off, _ = pose2d.pose_error(off.solve()[0].poses, tour.true_poses)
    assert t_off[4:].min() > 1.0


def test_single_views_are_measured_at_the_floor_plans_own_threshold():
    """psmnet-floorplan's single views use --single-view-threshold, not the estimator's pair threshold."""
    calls = []

    class Stub:
        single_view_model = object()
        pose_refinement = "sp2+align"

        def single_view_layout(self, rgb, h, mask_threshold=None):
            calls.append(mask_threshold)
            return np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])

    m = cli.estimator_measurement(Stub(), 2, 2, np.zeros((4, 8, 3)), np.zeros((4, 8, 3)), np.zeros(3), 1.5,
                                  single_view_threshold=0.9)
    assert calls == [0.9] and m.a == m.b == 2 and len(m.layout) == 3
    cli.estimator_measurement(Stub(), 2, 2, np.zeros((4, 8, 3)), np.zeros((4, 8, 3)), np.zeros(3), 1.5)
    assert calls[-1] is None  # the estimator's own
    args = cli.build_parser().parse_args(["t.jsonl", "--out", "o"])
    assert args.single_view_threshold == cli.SINGLE_VIEW_THRESHOLD == 0.9
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["t.jsonl", "--out", "o", "--single-view-threshold", "1"])


def test_relative_covariance_turns_into_a_s_frame():
    """An anisotropic pair between two turned poses: the covariance of B's position in A's frame matches samples of
    the joint marginal (GTSAM's right perturbations X * Exp(d)) pushed through the relative pose."""
    import gtsam

    true = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 1.1], [3.0, 3.0, 2.3]])
    guess = true.copy()
    cov = np.diag([0.3 ** 2, 0.02 ** 2, 0.01 ** 2])  # long along A's x, tight across
    ms = [dataclasses.replace(measurement_from_truth(true, 1, 2), covariance=cov)]
    cfg = GraphConfig(pair_sigma_floor_m=0.0, pair_sigma_floor_deg=0.0, unregistered_translation_sigma_m=0.0)
    drift = DriftModel(0.3, 1.0)  # a small yaw noise keeps the samples in the linear range
    res = optimise_tour(guess, ms, drift, cfg)
    got = relative_translation_covariances(guess, ms, res.poses, [(1, 2), (2, 1)], drift, cfg)
    # the joint marginal, sampled
    from psmnet_core.floorplan.graph import build_graph

    g, _, _ = build_graph(guess, ms, drift, cfg)
    values = gtsam.Values()
    for k, p in enumerate(res.poses):
        values.insert(k, gtsam.Pose2(*p))
    joint = gtsam.Marginals(g, values).jointMarginalCovariance(gtsam.KeyVector([1, 2])).fullMatrix()
    rng = np.random.default_rng(0)
    d = rng.multivariate_normal(np.zeros(6), joint, 20000)
    xa, xb = values.atPose2(1), values.atPose2(2)
    for (a, b), cov_ab in zip([(1, 2), (2, 1)], got):
        pa, pb = (xa, xb) if a == 1 else (xb, xa)
        ia, ib = (0, 3) if a == 1 else (3, 0)
        t = np.array([(pa.compose(gtsam.Pose2.Expmap(s[ia:ia + 3]))).between(pb.compose(gtsam.Pose2.Expmap(s[ib:ib + 3]))).translation()
                      for s in d])
        np.testing.assert_allclose(cov_ab, np.cov(t.T), rtol=0.05, atol=2e-4)
    # the pair is long along A's x: in A's frame the x variance dominates (not in B's, turned by 1.2 rad)
    assert got[0][0, 0] > 5 * got[0][1, 1]


def _one_room_with_a_wrong_registration(other_score: float):
    """Five panoramas in one room, every pair registered exactly but for (0, 4), registered 1.5 m off; its search
    found its own (wrong) fit, scored 0.8, and the true place, scored ``other_score``."""
    true = np.stack([np.array([0.0, 1.0, 2.0, 2.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0, 1.0]),
                     np.linspace(0.0, 0.4, 5)], -1)
    tour = Tour([TourPano(f"p{k}", Path(f"p{k}.png"), drift_poses(true, DRIFT, 3)[k], 1.5, true[k], "A")
                 for k in range(5)], "synthetic")
    cov = np.diag([TRUE_SIGMA ** 2, TRUE_SIGMA ** 2, 0.01 ** 2])
    ms = []
    for a in range(5):
        for b in range(a + 1, 5):
            m = measurement_from_truth(true, a, b, TRUE_SIGMA, 0.01)
            if (a, b) == (0, 4):
                wrong = m.pose + np.array([1.2, -0.9, 0.0])
                m = dataclasses.replace(m, pose=wrong, candidates=(TranslationCandidate(wrong, cov, 0.8),
                                                                   TranslationCandidate(m.pose.copy(), cov, other_score)))
            ms.append(m)
    return tour, ms


def test_an_ambiguous_registration_is_gated_like_a_failed_one():
    """A registered pair whose search found a near-equal fit elsewhere gives its yaw alone in the first pass and
    then takes the fit that agrees with the other pairs; with the option off (the default) it stays as registered."""
    tour, ms = _one_room_with_a_wrong_registration(0.78)
    cfg = CandidateConfig(ambiguous_margin=0.05)
    assert [i for i, m in enumerate(ms) if is_ambiguous(m, cfg)] == [3]  # (0, 4) is the fourth pair
    assert not any(is_ambiguous(m) for m in ms)  # off by default
    demoted, changed = demote_ambiguous(ms, cfg)
    assert changed == [3] and not demoted[3].translation_registered and demoted[3].candidates == ms[3].candidates
    assert all(demoted[i] is ms[i] for i in range(len(ms)) if i != 3)

    gated = cli.solve(tour, ms, [], DRIFT, GraphConfig(), RoomConfig(), cfg)
    plain = cli.solve(tour, ms, [], DRIFT, GraphConfig(), RoomConfig())
    exact = [measurement_from_truth(tour.true_poses, m.a, m.b, TRUE_SIGMA, 0.01) for m in ms]
    t_gated, _ = pose2d.pose_error(gated[0].poses, tour.true_poses)
    t_plain, _ = pose2d.pose_error(plain[0].poses, tour.true_poses)
    t_exact, _ = pose2d.pose_error(optimise_tour(tour.guesses, exact, DRIFT).poses, tour.true_poses)
    # the true fit taken: the graph of exact pairs exactly (the odometry's drift leaves it a few cm off the truth)
    np.testing.assert_allclose(t_gated, t_exact, atol=1e-6)
    assert t_plain.max() > t_exact.max() + 0.05  # the wrong registration pulls the room (measured 0.106 m, 0.042 exact)
    taken = gated[3][3]
    assert taken.from_search and taken.translation_registered
    np.testing.assert_allclose(taken.pose[:2], ms[3].candidates[1].pose[:2])


def test_a_clear_registration_is_not_ambiguous():
    """The other fit scores well below the pair's own (or lies near it): the registration is trusted as it is."""
    _, ms = _one_room_with_a_wrong_registration(0.6)
    assert not is_ambiguous(ms[3], CandidateConfig(ambiguous_margin=0.05))
    assert is_ambiguous(ms[3], CandidateConfig(ambiguous_margin=0.25))
    near = dataclasses.replace(ms[3], candidates=(ms[3].candidates[0], TranslationCandidate(
        ms[3].pose + np.array([0.3, 0.0, 0.0]), ms[3].candidates[0].covariance, 0.8)))
    assert not is_ambiguous(near, CandidateConfig(ambiguous_margin=0.05))  # 0.3 m: the same place
    unregistered = dataclasses.replace(ms[3], translation_registered=False)
    assert not is_ambiguous(unregistered, CandidateConfig(ambiguous_margin=0.05))  # a failed pair is searched anyway
    m = ms[3]
    own, rival = m.candidates
    cfg = CandidateConfig(ambiguous_margin=0.25)
    # a rival the gate could not take (below min_score) does not make the pair ambiguous
    low_rival = dataclasses.replace(m, candidates=(own, dataclasses.replace(rival, score=0.59)))
    assert not is_ambiguous(low_rival, cfg)
    # nor does any rival when the pair's own fit is below min_score: the gate could not take it back
    low_own = dataclasses.replace(m, candidates=(dataclasses.replace(own, score=0.55), dataclasses.replace(rival, score=0.6)))
    assert not is_ambiguous(low_own, cfg)
    # the first candidate must be the pair's own fit (at its pose)
    moved = dataclasses.replace(m, candidates=(dataclasses.replace(own, pose=own.pose + np.array([0.1, 0.0, 0.0])), rival))
    assert not is_ambiguous(moved, cfg)
    for bad in ({"ambiguous_margin": -0.1}, {"ambiguous_margin": float("nan")}, {"ambiguous_margin": 3.0}):
        with pytest.raises(ValueError, match="ambiguous_margin"):
            CandidateConfig(**bad)
    for bad in (-1.0, 0.0, float("inf")):
        with pytest.raises(ValueError, match="ambiguous_distance_m"):
            CandidateConfig(ambiguous_distance_m=bad)


def test_registered_pairs_candidates_change_nothing_while_the_gate_is_off():
    """With ``ambiguous_margin`` None (the default) a registered pair's candidates are never used: the graph, the
    chosen measurements and the rooms are those of the same pairs without them."""
    tour, ms = _one_room_with_a_wrong_registration(0.78)
    bare = [dataclasses.replace(m, candidates=()) for m in ms]
    with_c = cli.solve(tour, ms, [], DRIFT, GraphConfig(), RoomConfig())
    without = cli.solve(tour, bare, [], DRIFT, GraphConfig(), RoomConfig())
    np.testing.assert_array_equal(with_c[0].poses, without[0].poses)
    assert not any(m.from_search for m in with_c[3])
    assert [m.translation_registered for m in with_c[3]] == [True] * len(ms)


def test_estimator_measurement_keeps_a_registered_pairs_candidates():
    """psmnet-floorplan's measurement carries the estimate's candidates whether or not the registration held."""
    from types import SimpleNamespace

    cand = TranslationCandidate(np.array([1.0, 0.0, 0.1]), np.eye(3) * 1e-3, 0.9)

    class Stub:
        pose_refinement = "sp2+align"
        single_view_model = None

        def __init__(self, reliable):
            self.reliable = reliable

        def estimate(self, *_):
            return SimpleNamespace(pose=np.array([1.0, 0.0, 0.1]), covariance=np.eye(3) * 1e-2,
                                   layout=np.zeros((0, 2)), refinement={"reliable": self.reliable},
                                   translation_candidates=[cand])

    img = np.zeros((4, 8, 3), np.uint8)
    for reliable in (True, False):
        m = cli.estimator_measurement(Stub(reliable), 0, 1, img, img, np.zeros(3), 1.5)
        assert m.translation_registered is reliable and m.candidates == (cand,)


def test_the_incremental_graph_gates_an_ambiguous_registration():
    """The node's path demotes an ambiguous registration as psmnet-floorplan does, and takes the fit that agrees."""
    from psmnet_core.floorplan.incremental import IncrementalFloorplan

    tour, ms = _one_room_with_a_wrong_registration(0.78)
    by_pair = {(m.a, m.b): m for m in ms}
    cfg = CandidateConfig(ambiguous_margin=0.05)
    fp = IncrementalFloorplan(lambda t, a, b, g: by_pair[(a, b)], drift=DRIFT, single_views=False,
                              room_cfg=RoomConfig(layouts="pairs"), candidate_cfg=cfg)
    reports = [fp.add_keyframe(p) for p in tour.panos]
    assert [r.from_search for r in reports] == [0, 0, 0, 0, 1]  # (0, 4) arrives with the last keyframe
    result, _ = fp.solve()
    batch = cli.solve(tour, ms, [], DRIFT, GraphConfig(), RoomConfig(layouts="pairs"), cfg)[0]
    np.testing.assert_allclose(result.poses, batch.poses, atol=1e-4)
