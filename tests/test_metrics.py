"""Metrics: 2D IoU, layout depth, delta_i against hand-computed values, pose errors."""
from __future__ import annotations

import math

import numpy as np
import pytest

from psmnet_core.geometry import equirect
from psmnet_core.layout.metrics import delta_i, iou_2d, layout_depth, pose_errors, spatial_overlap, wall_distance

UNIT = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def test_iou_of_offset_unit_squares_is_one_third() -> None:
    # overlap 0.5, union 1.5
    assert iou_2d(UNIT, UNIT + [0.5, 0.0]) == pytest.approx(1.0 / 3.0, abs=1e-12)
    assert iou_2d(UNIT, UNIT[::-1]) == pytest.approx(1.0)  # orientation does not matter
    assert iou_2d(UNIT, UNIT + [2.0, 0.0]) == 0.0
    assert spatial_overlap(UNIT, UNIT + [0.0, 0.5]) == pytest.approx(1.0 / 3.0, abs=1e-12)


def test_iou_of_degenerate_and_self_intersecting_polygons() -> None:
    assert iou_2d(np.zeros((0, 2)), UNIT) == 0.0
    assert iou_2d(UNIT[:2], UNIT) == 0.0
    assert iou_2d(np.array([[0, 0], [1, 1], [2, 2]]), UNIT) == 0.0  # no area
    assert iou_2d(np.array([[0.0, 0.0], [np.nan, 1.0], [1.0, 1.0]]), UNIT) == 0.0
    # a bow-tie: make_valid keeps both triangles (area 0.5 in all, all inside the unit square)
    bowtie = np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    assert iou_2d(bowtie, UNIT) == pytest.approx(0.5, abs=1e-9)


def test_wall_distance_inside_and_outside() -> None:
    square = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
    phi = np.radians([0.0, 45.0, 90.0, 180.0, -30.0])
    expected = 2.0 / np.maximum(np.abs(np.cos(phi)), np.abs(np.sin(phi)))
    assert np.allclose(wall_distance(square, phi), expected)
    # camera outside: the nearest wall in front, inf where the ray misses
    shifted = square + [5.0, 0.0]
    d = wall_distance(shifted, np.radians([0.0, 180.0, 90.0]))
    assert d[0] == pytest.approx(3.0) and np.isinf(d[1]) and np.isinf(d[2])


def test_layout_depth_of_a_square_room_matches_the_formulas() -> None:
    a, h, c = 2.0, 1.0, 2.5
    square = np.array([[-a, -a], [a, -a], [a, a], [-a, a]])
    w, hgt = 64, 32
    depth = layout_depth(square, h, c, w, hgt)
    assert depth.shape == (hgt, w) and np.isfinite(depth).all()
    ii, jj = equirect.pixel_grid(w, hgt)
    phi, eps = equirect.pixel_to_angles(ii, jj, w, hgt)
    d_wall = a / np.maximum(np.abs(np.cos(phi)), np.abs(np.sin(phi)))
    # the ray meets the wall at d_wall / cos(eps) unless it meets the floor or ceiling first
    to_plane = np.where(eps < 0, h / np.sin(-eps), (c - h) / np.sin(eps))
    assert np.allclose(depth, np.minimum(d_wall / np.cos(eps), to_plane))
    # bottom row sees the floor almost straight down; a row just below the horizon sees the wall
    assert depth[-1, 0] == pytest.approx(h / math.sin(-eps[-1, 0]))
    r, col = hgt // 2, w // 2  # phi = -pi/64 here: the wall x = a is a / cos(phi) away
    assert depth[r, col] == pytest.approx(a / math.cos(phi[r, col]) / math.cos(eps[r, col]))


def test_layout_depth_camera_outside_and_bad_input() -> None:
    room = np.array([[3.0, -1.0], [5.0, -1.0], [5.0, 1.0], [3.0, 1.0]])
    depth = layout_depth(room, 1.0, 2.5, 64, 32)
    # columns looking away from the room (behind the camera, phi near 180 degrees) see no layout
    assert np.isinf(depth[:, 0]).all() and np.isfinite(depth[:, 32]).all()
    assert np.isinf(layout_depth(np.zeros((0, 2)), 1.0, 2.5, 64, 32)).all()
    with pytest.raises(ValueError, match="width = 2 x height"):
        layout_depth(room, 1.0, 2.5, 64, 64)
    with pytest.raises(ValueError, match="ceiling_height"):
        layout_depth(room, 1.0, 0.5, 64, 32)


def test_delta_i_identical_layouts() -> None:
    room = np.array([[-1.0, -2.0], [3.0, -2.0], [3.0, 0.5], [1.0, 0.5], [1.0, 2.0], [-1.0, 2.0]])
    assert delta_i(room, room, 1.0, 2.6) == (1.0, 1.0, 1.0)
    assert delta_i(np.zeros((0, 2)), room, 1.0, 2.6) == (0.0, 0.0, 0.0)


def test_delta_i_of_a_room_scaled_about_the_camera() -> None:
    # Square room of half-side a centred on the camera; the prediction is the same room scaled by
    # k = 2 about the camera. Both depths of a pixel are (horizontal hit distance) / cos(eps) with
    # the same eps, so their ratio is D_pred / D_gt, where D = min(D_plane, wall distance) and
    # D_plane(eps) = h / tan(-eps) below the horizon, (c - h) / tan(eps) above it. With
    # d(phi) = a / max(|cos phi|, |sin phi|) the GT wall distance:
    #   D_plane <= d          both see floor/ceiling       ratio 1
    #   d < D_plane <= k d    GT sees the wall, pred not   ratio D_plane / d, in (1, k]
    #   D_plane > k d         both see walls               ratio k = 2
    # so ratio < t  <=>  D_plane < t d   for every threshold t < k (1.25, 1.5625, 1.953 all < 2).
    a, h, c, k = 2.0, 1.0, 2.5, 2.0
    gt = np.array([[-a, -a], [a, -a], [a, a], [-a, a]])
    w, hgt = 128, 64
    ii, jj = equirect.pixel_grid(w, hgt)
    phi, eps = equirect.pixel_to_angles(ii, jj, w, hgt)
    d = a / np.maximum(np.abs(np.cos(phi)), np.abs(np.sin(phi)))
    d_plane = np.where(eps < 0, h / np.tan(-eps), (c - h) / np.tan(eps))
    expected = [float(np.mean(d_plane < t * d)) for t in (1.25, 1.25 ** 2, 1.25 ** 3)]
    got = delta_i(gt * k, gt, h, c, w, hgt)
    assert got == pytest.approx(expected, abs=1e-12)
    assert 0.3 < got[0] < got[1] < got[2] < 1.0  # the three thresholds really differ here
    # a scale below 1.25 keeps every pixel within the first threshold
    assert delta_i(gt * 1.2, gt, h, c, w, hgt)[0] == 1.0


def test_pose_errors() -> None:
    t, r = pose_errors([1.0, 1.0, 0.1], [0.0, 0.0, -0.1])
    assert t == pytest.approx(math.sqrt(2.0)) and r == pytest.approx(math.degrees(0.2))
    _, r_wrap = pose_errors([0.0, 0.0, 3.1], [0.0, 0.0, -3.1])
    assert r_wrap == pytest.approx(math.degrees(2 * math.pi - 6.2))
    tb, rb = pose_errors(np.zeros((5, 3)), np.ones((5, 3)))
    assert tb.shape == (5,) and np.allclose(rb, math.degrees(1.0))
    with pytest.raises(ValueError, match="x, y, yaw"):
        pose_errors([0.0, 0.0], [0.0, 0.0])
