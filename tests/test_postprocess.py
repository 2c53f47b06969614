"""Mask -> polygon: Mostly Manhattan and Douglas-Peucker on rasterised known rooms, and bad masks."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

from psmnet_core.geometry import TopDownGrid
from psmnet_core.geometry.pose2d import rot2
from psmnet_core.layout.postprocess import (
    MaskPolygonConfig,
    MostlyManhattanConfig,
    PolygonResult,
    douglas_peucker,
    mask_to_polygon,
    mostly_manhattan,
    signed_area,
)

GRID = TopDownGrid(size=160, fov_deg=140.0)  # half-extent 2.75 camera heights, 0.034 per pixel

SHAPES = {  # camera-height units, all CCW, inside the view after any rotation
    "rect": np.array([[-1.0, -1.5], [1.2, -1.5], [1.2, 1.3], [-1.0, 1.3]]),
    "L": np.array([[-1.0, -1.0], [1.5, -1.0], [1.5, 0.2], [0.3, 0.2], [0.3, 1.4], [-1.0, 1.4]]),
    "T": np.array([[-1.4, 0.4], [-0.4, 0.4], [-0.4, -1.3], [0.4, -1.3], [0.4, 0.4], [1.4, 0.4], [1.4, 1.2], [-1.4, 1.2]]),
    "U": np.array([[-1.4, -1.2], [1.4, -1.2], [1.4, 1.2], [0.6, 1.2], [0.6, -0.3], [-0.6, -0.3], [-0.6, 1.2], [-1.4, 1.2]]),
}
# a rectangle with one corner cut by a 45-degree wall
CUT45 = np.array([[-1.2, -1.2], [1.2, -1.2], [1.2, 0.3], [0.3, 1.2], [-1.2, 1.2]])


def _rotate(poly: np.ndarray, deg: float, shift=(0.1, -0.05)) -> np.ndarray:
    return poly @ rot2(math.radians(deg)).T + np.asarray(shift)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    pa, pb = Polygon(a), Polygon(b)
    return pa.intersection(pb).area / pa.union(pb).area


def _flip_border(mask: np.ndarray, rng: np.random.Generator, p: float = 0.3) -> np.ndarray:
    """Random erosion/dilation: each pixel on either side of the boundary flips with probability p."""
    m = mask.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    outer = (cv2.dilate(m, k) == 1) & (m == 0)
    inner = (m == 1) & (cv2.erode(m, k) == 0)
    out = mask.copy()
    out[outer & (rng.random(m.shape) < p)] = True
    out[inner & (rng.random(m.shape) < p)] = False
    return out


def _blur_noise(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A soft, noisy probability map like a network's: blurred mask plus pixel noise."""
    prob = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 2.0)
    return prob + rng.normal(0.0, 0.15, mask.shape).astype(np.float32)


def _edge_angles_deg(poly: np.ndarray) -> np.ndarray:
    e = np.roll(poly, -1, axis=0) - poly
    return np.degrees(np.arctan2(e[:, 1], e[:, 0]))


def _check_ring(poly: np.ndarray) -> None:
    assert poly.ndim == 2 and poly.shape[1] == 2 and len(poly) >= 3
    assert signed_area(poly) > 0, "polygon must be counter-clockwise"
    d = np.linalg.norm(poly - np.roll(poly, -1, axis=0), axis=1)
    assert d.min() > 1e-6, "repeated vertex"
    assert Polygon(poly).is_valid


@pytest.mark.parametrize("name", sorted(SHAPES))
@pytest.mark.parametrize("deg", [23.0, -37.0])
@pytest.mark.parametrize("noise", ["clean", "flip", "blur"])
def test_mostly_manhattan_recovers_manhattan_rooms(name: str, deg: float, noise: str) -> None:
    rng = np.random.default_rng(abs(int(deg)) * 7 + len(name))
    truth = _rotate(SHAPES[name], deg)
    mask = GRID.rasterize(truth)
    data = {"clean": mask, "flip": _flip_border(mask, rng), "blur": _blur_noise(mask, rng)}[noise]
    res = mask_to_polygon(data, GRID)
    assert isinstance(res, PolygonResult) and res.reason is None
    _check_ring(res.polygon)
    assert _iou(res.polygon, truth) >= 0.97
    assert len(res.polygon) == len(truth)
    # every wall lies on one of the room's two axes
    dev = (_edge_angles_deg(res.polygon) - deg + 45.0) % 90.0 - 45.0
    assert np.abs(dev).max() < 1.0


