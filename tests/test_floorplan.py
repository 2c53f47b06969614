"""Floor plans from a whole tour: the tour readers, the drift model, pairing, the pose graph, rooms, metrics
and psmnet-floorplan. The pair estimator is replaced by exact (or deliberately wrong) measurements where the
graph and the rooms are what is tested."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

from psmnet_core.floorplan import cli, metrics
from psmnet_core.floorplan.graph import GraphConfig, PairMeasurement, measurement_from_truth, optimise_tour
from psmnet_core.floorplan.pairs import PairingConfig, select_pairs
from psmnet_core.floorplan.rooms import RoomConfig, build_rooms, group_layouts
from psmnet_core.floorplan.tour import (DriftModel, Tour, TourPano, drift_poses, read_tour_jsonl, read_zind_tour,
                                        relative_guess)
from psmnet_core.geometry import pose2d
from psmnet_core.geometry.polygons import signed_area

EXACT = GraphConfig(pair_sigma_floor_m=0.0, pair_sigma_floor_deg=0.0)


def _iou(a, b) -> float:
    pa, pb = Polygon(a).buffer(0), Polygon(b).buffer(0)
    return pa.intersection(pb).area / pa.union(pb).area


def _loop_tour(n: int = 10, seed: int = 3) -> Tour:
    """Panoramas on a 6 m x 4 m loop, turning as they go, with drifted guesses."""
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    true = np.stack([3 * np.cos(t), 2 * np.sin(t), pose2d.wrap_angle(t + 0.3)], -1)
    guess = drift_poses(true, DriftModel(0.1, 3.0), seed)
    panos = [TourPano(f"p{k}", Path(f"p{k}.png"), guess[k], 1.5, true[k]) for k in range(n)]
    return Tour(panos, "synthetic")


def _exact(tour: Tour, pairs) -> list:
    return [measurement_from_truth(tour.true_poses, a, b) for a, b in pairs]


# ------------------------------------------------------------------------------------------------ drift model


def test_drift_keeps_first_pose_and_is_seeded():
    tour = _loop_tour()
    true = tour.true_poses
    g1, g2, g3 = (drift_poses(true, DriftModel(), s) for s in (1, 1, 2))
    np.testing.assert_array_equal(g1, g2)
    assert not np.allclose(g1, g3)
    np.testing.assert_allclose(g1[0], true[0])
    np.testing.assert_allclose(drift_poses(true, DriftModel(0.0, 0.0), 5), true, atol=1e-12)


def test_drift_step_noise_has_the_documented_scale():
    # one step of length 2 m, many seeds: sigma 0.1 x 2 m on x and y, 2 degrees on yaw
    true = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    noise = np.array([drift_poses(true, DriftModel(0.1, 2.0), s)[1] - true[1] for s in range(2000)])
    np.testing.assert_allclose(noise[:, :2].std(0), [0.2, 0.2], rtol=0.1)
    assert math.degrees(noise[:, 2].std()) == pytest.approx(2.0, rel=0.1)


# ------------------------------------------------------------------------------------------------ pose graph


def test_graph_recovers_true_poses_from_drifted_guesses():
    tour = _loop_tour()
    pairs = select_pairs(tour, PairingConfig(max_distance_m=4.5))
    assert len(pairs) > len(tour)  # loops, not a chain
    before = pose2d.pose_error(tour.guesses, tour.true_poses)
    assert before[0].max() > 0.3  # the drift is real
    res = optimise_tour(tour.guesses, _exact(tour, pairs), DriftModel(0.1, 3.0), EXACT)
    trans, rot = pose2d.pose_error(res.poses, tour.true_poses)
    assert trans.max() < 1e-3 and math.radians(rot.max()) < 1e-3
    assert not res.down_weighted and all(r.weight > 0.99 for r in res.pairs)


def test_graph_pair_pose_is_b_in_a():
    # two poses, no odometry worth speaking of: the pair factor alone decides where B goes (CONVENTIONS 3)
    guesses = np.array([[1.0, 2.0, 0.5], [1.0, 2.0, 0.5]])
    m = PairMeasurement(0, 1, np.array([1.0, 0.0, math.pi / 2]), np.diag([1e-6, 1e-6, 1e-6]))
    res = optimise_tour(guesses, [m], DriftModel(1.0, 45.0, 10.0), EXACT)
    expected = pose2d.compose(guesses[0], m.pose)
    np.testing.assert_allclose(res.poses[1, :2], expected[:2], atol=1e-4)
    assert abs(pose2d.wrap_angle(res.poses[1, 2] - expected[2])) < 1e-4


def test_robust_kernel_down_weights_a_pair_wrong_by_two_metres():
    tour = _loop_tour()
    pairs = select_pairs(tour, PairingConfig(max_distance_m=4.5))
    ms = _exact(tour, pairs)
    bad = 4
    ms[bad].pose = ms[bad].pose + np.array([2.0, 0.0, 0.0])
    res = optimise_tour(tour.guesses, ms, DriftModel(0.1, 3.0), EXACT)
    assert [r.index for r in res.down_weighted] == [bad]
    assert res.pairs[bad].weight < 0.01
    trans, rot = pose2d.pose_error(res.poses, tour.true_poses)
    # the bound the other poses keep: 1 cm and 0.1 degree
    assert trans.max() < 0.01 and rot.max() < 0.1
    # without a robust kernel (Huber so wide it never bends) the same wrong factor drags the poses away
    plain = optimise_tour(tour.guesses, ms, DriftModel(0.1, 3.0),
                          GraphConfig(robust_k=1e9, pair_sigma_floor_m=0.0, pair_sigma_floor_deg=0.0))
    assert pose2d.pose_error(plain.poses, tour.true_poses)[0].max() > 0.05


def test_a_pair_without_a_registered_translation_gives_its_yaw_alone():
    """SP2's translation where the registration failed is about the guess's: taken at its confidence it would
    hold the odometry's drift in place; the graph takes the pair's (right) yaw and leaves its translation."""
    import dataclasses

    tour = _loop_tour()
    pairs = select_pairs(tour, PairingConfig(max_distance_m=4.5))
    true, guess = tour.true_poses, tour.guesses
    ms = []
    for a, b in pairs:
        m = measurement_from_truth(true, a, b)
        drifted = relative_guess(tour, a, b)  # the guess's translation, the right yaw
        ms.append(dataclasses.replace(m, pose=np.array([drifted[0], drifted[1], m.pose[2]]),
                                      translation_registered=False))
    before_t, before_r = pose2d.pose_error(guess, true)
    yaw_only = optimise_tour(guess, ms, DriftModel(0.1, 3.0), EXACT)
    t, r = pose2d.pose_error(yaw_only.poses, true)
    # measured: the worst yaw 8.4 deg -> 0.0005 deg; translation RMS 0.68 m -> 0.50 (yaw-only) / 0.69 m (held)
    assert r.max() < 0.1 < before_r.max()  # the yaw drift is gone
    # taken as registered, the same measurements keep the guess's translations and their drift
    held = optimise_tour(guess, [dataclasses.replace(m, translation_registered=True) for m in ms],
                         DriftModel(0.1, 3.0), EXACT)
    th, _ = pose2d.pose_error(held.poses, true)
    assert np.sqrt(np.mean(th ** 2)) > 0.5 * np.sqrt(np.mean(before_t ** 2))
    assert np.sqrt(np.mean(t ** 2)) < np.sqrt(np.mean(th ** 2))
    # 0 keeps the covariance as measured
    same = optimise_tour(guess, ms, DriftModel(0.1, 3.0), dataclasses.replace(EXACT, unregistered_translation_sigma_m=0.0))
    np.testing.assert_allclose(same.poses, held.poses, atol=1e-9)


def test_only_a_reliable_registration_counts_as_a_measured_translation():
    from types import SimpleNamespace as NS

    reliable, failed = NS(refinement={"method": "align", "reliable": True}), NS(refinement={"method": "sp2", "reliable": False})
    sp2_only, none = NS(refinement={"method": "sp2", "line_yaw": True}), NS(refinement=None)
    assert cli.translation_registered(NS(pose_refinement="sp2+align"), reliable)
    assert not cli.translation_registered(NS(pose_refinement="sp2+align"), failed)
    assert not cli.translation_registered(NS(pose_refinement="sp2"), sp2_only)
    assert not cli.translation_registered(NS(pose_refinement="sp2"), none)  # SP2 without the line yaw
    assert not cli.translation_registered(NS(pose_refinement="none"), none)  # the guess itself
    # an estimator without the option (a stub) is taken at its word
    assert cli.translation_registered(NS(), none) and not cli.translation_registered(NS(), failed)


def test_graph_refuses_a_bad_pair():
    with pytest.raises(ValueError, match="does not name two panoramas"):
        optimise_tour(np.zeros((2, 3)), [PairMeasurement(0, 5, np.zeros(3), np.eye(3))])
    with pytest.raises(ValueError, match="not finite"):
        optimise_tour(np.zeros((2, 3)), [PairMeasurement(0, 1, np.zeros(3), np.full((3, 3), np.nan))])


# ------------------------------------------------------------------------------------------------ pairs


def test_pairs_distance_same_room_and_limit():
    tour = _loop_tour()
    for k, p in enumerate(tour.panos):
        p.room_true = "left" if k < 5 else "right"
    pairs = select_pairs(tour, PairingConfig(max_distance_m=3.0))
    g = tour.guesses
    assert pairs == sorted(set(pairs)) and all(a < b for a, b in pairs)
    for a in range(len(tour)):
        for b in range(a + 1, len(tour)):
            near = np.hypot(*(g[a, :2] - g[b, :2])) <= 3.0
            assert ((a, b) in pairs) == near
    same = select_pairs(tour, PairingConfig(max_distance_m=3.0, same_room=True))
    assert same and set(same) < set(pairs)
    assert all(tour.panos[a].room_true == tour.panos[b].room_true for a, b in same)
    few = select_pairs(tour, PairingConfig(max_distance_m=3.0, max_pairs=3))
    d = lambda ab: np.hypot(*(g[ab[0], :2] - g[ab[1], :2]))  # noqa: E731
    assert len(few) == 3 and max(map(d, few)) <= min(d(p) for p in pairs if p not in few)


# ------------------------------------------------------------------------------------------------ rooms


def _rect(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def test_rooms_group_merge_and_manhattan():
    # two rooms side by side; each pair sees part of its room, in its anchor's frame
    poses = np.array([[1.0, 1.0, 0.3], [2.0, 1.5, -0.4], [7.0, 1.0, 1.0], [8.0, 2.0, 2.0]])
    room_a, room_b = _rect(0, 0, 4, 3), _rect(5, 0, 10, 3)
    seen = [(0, 1, _rect(0, 0, 3.5, 3)), (1, 0, _rect(0.5, 0, 4, 3)), (2, 3, _rect(5, 0, 9, 3)),
            (3, 2, _rect(6, 0, 10, 3))]
    ms = [PairMeasurement(a, b, np.zeros(3), np.eye(3), pose2d.apply_inverse(poses[a], lay)) for a, b, lay in seen]
    rooms = build_rooms(ms, poses, 1.5)
    assert len(rooms) == 2
    assert rooms[0].panoramas == [0, 1] and rooms[1].panoramas == [2, 3]
    assert _iou(rooms[0].polygon, room_a) > 0.98 and _iou(rooms[1].polygon, room_b) > 0.98
    # a higher threshold than the layouts' overlap splits the rooms again
    assert len(group_layouts([pose2d.apply(poses[m.a], m.layout) for m in ms], 0.9)) == 4
    # placed through the wrong poses, the layouts no longer make the room
    wrong = build_rooms(ms, poses + np.array([0.0, 0.0, 0.3]), 1.5, RoomConfig(manhattan=False))
    assert max(_iou(r.polygon, room_a) for r in wrong) < 0.9


# ------------------------------------------------------------------------------------------------ metrics


def test_trajectory_error_aligns_on_the_first_pose():
    tour = _loop_tour()
    true = tour.true_poses
    moved = pose2d.compose(np.broadcast_to(np.array([5.0, -2.0, 1.0]), true.shape), true)
    assert metrics.trajectory_error(moved, true)["translation_max_m"] < 1e-9
    off = true.copy()
    off[3, 0] += 0.5
    off[4, 2] += math.radians(10)
    e = metrics.trajectory_error(off, true)
    assert e["translation_max_m"] == pytest.approx(0.5)
    assert e["rotation_max_deg"] == pytest.approx(10.0)
    assert e["translation_rmse_m"] == pytest.approx(0.5 / math.sqrt(len(true)))


def test_floorplan_iou_and_per_room():
    a, b = _rect(0, 0, 2, 2), _rect(3, 0, 5, 2)
    assert metrics.floorplan_iou([a, b], [a, b]) == pytest.approx(1.0)
    assert metrics.floorplan_iou([a], [a, b]) == pytest.approx(0.5)
    per = metrics.per_room_iou([_rect(0, 0, 2, 1), b], {"a": a, "b": b, "c": _rect(9, 9, 10, 10)})
    assert per["a"] == {"iou": pytest.approx(0.5), "room": 0}
    assert per["b"] == {"iou": pytest.approx(1.0), "room": 1}
    assert per["c"] == {"iou": 0.0, "room": None}


# ------------------------------------------------------------------------------------------------ readers


def test_zind_reader_places_every_room_consistently(zind_sample_dir):
    tour = read_zind_tour(zind_sample_dir, DriftModel(), seed=0)
    assert len(tour) == 32 and not tour.skipped and len(tour.rooms_true) == 15
    np.testing.assert_allclose(tour.panos[0].pose_true, 0.0, atol=1e-12)  # the map is the first pano's frame
    np.testing.assert_allclose(tour.panos[0].pose_guess, tour.panos[0].pose_true)
    assert tour.panos[0].camera_height == pytest.approx(0.4042260417272217 * 3.550087732889448)
    checked = 0
    for p in tour.panos:
        for q in tour.panos:
            if p is not q and p.room_true == q.room_true:
                assert _iou(p.footprint_true, q.footprint_true) >= 0.999, (p.id, q.id)
                checked += 1
    assert checked == 2 * 83  # every same-room pair of the tour, both ways (CONVENTIONS 6)
    # the guesses drift: not the truth, and more so at the end of the tour
    err = pose2d.pose_error(tour.guesses, tour.true_poses)[0]
    assert err[-5:].mean() > err[:5].mean() > 0.0
    again = read_zind_tour(zind_sample_dir, DriftModel(), seed=0)
    np.testing.assert_array_equal(again.guesses, tour.guesses)


def _write_pano(path: Path, seed: int) -> None:
    from psmnet_core.synth import make_pair

    cv2.imwrite(str(path), cv2.cvtColor(make_pair(seed, width=256).anchor_rgb, cv2.COLOR_RGB2BGR))


def _jsonl_tour(folder: Path, n_missing: int = 1) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lines = []
    for k in range(4):
        _write_pano(folder / f"p{k}.png", 10 + k)
        rec = {"id": f"p{k}", "image": f"p{k}.png", "pose_guess": {"x": 0.8 * k, "y": 0.1 * k, "yaw": 0.05 * k},
               "camera_height": 1.5, "pose_true": {"x": 0.75 * k, "y": 0.0, "yaw": 0.0},
               "room_true": {"id": "r0", "polygon": [[-2, -2], [5, -2], [5, 2], [-2, 2]]}}
        lines.append(json.dumps(rec))
    for k in range(n_missing):
        lines.insert(2, json.dumps({"id": f"gone{k}", "image": "nowhere.png",
                                    "pose_guess": {"x": 1, "y": 0, "yaw": 0}, "camera_height": 1.5}))
    lines.append(json.dumps({"id": "noguess", "image": "p0.png", "camera_height": 1.5}))
    lines.append("{not json")
    path = folder / "tour.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_tour_jsonl_reader_skips_bad_lines(tmp_path):
    path = _jsonl_tour(tmp_path / "t")
    tour = read_tour_jsonl(path)
    assert [p.id for p in tour.panos] == ["p0", "p1", "p2", "p3"]
    assert len(tour.skipped) == 3
    assert "tour.jsonl line 3" in tour.skipped[0] and "image not found" in tour.skipped[0]
    assert "line 6" in tour.skipped[1] and "pose_guess" in tour.skipped[1]
    assert "line 7" in tour.skipped[2] and "not valid JSON" in tour.skipped[2]
    assert tour.has_true_poses and list(tour.rooms_true) == ["r0"]
    np.testing.assert_allclose(relative_guess(tour, 0, 1), [0.8, 0.1, 0.05])


# ------------------------------------------------------------------------------------------------ the command


def test_cli_on_a_jsonl_tour_with_the_tiny_model(tmp_path, tiny_ckpt, capsys):
    path = _jsonl_tour(tmp_path / "t")
    out = tmp_path / "out"
    rc = cli.main([str(path), "--out", str(out), "--checkpoint", str(tiny_ckpt), "--num-threads", "1",
                   "--no-progress"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "line 3" in err and "nowhere.png" in err and "pose_guess" in err
    for name in cli.OUTPUTS:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    poses = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    assert [p["id"] for p in poses] == ["p0", "p1", "p2", "p3"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs"]["selected"] == 6 and summary["pairs"]["estimated"] == 6
    assert len(summary["skipped"]) == 3 and "trajectory_error" in summary
    # each pair factor says whether its translation was registered; the count and the sigma are recorded
    flags = [f["translation_registered"] for f in summary["pair_factors"]]
    assert summary["pairs"]["yaw_only"] == sum(not f for f in flags)
    assert summary["graph"]["unregistered_translation_sigma_m"] == GraphConfig.unregistered_translation_sigma_m
    # the estimator searched wider where its registration failed; the graph took what fitted (none need to)
    assert summary["settings"]["single_view_threshold"] == cli.SINGLE_VIEW_THRESHOLD
    search = summary["pairs"]["translation_search"]
    assert search["radius_m"] == cli.TRANSLATION_SEARCH_M and 0 <= search["chosen"] <= search["with_candidates"]
    assert all(isinstance(f["from_search"], bool) for f in summary["pair_factors"])
    geo = json.loads((out / "floorplan.geojson").read_text())
    assert geo["type"] == "FeatureCollection"
    assert cv2.imread(str(out / "floorplan.png")) is not None


def _truth_measure(calls: list):
    """A stand-in for the estimator: the true relative pose and the true room in A's frame."""

    def measure(tour: Tour, a: int, b: int, guess: np.ndarray) -> PairMeasurement:
        calls.append((a, b))
        pa = tour.panos[a]
        lay = pose2d.apply_inverse(pa.pose_true, pa.footprint_true)
        if a == b:
            return PairMeasurement(a, b, np.zeros(3), np.eye(3) * 1e-4, lay)
        return measurement_from_truth(tour.true_poses, a, b, 0.02, 0.01, lay)

    return measure


