"""Synthetic scenes: determinism, ground-truth geometry, renderer / layout agreement, overlap strata."""
from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import shapely
import torch
from shapely.geometry import LineString, Polygon

from psmnet_core.geometry import TopDownGrid, equirect, pose2d, projections
from psmnet_core.synth import SynthConfig, make_pair, sample_pair_geometry
from psmnet_core.synth.render import FLOOR, OBJECT, trace


@pytest.fixture(scope="module")
def small_pairs():
    return [make_pair(s, 128) for s in (3, 4)]


def test_same_seed_same_bytes_different_seed_differs(small_pairs):
    again = make_pair(3, 128)
    first = small_pairs[0]
    assert first.anchor_rgb.tobytes() == again.anchor_rgb.tobytes()
    assert first.secondary_rgb.tobytes() == again.secondary_rgb.tobytes()
    assert np.array_equal(first.pose, again.pose)
    assert np.array_equal(first.joint_layout, again.joint_layout)
    assert np.array_equal(first.floor_mask_anchor, again.floor_mask_anchor)
    other = small_pairs[1]
    assert first.anchor_rgb.tobytes() != other.anchor_rgb.tobytes()
    assert not np.allclose(first.pose, other.pose)


def test_pair_fields_shapes_and_ranges(small_pairs):
    for p in small_pairs:
        assert p.anchor_rgb.shape == (64, 128, 3) and p.anchor_rgb.dtype == np.uint8
        assert p.floor_mask_secondary.shape == (64, 128) and p.floor_mask_secondary.dtype == bool
        assert 1.2 <= p.camera_height <= 1.7 and 2.2 <= p.ceiling_height <= 3.2
        assert 0.0 <= p.overlap <= 1.0 and 0.0 <= p.covisibility <= 1.0
        for poly in (p.layout_anchor, p.layout_secondary, p.joint_layout, p.footprint):
            assert poly.ndim == 2 and poly.shape[1] == 2 and len(poly) >= 3
            assert Polygon(poly).is_valid and Polygon(poly).exterior.is_ccw
            assert not np.allclose(poly[0], poly[-1])
        # the layout's floor mask lies below the horizon and includes every rendered floor pixel
        assert not p.floor_mask_anchor[:32].any()
        assert np.all(p.floor_mask_anchor[p.surface_anchor == FLOOR])


def test_rejects_bad_width():
    with pytest.raises(ValueError, match="width"):
        make_pair(0, 101)


@pytest.mark.parametrize("seed", [11, 12, 13, 14, 15, 16])
def test_layouts_inside_footprint_and_joint_contains_both(seed):
    g = sample_pair_geometry(seed)
    room = g.scene.polygon
    for vis in (g.visible_a, g.visible_b):
        assert vis.difference(room).area < 1e-6
        assert vis.area > 0.5
    from psmnet_core.synth.pair import ground_truth
    gt = ground_truth(g)
    joint = Polygon(gt["joint_layout"])
    a = Polygon(gt["layout_anchor"])
    b = Polygon(pose2d.apply(gt["pose"], gt["layout_secondary"]))
    assert joint.buffer(1e-6).contains(a) and joint.buffer(1e-6).contains(b)
    assert abs(joint.area - a.union(b).area) < 1e-6
    # overlap is the IoU of the two layouts in A's frame
    assert abs(a.intersection(b).area / a.union(b).area - g.overlap) < 1e-6
    # B's camera centre, mapped into A, is where the pose says
    assert np.allclose(pose2d.apply(gt["pose"], np.zeros((1, 2)))[0], pose2d.apply_inverse(g.pose_a, g.pose_b[None, :2])[0])


def _radial_distance(poly: Polygon, azimuth: np.ndarray) -> np.ndarray:
    """Distance from the origin to the first crossing of ``poly``'s boundary along each azimuth."""
    ring = poly.exterior
    out = np.empty(len(azimuth))
    for n, a in enumerate(azimuth):
        hit = LineString([(0, 0), (60 * math.cos(a), 60 * math.sin(a))]).intersection(ring)
        pts = np.array([c for g in getattr(hit, "geoms", [hit]) for c in g.coords]) if not hit.is_empty else np.zeros((0, 2))
        out[n] = np.linalg.norm(pts, axis=1).min() if len(pts) else np.nan
    return out