@pytest.mark.parametrize("deg", [0.0, 23.0])
@pytest.mark.parametrize("noise", ["clean", "flip"])
def test_mostly_manhattan_keeps_a_45_degree_wall(deg: float, noise: str) -> None:
    rng = np.random.default_rng(3)
    truth = _rotate(CUT45, deg)
    mask = GRID.rasterize(truth)
    if noise == "flip":
        mask = _flip_border(mask, rng)
    res = mask_to_polygon(mask, GRID)
    _check_ring(res.polygon)
    assert len(res.polygon) == 5
    assert _iou(res.polygon, truth) >= 0.97
    rel = (_edge_angles_deg(res.polygon) - deg) % 90.0
    off_axis = np.minimum(rel, 90.0 - rel)
    # four walls on the axes, one kept at 45 degrees to them
    assert np.sum(off_axis < 1.0) == 4
    assert np.abs(np.sort(off_axis)[-1] - 45.0) < 3.0


def test_wall_five_degrees_off_axis_snaps() -> None:
    t5 = math.tan(math.radians(5.0))
    truth = _rotate(np.array([[-1.0, -1.2], [1.0, -1.2], [1.0 + 2.4 * t5, 1.2], [-1.0, 1.2]]), 23.0)
    res = mask_to_polygon(GRID.rasterize(truth), GRID, gamma_deg=10.0)
    _check_ring(res.polygon)
    assert len(res.polygon) == 4
    dev = (_edge_angles_deg(res.polygon) - 23.0 + 45.0) % 90.0 - 45.0
    assert np.abs(dev).max() < 1.0, "the 5-degree wall must be snapped onto the dominant axes"
    # with gamma below 5 degrees the wall is kept as it is
    kept = mask_to_polygon(GRID.rasterize(truth), GRID, gamma_deg=3.0)
    dev_kept = (_edge_angles_deg(kept.polygon) - 23.0 + 45.0) % 90.0 - 45.0
    assert np.abs(np.abs(dev_kept).max() - 5.0) < 1.5
    assert _iou(kept.polygon, truth) > _iou(res.polygon, truth)


def test_douglas_peucker_method() -> None:
    truth = _rotate(SHAPES["L"], 23.0)
    res = mask_to_polygon(GRID.rasterize(truth), GRID, method="douglas_peucker")
    _check_ring(res.polygon)
    assert _iou(res.polygon, truth) >= 0.96
    # no snapping: on a clean mask it finds the six corners too, but its walls are not exactly on axis
    assert 6 <= len(res.polygon) <= 8


def test_douglas_peucker_on_points_keeps_corners() -> None:
    # a dense square ring with small wiggles: the four corners survive
    t = np.linspace(0, 1, 50, endpoint=False)
    sides = [np.stack([t, 0 * t], 1), np.stack([1 + 0 * t, t], 1), np.stack([1 - t, 1 + 0 * t], 1), np.stack([0 * t, 1 - t], 1)]
    ring = np.concatenate(sides) + np.random.default_rng(0).normal(0, 0.001, (200, 2))
    out = douglas_peucker(ring)
    assert len(out) == 4
    assert np.allclose(np.sort(np.round(out).sum(1)), [0, 1, 1, 2])


