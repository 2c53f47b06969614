"""Synthetic multi-room tours: cameras in connected rooms with exact poses, seeded, written as a tour JSONL
that read_tour_jsonl reads back, and a pose graph that recovers the true poses from exact pair measurements."""
from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from psmnet_core.floorplan import synth_tour
from psmnet_core.floorplan.graph import GraphConfig, measurement_from_truth, optimise_tour
from psmnet_core.floorplan.pairs import PairingConfig, select_pairs
from psmnet_core.floorplan.tour import DriftModel, drift_poses, read_tour_jsonl
from psmnet_core.geometry import pose2d
from psmnet_core.image_decode import read_image_file

EXACT = GraphConfig(pair_sigma_floor_m=0.0, pair_sigma_floor_deg=0.0)
WIDTH = 64  # tiny panoramas: the tests check geometry and files, not looks


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("tour")
    tour, geo = synth_tour.make_tour(7, cameras=9, rooms=4, width=WIDTH, out=out)
    return out, tour, geo


def _crosses_a_wall(seg: LineString, walls: np.ndarray) -> bool:
    return any(seg.intersects(LineString([w[:2], w[2:]])) for w in walls)


@pytest.mark.parametrize("seed,cameras,rooms", [(0, 5, 1), (1, 12, 4), (2, 25, 6)])
def test_cameras_lie_in_their_rooms_and_the_rooms_are_connected(seed, cameras, rooms):
    geo = synth_tour.sample_tour_geometry(seed, cameras, rooms)
    assert geo.poses_true.shape == (cameras, 3) and len(geo.rooms) == rooms
    union = unary_union(geo.rooms)
    assert union.geom_type == "Polygon" and not union.interiors  # one space, no holes
    assert sorted(set(geo.camera_rooms.tolist())) == list(range(rooms))  # every room is visited
    for pose, r in zip(geo.poses_true, geo.camera_rooms):
        p = Point(pose[:2])
        assert union.contains(p)
        assert geo.rooms[r].contains(p)
        assert sum(room.contains(p) for room in geo.rooms) == 1
    # rooms never overlap, and together they are the scene's footprint
    assert sum(r.area for r in geo.rooms) == pytest.approx(union.area, rel=1e-9)
    assert geo.scene.polygon.symmetric_difference(union).area < 1e-6
    # every connection is a real gap: a step from one room into the other across its middle meets no wall
    seen, frontier = {0}, [0]
    for c in geo.connections:
        mid = c.ends.mean(0)
        e = (c.ends[1] - c.ends[0]) / np.linalg.norm(c.ends[1] - c.ends[0])
        n = np.array([-e[1], e[0]])
        a, b = mid + 0.2 * n, mid - 0.2 * n
        ra = [k for k, r in enumerate(geo.rooms) if r.contains(Point(a))]
        rb = [k for k, r in enumerate(geo.rooms) if r.contains(Point(b))]
        assert sorted(ra + rb) == sorted([c.a, c.b])
        assert not _crosses_a_wall(LineString([a, b]), geo.scene.walls)
    while frontier:  # reachability through the gaps
        i = frontier.pop()
        for c in geo.connections:
            for u, v in ((c.a, c.b), (c.b, c.a)):
                if u == i and v not in seen:
                    seen.add(v)
                    frontier.append(v)
    assert seen == set(range(rooms))
    # a wall between two rooms elsewhere does block: rooms are not one open box
    if rooms > 1:
        assert len(geo.scene.walls) > geo.scene.n_boundary


def test_guesses_come_from_the_drift_model():
    geo = synth_tour.sample_tour_geometry(3, 10, 3, drift=DriftModel(0.2, 3.0), drift_seed=11)
    np.testing.assert_array_equal(geo.guesses, drift_poses(geo.poses_true, DriftModel(0.2, 3.0), 11))
    assert np.abs(geo.guesses[1:, :2] - geo.poses_true[1:, :2]).max() > 0.05


def test_a_seed_gives_the_same_tour_and_another_seed_another(tmp_path, written):
    out, _, geo = written
    tour2, geo2 = synth_tour.make_tour(7, cameras=9, rooms=4, width=WIDTH, out=tmp_path / "again")
    assert (tmp_path / "again" / "tour.jsonl").read_bytes() == (out / "tour.jsonl").read_bytes()
    for p in tour2.panos:
        assert p.image.read_bytes() == (out / "images" / p.image.name).read_bytes()
    other = synth_tour.sample_tour_geometry(8, 9, 4)
    assert not np.allclose(other.poses_true, geo.poses_true)


def test_tour_jsonl_round_trips_through_the_reader(written):
    out, tour, geo = written
    back = read_tour_jsonl(out / "tour.jsonl")
    assert back.skipped == [] and len(back) == 9 == len(tour)
    np.testing.assert_array_equal(back.true_poses, geo.poses_true)  # exact: JSON keeps every float
    np.testing.assert_array_equal(back.guesses, geo.guesses)
    assert set(back.rooms_true) == set(tour.rooms_true) == {f"room_{k:02d}" for k in range(4)}
    for name, poly in back.rooms_true.items():
        assert Polygon(poly).symmetric_difference(Polygon(tour.rooms_true[name])).area < 1e-9
    for p, q in zip(back.panos, tour.panos):
        assert (p.id, p.room_true, p.image) == (q.id, q.room_true, q.image)
        assert p.camera_height == q.camera_height == geo.scene.camera_height
        # each camera's true room polygon holds the camera
        assert Polygon(p.footprint_true).contains(Point(p.pose_true[:2]))
        assert read_image_file(p.image, what="panorama").shape == (WIDTH // 2, WIDTH, 3)


def test_graph_recovers_the_true_poses_from_exact_pairs():
    geo = synth_tour.sample_tour_geometry(5, 14, 4)
    tour = synth_tour.geometry_to_tour(geo, "unused")
    pairs = select_pairs(tour, PairingConfig(6.0))
    assert len(pairs) >= len(tour) - 1
    start = pose2d.pose_error(tour.guesses, tour.true_poses)[0]
    assert start.max() > 0.1  # the guesses really drifted
    ms = [measurement_from_truth(tour.true_poses, a, b) for a, b in pairs]
    res = optimise_tour(tour.guesses, ms, DriftModel(), EXACT)
    trans, rot = pose2d.pose_error(res.poses, tour.true_poses)
    assert trans.max() < 1e-3 and math.radians(rot.max()) < 1e-3


def test_bad_arguments_are_refused(tmp_path, written, capsys):
    with pytest.raises(ValueError, match="cameras must be in"):
        synth_tour.sample_tour_geometry(0, 4, 2)
    with pytest.raises(ValueError, match="at least as many cameras"):
        synth_tour.sample_tour_geometry(0, 5, 6)
    out, _, _ = written
    assert synth_tour.main(["--out", str(out), "--cameras", "9", "--rooms", "4", "--width", "64"]) == 2
    assert "already holds a tour" in capsys.readouterr().err
