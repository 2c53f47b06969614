"""Equirectangular pixel <-> ray <-> floor point round trips and conventions (CONVENTIONS section 2)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from psmnet_core.geometry import equirect as E

SIZES = [(64, 32), (512, 256), (2048, 1024)]  # (W, H)
TOL_PX = 1e-3


def _circular_col_error(a, b, width):
    """Column difference modulo the image width (columns -0.5 and W - 0.5 are the same azimuth)."""
    d = np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))
    return np.minimum(d, width - d)


def _sample_pixels(width: int, height: int, rng: np.random.Generator, below_horizon: bool = False):
    """Fractional pixels spread over the image plus the hard places: the seam, the poles, the horizon."""
    n = 400
    i = rng.uniform(-0.5, width - 0.5, n)
    j_lo = height / 2 - 0.5 + 1e-3 if below_horizon else -0.5 + 1e-3
    j = rng.uniform(j_lo, height - 0.5 - 1e-3, n)
    seam_i = np.array([-0.5, -0.499, -0.25, 0.0, width - 1.0, width - 0.75, width - 0.501])
    if below_horizon:
        # just below the horizon (floor points hundreds of camera heights away) and near the nadir
        edge_j = np.array([height / 2 - 0.5 + 0.01, height / 2, height / 2 + 0.5, height - 1.0, height - 0.5 - 1e-3])
    else:
        edge_j = np.array([-0.5 + 1e-3, 0.0, 1.0, height / 2 - 0.5, height - 1.0, height - 0.5 - 1e-3])
    si, sj = np.meshgrid(seam_i, edge_j, indexing="ij")
    return np.concatenate([i, si.ravel()]), np.concatenate([j, sj.ravel()])


def test_pixel_centre_formulas_match_conventions():
    w, h = 8, 4
    # centre column looks forward (+x); the left half of the image looks to +y; top row up
    u, v = E.pixel_to_uv(np.array(3.5), np.array(1.5), w, h)
    phi, eps = E.uv_to_angles(u, v)
    assert abs(phi) < 1e-12 and abs(eps) < 1e-12
    ray = E.pixel_to_ray(np.array(3.5), np.array(1.5), w, h)
    np.testing.assert_allclose(ray, [1.0, 0.0, 0.0], atol=1e-12)
    # column W/4 - 0.5 (left of centre) looks along +y
    np.testing.assert_allclose(E.pixel_to_ray(np.array(w / 4 - 0.5), np.array(1.5), w, h), [0, 1, 0], atol=1e-12)
    # pixel (0, 0) centre
    phi, eps = E.pixel_to_angles(np.array(0.0), np.array(0.0), w, h)
    assert phi == pytest.approx((0.5 - 0.5 / w) * 2 * math.pi)
    assert eps == pytest.approx((0.5 - 0.5 / h) * math.pi)
    # bottom-half pixel sees the floor at d = h / tan(-eps)
    i, j = np.array(3.5), np.array(3.0)
    _, eps = E.pixel_to_angles(i, j, w, h)
    p = E.pixel_to_floor(i, j, w, h, h=1.7)
    np.testing.assert_allclose(p, [1.7 / math.tan(-eps), 0.0], atol=1e-12)


@pytest.mark.parametrize("width,height", SIZES)
def test_pixel_ray_pixel_numpy(width, height):
    rng = np.random.default_rng(width)
    i, j = _sample_pixels(width, height, rng)
    ray = E.pixel_to_ray(i, j, width, height)
    np.testing.assert_allclose(np.linalg.norm(ray, axis=-1), 1.0, atol=1e-12)
    i2, j2 = E.ray_to_pixel(ray * rng.uniform(0.1, 10.0, (len(i), 1)), width, height)  # any ray length
    assert _circular_col_error(i2, i, width).max() < TOL_PX
    assert np.abs(j2 - j).max() < TOL_PX
    # the result lies in the canonical range [-0.5, W - 0.5)
    assert i2.min() >= -0.5 and i2.max() < width - 0.5


@pytest.mark.parametrize("width,height", SIZES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pixel_ray_pixel_torch_batched(width, height, dtype):
    rng = np.random.default_rng(height)
    i, j = _sample_pixels(width, height, rng)
    n = len(i) // 2 * 2
    it = torch.tensor(i[:n], dtype=dtype).reshape(2, -1)  # a batch of two
    jt = torch.tensor(j[:n], dtype=dtype).reshape(2, -1)
    ray = E.pixel_to_ray(it, jt, width, height)
    assert ray.shape == (2, n // 2, 3) and ray.dtype == dtype
    i2, j2 = E.ray_to_pixel(ray, width, height)
    assert isinstance(i2, torch.Tensor)
    assert _circular_col_error(i2.double().numpy(), it.double().numpy(), width).max() < TOL_PX
    assert (j2.double() - jt.double()).abs().max().item() < TOL_PX


@pytest.mark.parametrize("width,height", SIZES)
def test_pixel_floor_pixel_numpy_and_torch(width, height):
    rng = np.random.default_rng(width + 1)
    i, j = _sample_pixels(width, height, rng, below_horizon=True)
    for cam_h in (1.0, 1.435):
        p = E.pixel_to_floor(i, j, width, height, h=cam_h)
        assert np.isfinite(p).all()
        i2, j2 = E.floor_to_pixel(p, width, height, h=cam_h)
        assert _circular_col_error(i2, i, width).max() < TOL_PX
        assert np.abs(j2 - j).max() < TOL_PX
    # torch, batched (3, K), float64 and float32
    for dtype in (torch.float64, torch.float32):
        k = len(i) // 3
        it = torch.tensor(i[: 3 * k], dtype=dtype).reshape(3, k)
        jt = torch.tensor(j[: 3 * k], dtype=dtype).reshape(3, k)
        p = E.pixel_to_floor(it, jt, width, height, h=1.0)
        assert p.shape == (3, k, 2)
        i2, j2 = E.floor_to_pixel(p, width, height, h=1.0)
        assert _circular_col_error(i2.double().numpy(), it.double().numpy(), width).max() < TOL_PX
        # float32 floor points just below the horizon lie ~1e4 camera heights away; rows still come back
        assert (j2.double() - jt.double()).abs().max().item() < TOL_PX


def test_floor_point_round_trip_and_distance():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (500, 2))
    for cam_h in (1.0, 0.8):
        phi, eps = E.floor_to_angles(pts, cam_h)
        assert (eps < 0).all()
        d = E.elevation_to_floor_distance(eps, cam_h)
        np.testing.assert_allclose(d, np.linalg.norm(pts, axis=-1), rtol=1e-10)
        i, j = E.floor_to_pixel(pts, 1024, 512, cam_h)
        back = E.pixel_to_floor(i, j, 1024, 512, cam_h)
        np.testing.assert_allclose(back, pts, atol=1e-9)


def test_floor_points_below_the_horizon_rows():
    w, h = 512, 256
    pts = np.array([[0.5, 0.0], [3.0, 1.0], [-50.0, 20.0]])
    _, j = E.floor_to_pixel(pts, w, h)
    assert (j > h / 2 - 0.5).all()
    # farther points sit closer to the horizon
    assert j[0] > j[1] > j[2]


def test_camera_foot_point_and_its_gradient():
    """The point straight below the camera maps to the bottom edge, with finite gradients (no NaN)."""
    i, j = E.floor_to_pixel(np.zeros(2), 64, 32)
    assert j == pytest.approx(31.5)
    p = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    u, v = E.floor_to_uv(p)
    (u + v).sum().backward()
    assert torch.isfinite(p.grad).all()


def test_angles_to_uv_wraps_azimuth():
    phi = np.array([0.0, math.pi, -math.pi, 3 * math.pi, -0.25 * math.pi, 2 * math.pi - 1e-9])
    u, _ = E.angles_to_uv(phi, np.zeros_like(phi))
    assert (u >= 0).all() and (u < 1).all()
    np.testing.assert_allclose(np.cos(2 * math.pi * (0.5 - u)), np.cos(phi), atol=1e-9)
    np.testing.assert_allclose(np.sin(2 * math.pi * (0.5 - u)), np.sin(phi), atol=1e-9)


def test_height_to_elevation_and_check_shape():
    assert E.height_to_elevation(np.array(1.0), 1.0) == pytest.approx(math.pi / 4)
    assert E.height_to_elevation(np.array(2.0), -2.0) == pytest.approx(-math.pi / 4)
    ii, jj = E.pixel_grid(6, 3)
    assert ii.shape == (3, 6) and ii[0, 5] == 5 and jj[2, 0] == 2
    E.check_equirect_shape(512, 256)
    with pytest.raises(ValueError, match="width = 2 x height"):
        E.check_equirect_shape(500, 256, "anchor image")