def test_mostly_manhattan_on_points() -> None:
    # a slightly wobbly rectangle given as a point list snaps to a clean rectangle
    poly = np.array([[0.0, 0.0], [2.0, 0.05], [2.02, 1.0], [0.0, 1.03]])
    out = mostly_manhattan(poly, MostlyManhattanConfig(gamma_deg=10.0))
    assert len(out) == 4 and signed_area(out) > 0
    dev = (_edge_angles_deg(out) + 45.0) % 90.0
    dev = dev - dev.mean()
    assert np.abs(dev).max() < 1e-6
    # clockwise input comes back counter-clockwise
    assert signed_area(mostly_manhattan(poly[::-1])) > 0


def test_options_come_in_their_config() -> None:
    # the regularisation's options: a forced orientation 30 degrees off the walls, within gamma = 35, turns them
    poly = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]])
    out = mostly_manhattan(poly, MostlyManhattanConfig(gamma_deg=35.0, theta0=math.radians(30.0)))
    assert np.allclose((_edge_angles_deg(out) - 30.0 + 45.0) % 90.0, 45.0)
    with pytest.raises(TypeError, match="MostlyManhattanConfig"):
        mostly_manhattan(poly, 10.0)
    # the mask options: a minimum area above the blob's refuses it, and says so
    mask = GRID.rasterize(SHAPES["rect"])
    assert mask_to_polygon(mask, GRID).ok
    res = mask_to_polygon(mask, GRID, config=MaskPolygonConfig(min_area_px=float(mask.sum()) * 2))
    assert not res.ok and "too small" in res.reason
    with pytest.raises(TypeError, match="MaskPolygonConfig"):
        mask_to_polygon(mask, GRID, config={"min_area_px": 1.0})


# ----------------------------------------------------------------------------- robustness


def test_empty_mask_gives_reason() -> None:
    res = mask_to_polygon(np.zeros((GRID.size, GRID.size), bool), GRID)
    assert res.polygon.shape == (0, 2) and "no floor pixel" in res.reason


def test_all_nan_gives_reason() -> None:
    res = mask_to_polygon(np.full((GRID.size, GRID.size), np.nan), GRID)
    assert res.polygon.shape == (0, 2) and "NaN" in res.reason


def test_nan_pixels_count_as_not_floor() -> None:
    truth = _rotate(SHAPES["rect"], 23.0)
    prob = GRID.rasterize(truth).astype(np.float64)
    prob[::7, ::5] = np.nan  # scattered NaN inside and outside
    ref = mask_to_polygon(GRID.rasterize(truth), GRID)
    res = mask_to_polygon(prob, GRID)
    assert res.reason is None and _iou(res.polygon, ref.polygon) > 0.97


def test_all_ones_is_the_whole_view() -> None:
    res = mask_to_polygon(np.ones((GRID.size, GRID.size), np.float32), GRID)
    e = GRID.half_extent
    assert res.reason is None and res.touches_border
    _check_ring(res.polygon)
    assert len(res.polygon) == 4
    assert np.allclose(np.abs(res.polygon), e, atol=1e-6)


def test_mask_touching_border_is_cut_at_the_view_edge() -> None:
    e = GRID.half_extent
    truth = np.array([[-1.0, -1.0], [e + 1.0, -1.0], [e + 1.0, 1.0], [-1.0, 1.0]])  # runs out of the view at +x
    res = mask_to_polygon(GRID.rasterize(truth), GRID)
    _check_ring(res.polygon)
    assert res.touches_border and len(res.polygon) == 4
    assert res.polygon[:, 0].max() == pytest.approx(e, abs=1e-6)
    clipped = Polygon(truth).intersection(Polygon([(-e, -e), (e, -e), (e, e), (-e, e)]))
    assert _iou(res.polygon, np.asarray(clipped.exterior.coords)[:-1]) > 0.98


def test_several_blobs_take_the_largest() -> None:
    big = _rotate(SHAPES["rect"], 23.0, shift=(0.0, 0.0)) * 0.7
    small = np.array([[1.8, 1.8], [2.4, 1.8], [2.4, 2.4], [1.8, 2.4]])
    mask = GRID.rasterize(big) | GRID.rasterize(small)
    res = mask_to_polygon(mask, GRID)
    assert res.n_components == 2
    assert _iou(res.polygon, big) > 0.97