@pytest.mark.parametrize("seed", [21, 22, 23, 24])
def test_rendered_floor_boundary_matches_visible_layout(seed):
    """At 512x1024 the floor/wall boundary of >= 99 % of furniture-free columns is within 1 px of the layout."""
    g = sample_pair_geometry(seed)
    width, height = 1024, 512
    tr = trace(g.scene, g.pose_a, width)
    from psmnet_core.synth.pair import ground_truth
    layout = Polygon(ground_truth(g)["layout_anchor"])
    phi, _ = equirect.pixel_to_angles(np.arange(width) + 0.0, np.zeros(width), width, height)
    below = tr.surface[height // 2:]
    clear = ~(below == OBJECT).any(0)
    assert clear.sum() > 0.2 * width
    cols = np.flatnonzero(clear)
    r = _radial_distance(layout, phi[cols])
    h = g.scene.camera_height
    eps_b = equirect.floor_distance_to_elevation(r, h)
    _, row_pred = equirect.angles_to_pixel(phi[cols], eps_b, width, height)
    is_floor = below[:, cols] == FLOOR
    # floor pixels run from the bottom up to the boundary
    n_floor = np.argmin(is_floor[::-1], axis=0)
    n_floor = np.where(is_floor.all(0), height // 2, n_floor)
    row_rendered = height - n_floor - 0.5
    err = np.abs(row_rendered - row_pred)
    assert np.mean(err <= 1.0) >= 0.99, f"seed {seed}: {np.mean(err <= 1.0):.4f} of columns within 1 px"
    # the layout floor mask (furniture ignored) agrees just as well in every column
    n_mask = tr.floor_mask.sum(0)
    r_all = _radial_distance(layout, phi)
    _, pred_all = equirect.angles_to_pixel(phi, equirect.floor_distance_to_elevation(r_all, h), width, height)
    assert np.mean(np.abs(height - n_mask - 0.5 - pred_all) <= 1.0) >= 0.99


def test_topdown_mask_matches_joint_polygon(small_pairs):
    grid = TopDownGrid(96, 160.0)
    for p in small_pairs:
        m = p.topdown_mask(grid)
        pts = grid.floor_points().reshape(-1, 2)
        inside = shapely.contains_xy(Polygon(p.joint_layout / p.camera_height), pts[:, 0], pts[:, 1]).reshape(96, 96)
        assert m.shape == (96, 96) and m.dtype == bool
        assert m.any()
        assert np.mean(m == inside) > 0.985


def test_overlap_strata_shares_over_500_pairs():
    cfg = SynthConfig(max_position_tries=25)
    c = Counter(sample_pair_geometry(s, cfg).stratum for s in range(500))
    shares = {k: c[k] / 500 for k in ("high", "medium", "low")}
    assert all(0.2 <= v <= 0.45 for v in shares.values()), shares


def test_some_rooms_are_not_manhattan():
    angled = [sample_pair_geometry(s).scene.footprint.angled for s in range(60)]
    assert 0.08 <= np.mean(angled) <= 0.35


def _band(img: np.ndarray) -> np.ndarray:
    import cv2
    return cv2.GaussianBlur(img, (0, 0), 0.7) - cv2.GaussianBlur(img, (0, 0), 4.0)


def test_cp2_of_secondary_matches_anchor_e2p_with_true_pose():
    """The rendered pair is geometrically consistent: B warped by the true pose lines up with A on the floor."""
    grid = TopDownGrid(128, 150.0)
    scores = []
    # pairs that share a fair part of their floor (picked from the cheap geometry pass)
    seeds = [s for s in range(31, 80) if sample_pair_geometry(s).overlap > 0.5][:4]
    for seed in seeds:
        p = make_pair(seed, 512)
        h = p.camera_height

        def t(img):
            return torch.from_numpy(np.ascontiguousarray(img)).float().permute(2, 0, 1)[None] / 255.0

        def m(mask):
            return torch.from_numpy(mask.astype(np.float32))[None, None]

        a_td = projections.e2p(t(p.anchor_rgb), grid)
        a_ok = projections.e2p(m(p.surface_anchor == FLOOR), grid)[0, 0] > 0.99
        pts = grid.floor_points()
        far_a = np.linalg.norm(pts, axis=-1) > math.tan(math.radians(13))  # off the camera mount

        def ncc(pose):
            pose_t = torch.tensor([[pose[0] / h, pose[1] / h, pose[2]]], dtype=torch.float32)
            b_td = projections.cp2(t(p.secondary_rgb), pose_t, grid)
            b_ok = projections.cp2(m(p.surface_secondary == FLOOR), pose_t, grid)[0, 0] > 0.99
            pb = pose2d.apply_inverse(pose_t[0].double().numpy(), pts.reshape(-1, 2)).reshape(pts.shape)
            far_b = np.linalg.norm(pb, axis=-1) > math.tan(math.radians(13))
            ok = (a_ok & b_ok).numpy() & far_a & far_b
            # band-pass both views so that texture, not the smooth light falloff, decides the match
            x = _band(a_td[0].mean(0).numpy())[ok]
            y = _band(b_td[0].mean(0).numpy())[ok]
            x, y = x - x.mean(), y - y.mean()
            return float((x * y).sum() / math.sqrt((x * x).sum() * (y * y).sum() + 1e-12)), int(ok.sum())

        true_ncc, n = ncc(p.pose)
        off = p.pose + np.array([0.25, -0.2, math.radians(8)])
        bad_ncc, _ = ncc(off)
        assert n > 100, (seed, n)
        scores.append((true_ncc, bad_ncc))
    print("ncc true vs perturbed", scores)
    for true_ncc, bad_ncc in scores:
        # the perturbed pose leaves clearly more mismatch (1 - NCC) than the true one
        assert true_ncc > 0.5 and true_ncc > bad_ncc + 0.08 and (1 - bad_ncc) > 1.5 * (1 - true_ncc), scores


def test_visibility_polygon_is_exact_behind_a_partition():
    """Square room 4 x 4 m with a 2 m partition stub from (2, 0) to (2, 2); camera at (1, 1).

    Points with x > 2 are hidden when their line to the camera crosses the stub, i.e.
    0 <= y <= x: a shadow of area 6 m^2, leaving 10 m^2 visible.
    """
    from psmnet_core.synth.visibility import ray_segment_distances, visibility_polygon

    room = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float)
    walls = np.concatenate([np.concatenate([room, np.roll(room, -1, 0)], 1), [[2, 0, 2, 2]]], 0)
    vis = visibility_polygon(np.array([1.0, 1.0]), walls)
    assert abs(vis.area - 10.0) < 1e-5
    shadow = Polygon([(2, 0), (4, 0), (4, 4), (2, 2)])
    assert vis.intersection(shadow).area < 1e-5
    # a ray straight right meets the stub at 1 m; straight up, the far wall at 3 m
    d, idx = ray_segment_distances(np.array([1.0, 1.0]), np.array([0.0, math.pi / 2]), walls)
    assert np.allclose(d, [1.0, 3.0]) and idx[0] == 4


def _room_with_opening(s0: float = 1.5, s1: float = 2.5, top: float = 2.1, depth: float = 2.0):
    """A 4 x 4 m room, camera in the middle; a gap in the wall x = 4 (y from s0 to s1) onto a box
    reaching ``depth`` further, 0.5 m wider than the gap on either side."""
    from psmnet_core.synth.footprints import Footprint
    from psmnet_core.synth.scene import OPENING, Prisms, Scene
    from shapely.geometry import box
    fp = Footprint(box(0, 0, 4, 4))
    walls = fp.wall_segments()
    k = int(np.flatnonzero(np.isclose(walls[:, 0], 4) & np.isclose(walls[:, 2], 4))[0])  # (4, 0) -> (4, 4)
    decor = np.array([[k, s0, s1, 0.0, top, OPENING]])
    annexes = np.array([[0, k, s0, s1, top, s0 - 0.5, s1 + 0.5, depth]])
    scene = Scene(fp, walls, 4, 2.6, 1.4, Prisms(), decor, np.array([[2.0, 2.0]]), fp.polygon.buffer(-0.4), annexes)
    return scene


def test_rays_through_an_opening_see_the_space_beyond_outside_the_layout():
    from psmnet_core.synth.render import CEILING_BEYOND, FLOOR_BEYOND, WALL, WALL_BEYOND
    scene = _room_with_opening()
    width, height = 512, 256
    tr = trace(scene, np.array([2.0, 2.0, 0.0]), width)
    phi, eps = equirect.pixel_to_angles(np.arange(width) + 0.0, np.zeros(width), width, height)
    ahead = int(np.argmin(np.abs(phi)))  # the column looking at x = 4, y = 2: the gap's middle
    col = tr.surface[:, ahead]
    wall_d, far_d = 2.0 / math.cos(phi[ahead]), 4.0 / math.cos(phi[ahead])  # the column is a hair off x
    # the floor goes on past the wall line (2 m away) and the far wall of the annex is 4 m away
    assert (col == FLOOR_BEYOND).sum() > 5 and (col == WALL_BEYOND).sum() > 5 and (col == CEILING_BEYOND).any()
    assert np.all(tr.distance[col == FLOOR_BEYOND, ahead] > wall_d - 1e-9)
    assert np.all(tr.distance[col == FLOOR_BEYOND, ahead] < far_d + 1e-9)
    assert np.allclose(tr.distance[col == WALL_BEYOND, ahead], far_d)
    assert np.all(tr.distance[col == FLOOR, ahead] <= wall_d + 1e-9)
    # the header above a 2.1 m gap is wall, at the wall line
    assert (col == WALL).any() and np.allclose(tr.distance[col == WALL, ahead], wall_d)
    # ground truth stops at the opening: nothing beyond it is layout floor
    assert not tr.floor_mask[col == FLOOR_BEYOND, ahead].any()
    assert tr.floor_mask[col == FLOOR, ahead].all()
    # along the far wall (from the annex's corner at a0 = 1 m): the middle column is 1 m along, past a 2 m side
    assert abs(tr.annex_s[ahead] - (2.0 + 1.0 + 4.0 * math.tan(phi[ahead]))) < 1e-9
    # looking at a solid wall, nothing lies beyond
    behind = int(np.argmin(np.abs(phi - math.pi / 2)))
    assert tr.annex[behind] == -1
    assert not np.isin(tr.surface[:, behind], (FLOOR_BEYOND, WALL_BEYOND, CEILING_BEYOND)).any()


def test_slanted_rays_through_a_gap_end_on_the_annex_side_walls():
    # camera 0.5 m from the gap: at a slope of 0.8 a ray crosses the gap 0.4 m off its middle and
    # meets the annex's side (1 m off the middle) 1.25 m past the wall line, before the far wall
    scene = _room_with_opening()
    width = 2048
    tr = trace(scene, np.array([3.5, 2.0, 0.0]), width)
    phi, _ = equirect.pixel_to_angles(np.arange(width) + 0.0, np.zeros(width), width, width // 2)
    for sign in (1, -1):
        c = int(np.argmin(np.abs(phi - sign * math.atan(0.8))))
        t = 1.0 / abs(math.sin(phi[c]))  # to the side at y = 3 (or y = 1)
        past = 3.5 + t * math.cos(phi[c]) - 4.0  # how far past the wall line it lands
        assert tr.annex[c] == 0 and abs(tr.annex_distance[c] - t) < 1e-9
        # unrolled: the side at a0 runs 0..2 m from the wall line, the side at a1 from 6 m back to 4 m
        assert abs(tr.annex_s[c] - (past if sign < 0 else 2.0 + 2.0 + 2.0 - past)) < 1e-9


def test_full_height_opening_has_no_header_and_solid_walls_skip_the_gap():
    from psmnet_core.synth.render import CEILING_BEYOND, WALL
    scene = _room_with_opening(top=2.6)
    tr = trace(scene, np.array([2.0, 2.0, 0.0]), 512)
    ahead = int(np.argmin(np.abs(equirect.pixel_to_angles(np.arange(512) + 0.0, np.zeros(512), 512, 256)[0])))
    assert not (tr.surface[:, ahead] == WALL).any() and (tr.surface[:, ahead] == CEILING_BEYOND).any()
    solid = scene.solid_segments()
    gap_mid = shapely.points([4.0, 2.0])
    segs = shapely.linestrings(solid.reshape(-1, 2, 2))
    assert shapely.distance(segs, gap_mid).min() > 0.4  # the wall stops 0.5 m either side of the gap's middle
    assert shapely.distance(segs, shapely.points([4.0, 0.5])).min() < 1e-9  # and stands beside it
    # the annex's far wall is among the solid ones
    assert shapely.distance(segs, shapely.points([6.0, 2.0])).min() < 1e-9


@pytest.mark.parametrize("seed", range(30, 60, 3))
def test_annexes_stay_outside_the_room_and_behind_see_through_gaps(seed):
    from psmnet_core.synth.scene import SEE_THROUGH
    g = sample_pair_geometry(seed, SynthConfig(opening_prob=1.0))
    sc = g.scene
    room = sc.polygon
    for (d, k, s0, s1, top, a0, a1, depth), quad in zip(sc.annexes, sc.annex_quads()):
        assert Polygon(quad).intersection(room).area < 1e-3
        assert sc.decor[int(d), 5] in SEE_THROUGH and int(sc.decor[int(d), 0]) == int(k) < sc.n_boundary
        assert a0 <= s0 < s1 <= a1 and depth >= 0.7 and 0 < top <= sc.ceiling_height
    # every see-through gap on the room's boundary has its space behind it
    n_gaps = sum(1 for d in sc.decor if d[5] in SEE_THROUGH and int(d[0]) < sc.n_boundary)
    assert n_gaps == len(sc.annexes)


def test_openings_appear_in_the_configured_share_of_rooms_and_render():
    from psmnet_core.synth.render import FLOOR_BEYOND
    from psmnet_core.synth.scene import OPENING
    none = [sample_pair_geometry(s, SynthConfig(opening_prob=0.0)).scene for s in range(200, 230)]
    some = [sample_pair_geometry(s, SynthConfig(opening_prob=1.0)).scene for s in range(200, 230)]
    assert not any((sc.decor[:, 5] == OPENING).any() for sc in none)
    assert sum((sc.decor[:, 5] == OPENING).any() for sc in some) >= 20
    # a rendered pair with annexes shows floor beyond its layout, and it is not layout floor
    seen = 0
    for s in range(200, 212):
        p = make_pair(s, 128, SynthConfig(opening_prob=1.0))
        beyond = p.surface_anchor == FLOOR_BEYOND
        assert not p.floor_mask_anchor[beyond].any()
        seen += int(beyond.any())
    assert seen >= 3


def test_openings_draw_from_their_own_stream(monkeypatch):
    """With no opening added, a room is what it was without the openings step: same furniture,
    lights and cameras (the annexes behind open doorways use their own draws too). A doorway with
    no space behind it is shut, which changes the furniture's draws (no door leaf): not compared."""
    import psmnet_core.synth.scene as scene_mod
    cfg = SynthConfig(opening_prob=0.0)
    real = [sample_pair_geometry(s, cfg) for s in range(200, 212)]
    monkeypatch.setattr(scene_mod, "_add_openings", lambda rng, c, fp, walls, nb, decor, ceiling: (decor, np.zeros((0, 8))))
    bare = [sample_pair_geometry(s, cfg) for s in range(200, 212)]
    assert sum(len(g.scene.annexes) for g in real) > 0  # some doorways did get a space behind them
    same = [(g, h) for g, h in zip(real, bare) if np.array_equal(g.scene.decor[:, 5], h.scene.decor[:, 5])]
    assert len(same) >= 8
    for g, h in same:
        assert np.array_equal(g.scene.prisms.polys, h.scene.prisms.polys)
        assert np.array_equal(g.scene.lights, h.scene.lights)
        assert np.array_equal(g.pose_a, h.pose_a) and np.array_equal(g.pose_b, h.pose_b)


@pytest.mark.parametrize("seed", [9, 28, 41, 71, 106, 133, 206])
def test_annexes_do_not_overlap_and_gaps_stay_clear_of_partitions(seed):
    """Seeds where two annexes met near a corner, or a partition stub stood in a gap, before either was ruled out."""
    from psmnet_core.synth.scene import SEE_THROUGH
    sc = sample_pair_geometry(seed, SynthConfig(opening_prob=0.45)).scene
    quads = [Polygon(q) for q in sc.annex_quads()]
    for i in range(len(quads)):
        for j in range(i + 1, len(quads)):
            assert quads[i].intersection(quads[j]).area < 1e-3
    for k, s0, s1, _, _, kind in sc.decor:
        if kind in SEE_THROUGH and int(k) < sc.n_boundary:
            w = sc.walls[int(k)]
            e = (w[2:] - w[:2]) / np.linalg.norm(w[2:] - w[:2])
            gap = LineString([w[:2] + e * s0, w[:2] + e * s1])
            assert all(gap.distance(LineString([p[:2], p[2:]])) >= 0.1 - 1e-9 for p in sc.footprint.partitions)