def test_cli_on_the_zind_tour_with_a_stub_estimator(zind_sample_dir, tmp_path):
    out = tmp_path / "zind"
    calls: list = []
    rc = cli.main([str(zind_sample_dir), "--out", str(out), "--max-pairs", "100", "--no-progress"],
                  measure=_truth_measure(calls))
    assert rc == 0
    assert len([c for c in calls if c[0] != c[1]]) == 100
    s = json.loads((out / "summary.json").read_text())
    te = s["trajectory_error"]
    assert te["optimised"]["translation_rmse_m"] < 0.5 * te["guess"]["translation_rmse_m"]
    fp = s["floorplan"]
    assert fp["optimised"]["iou"] > fp["guess"]["iou"] and fp["optimised"]["iou"] > 0.8
    assert set(fp["optimised"]["per_room_iou"]) == set(read_zind_tour(zind_sample_dir).rooms_true)
    geo = json.loads((out / "floorplan.geojson").read_text())
    assert len(geo["features"]) == s["rooms"]["optimised"] >= 5
    for f in geo["features"]:
        ring = f["geometry"]["coordinates"][0]
        assert ring[0] == ring[-1] and f["properties"]["panoramas"]
        assert signed_area(np.array(ring[:-1])) > 0  # counter-clockwise, metres
        assert f["properties"]["area_m2"] == pytest.approx(signed_area(np.array(ring[:-1])))


