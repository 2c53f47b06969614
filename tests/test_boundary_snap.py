"""The registration's floor boundary placed on the image's own edges (psmnet_core.pose.boundary_snap)."""
import dataclasses
import math

import numpy as np
import pytest

from psmnet_core.geometry import equirect
from psmnet_core.pose.boundary_snap import EDGE_HEIGHT, edge_map, snap_ranges
from psmnet_core.pose.pose_align import AlignConfig, align_pose, extract_boundary


def _room_image(height: int, wall_range: float, floor=60, wall=200) -> np.ndarray:
    """An equirect RGB image of a round room: floor below the elevation of a wall base ``wall_range`` camera
    heights away, wall above it."""
    w = 2 * height
    jj = np.arange(height, dtype=np.float64)
    _, eps = equirect.pixel_to_angles(np.zeros(height), jj, w, height)
    img = np.where((eps < -math.atan(1.0 / wall_range))[:, None, None], floor, wall)
    return np.broadcast_to(img, (height, w, 3)).astype(np.uint8).copy()


def _floor_prob(height: int, wall_range: float, soft_deg: float = 0.0) -> np.ndarray:
    """A floor probability of the same round room: 1 below its wall base, 0 above (``soft_deg``: a logistic
    ramp of that many degrees across it, as a network's)."""
    if soft_deg <= 0:
        return (_room_image(height, wall_range, 255, 0)[..., 0] / 255.0).astype(np.float64)
    _, eps = equirect.pixel_to_angles(np.zeros(height), np.arange(height, dtype=np.float64), 2 * height, height)
    p = 1.0 / (1.0 + np.exp(-(-math.atan(1.0 / wall_range) - eps) / math.radians(soft_deg)))
    return np.repeat(p[:, None], 2 * height, 1)


def test_edge_map_shape_range_and_size():
    img = _room_image(1024, 2.0)
    e = edge_map(img)
    assert e.shape == (EDGE_HEIGHT, 2 * EDGE_HEIGHT) and e.dtype == np.float32
    assert (e >= 0).all() and e.max() > 10
    small = edge_map(_room_image(256, 2.0))
    assert small.shape == (256, 512)  # a smaller image is used as it is
    np.testing.assert_array_equal(edge_map(img.astype(np.float32) / 255.0), e)  # float [0, 1] or uint8 alike
    # the strongest edge of every column sits on the wall base's row
    _, row = equirect.angles_to_pixel(0.0, -math.atan(1 / 2.0), 1024, 512)
    assert np.all(np.abs(np.argmax(e, 0) - row) <= 1.0)
    with pytest.raises(ValueError, match="RGB"):
        edge_map(np.zeros((64, 128)))
    with pytest.raises(ValueError):
        edge_map(np.zeros((64, 100, 3), np.uint8))


def test_snap_moves_a_nearby_boundary_to_the_edge_and_keeps_a_far_one():
    edges = edge_map(_room_image(512, 2.0))
    cols = np.arange(0, 256, 8)
    near = snap_ranges(cols, np.full(len(cols), 2.15), 256, edges, radius_deg=4.2, prior_deg=2.1)
    np.testing.assert_allclose(near, 2.0, rtol=0.01)
    # too far for the window: nothing to snap to, the range stays
    far = snap_ranges(cols, np.full(len(cols), 6.0), 256, edges, radius_deg=1.0, prior_deg=0.5)
    np.testing.assert_array_equal(far, 6.0)
    # off: unchanged
    np.testing.assert_array_equal(snap_ranges(cols, np.full(len(cols), 2.15), 256, edges, 0.0, 2.1), 2.15)
    # an image whose width is no multiple of the boundary's (300 rows for 256 columns)
    odd = edge_map(_room_image(300, 2.0))
    np.testing.assert_allclose(snap_ranges(cols, np.full(len(cols), 2.15), 256, odd, 4.2, 2.1), 2.0, rtol=0.015)


def test_extract_boundary_on_edges():
    cfg = AlignConfig()
    prob = _floor_prob(128, 2.3, soft_deg=3.0)  # the network's boundary 15 % too far, and unsure over degrees
    edges = edge_map(_room_image(512, 2.0))
    plain = extract_boundary(prob, cfg)
    snapped = extract_boundary(prob, cfg, edges=edges)
    assert np.median(plain.ranges) > 2.2
    np.testing.assert_allclose(snapped.ranges, 2.0, rtol=0.02)
    # where the network is sure (a sharp boundary: the true edge lies where it says floor), the boundary moves
    # within the network's own row at most and does not reach the edge
    sure = extract_boundary(_floor_prob(128, 2.3), cfg, edges=edges)
    assert np.all(sure.ranges > 2.1)
    np.testing.assert_allclose(np.hypot(*snapped.points.T), snapped.ranges)
    np.testing.assert_allclose(snapped.free_range[snapped.columns], snapped.ranges)
    # off: the same boundary as without edges, to the bit
    off = extract_boundary(prob, dataclasses.replace(cfg, snap_radius_deg=0.0), edges=edges)
    np.testing.assert_array_equal(off.points, plain.points)


def test_snap_band_keeps_edges_where_the_network_is_unsure():
    edges = edge_map(_room_image(512, 2.0))
    cols = np.arange(0, 256, 8)
    start = np.full(len(cols), 2.15)
    unsure = _floor_prob(128, 2.15, soft_deg=3.0)
    sure = _floor_prob(128, 2.15)
    np.testing.assert_allclose(snap_ranges(cols, start, 256, edges, 4.2, 2.1, unsure, (0.1, 0.9)), 2.0, rtol=0.01)
    # a sharp network boundary: the edge more than a network row away lies where it is sure of floor
    assert np.all(snap_ranges(cols, start, 256, edges, 4.2, 2.1, sure, (0.1, 0.9)) > 2.06)


def test_align_pose_with_edges_at_zero_offset_and_without():
    prob = _floor_prob(128, 2.0, soft_deg=2.0)
    edges = (edge_map(_room_image(512, 2.0)),) * 2
    a = align_pose(prob, prob, np.zeros(3), AlignConfig())
    b = align_pose(prob, prob, np.zeros(3), AlignConfig(), edges=edges)
    c = align_pose(prob, prob, np.zeros(3), AlignConfig(snap_radius_deg=0.0), edges=edges)
    np.testing.assert_array_equal(a.pose, c.pose)
    assert np.hypot(*b.pose[:2]) < 0.05