def test_holes_are_ignored() -> None:
    truth = _rotate(SHAPES["rect"], 23.0)
    hole = np.array([[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]])
    mask = GRID.rasterize(truth) & ~GRID.rasterize(hole)
    res = mask_to_polygon(mask, GRID)
    assert len(res.polygon) == 4 and _iou(res.polygon, truth) > 0.97


@pytest.mark.parametrize("method", ["mostly_manhattan", "douglas_peucker"])
def test_tiny_blob_gives_reason(method: str) -> None:
    mask = np.zeros((GRID.size, GRID.size), bool)
    mask[80:83, 80:83] = True  # 9 pixels
    res = mask_to_polygon(mask, GRID, method=method)
    assert res.polygon.shape == (0, 2) and "too small" in res.reason
    mask[80, 80] = True
    single = np.zeros_like(mask)
    single[10, 10] = True
    assert mask_to_polygon(single, GRID, method=method).polygon.shape == (0, 2)
    # a thin line of pixels has no area either
    line = np.zeros_like(mask)
    line[50, 20:120] = True
    r = mask_to_polygon(line, GRID, method=method)
    assert r.polygon.shape == (0, 2) and r.reason


def test_threshold_applies_to_probabilities() -> None:
    truth = _rotate(SHAPES["rect"], 23.0)
    prob = GRID.rasterize(truth) * 0.7
    assert mask_to_polygon(prob, GRID, threshold=0.5).reason is None
    assert mask_to_polygon(prob, GRID, threshold=0.8).polygon.shape == (0, 2)


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="shape"):
        mask_to_polygon(np.zeros((10, 12)), GRID)
    with pytest.raises(ValueError, match="method"):
        mask_to_polygon(np.zeros((GRID.size, GRID.size)), GRID, method="manhattan")


def test_random_blobs_never_raise() -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        prob = cv2.GaussianBlur(rng.random((GRID.size, GRID.size)).astype(np.float32), (0, 0), rng.uniform(1, 8))
        prob = (prob - prob.min()) / (np.ptp(prob) + 1e-9)
        for method in ("mostly_manhattan", "douglas_peucker"):
            res = mask_to_polygon(prob, GRID, method=method, threshold=0.6)
            if len(res.polygon):
                _check_ring(res.polygon)
            else:
                assert res.reason


def test_polygon_to_mostly_manhattan_keeps_a_clean_shape_and_squares_a_ragged_one():
    from psmnet_core.layout import metrics
    from psmnet_core.layout.postprocess import polygon_to_mostly_manhattan

    grid = TopDownGrid(128, 160.0)
    ell = np.array([[-2.0, -1.5], [2.0, -1.5], [2.0, 0.5], [0.3, 0.5], [0.3, 1.6], [-2.0, 1.6]])
    res = polygon_to_mostly_manhattan(ell, grid)
    assert res.ok and len(res.polygon) == 6
    assert metrics.iou_2d(res.polygon, ell) > 0.99
    # a wall turned 3 degrees off the others is snapped: every wall ends parallel or perpendicular to the rest
    ragged = ell.copy()
    ragged[1, 1] += 4.0 * math.tan(math.radians(3.0))
    out = polygon_to_mostly_manhattan(ragged, grid).polygon
    edges = np.diff(np.vstack([out, out[:1]]), axis=0)
    quarter_turns = np.exp(4j * np.arctan2(edges[:, 1], edges[:, 0]))  # equal for walls on one pair of axes
    assert len(out) == 6 and np.abs(quarter_turns - quarter_turns[0]).max() < 1e-6
    assert metrics.iou_2d(out, ragged) > 0.97
    assert not polygon_to_mostly_manhattan(ell[:2], grid).ok
    with pytest.raises(ValueError, match="supersample"):
        polygon_to_mostly_manhattan(ell, grid, supersample=0)