def test_cli_checks_outputs_before_any_estimate(zind_sample_dir, tmp_path):
    calls: list = []
    assert cli.main([str(zind_sample_dir), "--out", str(zind_sample_dir / "fp"), "--no-progress"],
                    measure=_truth_measure(calls)) == 2
    (tmp_path / "file").write_text("x")
    assert cli.main([str(zind_sample_dir), "--out", str(tmp_path / "file"), "--no-progress"],
                    measure=_truth_measure(calls)) == 2
    assert not calls and not (zind_sample_dir / "fp").exists()
    with pytest.raises(SystemExit):
        cli.main([str(zind_sample_dir), "--out", str(tmp_path / "o"), "--max-pair-distance", "0"])


def test_zind_reader_skips_a_missing_image(zind_sample_dir, tmp_path):
    tour_dir = tmp_path / "tour"
    (tour_dir / "panos").mkdir(parents=True)
    (tour_dir / "zind_data.json").symlink_to(zind_sample_dir / "zind_data.json")
    gone = "floor_01_partial_room_06_pano_11.jpg"
    for img in (zind_sample_dir / "panos").iterdir():
        if img.name != gone:
            (tour_dir / "panos" / img.name).symlink_to(img)
    tour = read_zind_tour(tour_dir)
    assert len(tour) == 31 and gone not in {p.image.name for p in tour.panos}
    assert len(tour.skipped) == 1 and gone in tour.skipped[0] and "image not found" in tour.skipped[0]


def test_cli_goes_on_past_an_unreadable_image(tmp_path, tiny_ckpt, capsys):
    path = _jsonl_tour(tmp_path / "t", n_missing=0)
    (tmp_path / "t" / "p3.png").write_bytes(b"\x89PNG\r\n\x1a\n not a picture")
    out = tmp_path / "out"
    rc = cli.main([str(path), "--out", str(out), "--checkpoint", str(tiny_ckpt), "--num-threads", "1",
                   "--no-progress", "--no-single-views", "--room-layouts", "pairs"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "p3.png" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["pairs"]["selected"] == 6 and s["pairs"]["estimated"] == 3  # p3's three pairs fail, the others go on
    assert len(s["pairs"]["failed"]) == 3 and all("p3" in f for f in s["pairs"]["failed"])
    assert len((out / "poses.jsonl").read_text().splitlines()) == 4


def test_cli_drops_a_pair_with_an_unusable_covariance(zind_sample_dir, tmp_path, capsys):
    good = _truth_measure([])

    def measure(tour, a, b, guess):
        m = good(tour, a, b, guess)
        if (a, b) == (0, 1):
            m.covariance = np.full((3, 3), np.nan)
        return m

    out = tmp_path / "z"
    assert cli.main([str(zind_sample_dir), "--out", str(out), "--max-pairs", "10", "--no-progress"], measure=measure) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["pairs"]["estimated"] == 9 and "not finite" in s["pairs"]["failed"][0]
    assert "not finite" in capsys.readouterr().err


def _square_measure(calls: list):
    """A stand-in whose single views are small squares around each camera and whose pair layouts span both
    cameras and far beyond: the rooms of the single views stay apart, those of the pairs chain into one."""

    def measure(tour: Tour, a: int, b: int, guess: np.ndarray) -> PairMeasurement:
        calls.append((a, b))
        if a == b:
            sq = np.array([[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3], [-0.3, 0.3]])
            return PairMeasurement(a, a, np.zeros(3), np.eye(3) * 1e-4, sq)
        big = np.array([[-4.0, -3.0], [6.0, -3.0], [6.0, 3.0], [-4.0, 3.0]])
        return measurement_from_truth(tour.true_poses, a, b, 0.02, 0.01, big)

    return measure


def test_rooms_are_made_of_the_single_views_by_default_and_of_the_pairs_on_request(tmp_path, capsys):
    path = _jsonl_tour(tmp_path / "t", n_missing=0)
    summaries = {}
    for layouts in ("single_views", "pairs"):
        calls: list = []
        out = tmp_path / layouts
        extra = [] if layouts == "single_views" else ["--room-layouts", "pairs"]
        assert cli.main([str(path), "--out", str(out), "--no-progress", *extra], measure=_square_measure(calls)) == 0
        summaries[layouts] = json.loads((out / "summary.json").read_text())
        singles = sorted(a for a, b in calls if a == b)
        # single-view rooms: every panorama's own layout; pair rooms: only panoramas no pair gave one (none here)
        assert singles == ([0, 1, 2, 3] if layouts == "single_views" else [])
    assert summaries["single_views"]["rooms"]["optimised"] == 4  # four 0.6 m squares 0.75 m apart stay apart
    assert summaries["pairs"]["rooms"]["optimised"] == 1  # the pair layouts overlap: one room
    assert summaries["single_views"]["settings"]["room_layouts"] == "single_views"
    # without single views there is nothing to make the default rooms of: refused, naming the way out
    assert cli.main([str(path), "--out", str(tmp_path / "x"), "--no-progress", "--no-single-views"],
                    measure=_square_measure([])) == 2
    assert "--room-layouts pairs" in capsys.readouterr().err
