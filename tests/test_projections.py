"""E2P / CP2 projections and the top-down grid, checked against an analytically rendered textured floor."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch
import torch.nn.functional as F

from psmnet_core.geometry import TopDownGrid
from psmnet_core.geometry import equirect as E
from psmnet_core.geometry import pose2d as P
from psmnet_core.geometry import projections as PR

SKY = 0.2  # constant intensity of everything above the horizon

# (wave vector kx, ky in rad per camera height, amplitude, phase): wavelengths 1.1 to 2.9 camera heights
_WAVES = [(2.1, 0.7, 0.16, 0.0), (-1.3, 2.9, 0.13, 1.0), (3.7, -2.3, 0.09, 2.0), (0.4, -5.6, 0.06, 0.5),
          (5.1, 2.6, 0.05, 4.0)]


def floor_texture(xy: np.ndarray) -> np.ndarray:
    """Smooth but rich intensity in [0, 1] of the world floor at points (..., 2) in camera heights."""
    x, y = xy[..., 0], xy[..., 1]
    f = 0.5 + sum(a * np.sin(kx * x + ky * y + ph) for kx, ky, a, ph in _WAVES)
    return np.clip(f, 0.0, 1.0)


def render_floor_pano(height: int, pose, cam_h: float = 1.0, supersample: int = 3) -> np.ndarray:
    """(H, 2H) equirectangular image of the infinite textured floor seen from a camera at ``pose`` (world frame).

    Each pixel averages ``supersample``^2 sub-pixel rays; a ray below the horizon hits the floor at
    equirect.pixel_to_floor (camera frame), mapped to the world with pose2d.apply.
    """
    width = 2 * height
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    ii, jj = E.pixel_grid(width, height)
    acc = np.zeros((height, width))
    for dj in offs:
        for di in offs:
            i, j = ii + di, jj + dj
            _, eps = E.pixel_to_angles(i, j, width, height)
            below = eps < -1e-9
            # floor point in the camera's frame, in world units (the camera stands cam_h above the floor)
            p_cam = E.pixel_to_floor(i, np.where(below, j, height - 1.0), width, height, cam_h)
            p_world = P.apply(np.asarray(pose, dtype=np.float64), p_cam.reshape(-1, 2)).reshape(height, width, 2)
            acc += np.where(below, floor_texture(p_world), SKY)
    return acc / supersample**2


def _t(img: np.ndarray, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(img, dtype=dtype)[None, None]


POSE_B = np.array([0.9, -0.6, 0.7])  # B in A (= world), camera heights / radians


@pytest.fixture(scope="module")
def scene():
    a = render_floor_pano(256, [0.0, 0.0, 0.0])
    b = render_floor_pano(256, POSE_B)
    grid = TopDownGrid(128, 160.0)
    pts = grid.floor_points()
    mask = (np.linalg.norm(pts, axis=-1) < 3.0) & (np.linalg.norm(pts - POSE_B[:2], axis=-1) < 3.0)
    return a, b, grid, pts, mask


def _mae(x: torch.Tensor, y: np.ndarray, mask: np.ndarray) -> float:
    return float(np.abs(x[0, 0].double().numpy() - y)[mask].mean())


def test_e2p_and_cp2_match_the_true_floor(scene):
    a, b, grid, pts, mask = scene
    assert mask.sum() > 2000
    truth = floor_texture(pts)
    top_a = PR.e2p(_t(a), grid)
    top_b = PR.cp2(_t(b), torch.tensor(POSE_B[None], dtype=torch.float32), grid)
    assert top_a.shape == (1, 1, 128, 128) and top_b.shape == (1, 1, 128, 128)
    mae_a, mae_b = _mae(top_a, truth, mask), _mae(top_b, truth, mask)
    mae_ab = float(np.abs(top_a[0, 0].numpy() - top_b[0, 0].numpy())[mask].mean())
    # measured: 0.00067 (E2P vs truth), 0.00064 (CP2 vs truth), 0.00065 (CP2 vs E2P); texture std 0.166
    assert mae_a < 0.005, mae_a
    assert mae_b < 0.005, mae_b
    assert mae_ab < 0.005, mae_ab


@pytest.mark.parametrize("off", [np.array([0.3, 0.0, 0.0]), np.array([0.0, -0.3, 0.0]),
                                 np.array([0.0, 0.0, math.radians(10)])])
def test_cp2_is_clearly_worse_with_a_wrong_pose(scene, off):
    a, b, grid, _, mask = scene
    top_a = PR.e2p(_t(a), grid)[0, 0].numpy()
    good = PR.cp2(_t(b), torch.tensor(POSE_B[None], dtype=torch.float32), grid)[0, 0].numpy()
    bad = PR.cp2(_t(b), torch.tensor((POSE_B + off)[None], dtype=torch.float32), grid)[0, 0].numpy()
    mae_good = np.abs(good - top_a)[mask].mean()
    mae_bad = np.abs(bad - top_a)[mask].mean()
    # measured: 0.090 (x + 0.3), 0.092 (y - 0.3), 0.095 (yaw + 10 deg) against 0.00065 at the true pose
    assert mae_bad >= 10.0 * mae_good, (mae_good, mae_bad)
    assert mae_bad > 0.03


def test_cp2_with_a_taller_secondary_camera():
    """height_ratio: B at 1.3 A-camera-heights sees the same floor, and CP2 must account for it."""
    grid = TopDownGrid(64, 160.0)
    pose = np.array([-0.4, 0.5, -1.2])
    a = render_floor_pano(128, [0.0, 0.0, 0.0])
    b = render_floor_pano(128, pose, cam_h=1.3)
    pts = grid.floor_points()
    mask = (np.linalg.norm(pts, axis=-1) < 2.5) & (np.linalg.norm(pts - pose[:2], axis=-1) < 2.5)
    top_a = PR.e2p(_t(a), grid)[0, 0].numpy()
    pt = torch.tensor(pose[None], dtype=torch.float32)
    right = PR.cp2(_t(b), pt, grid, height_ratio=torch.tensor([1.3]))[0, 0].numpy()
    wrong = PR.cp2(_t(b), pt, grid)[0, 0].numpy()
    err_right = np.abs(right - top_a)[mask].mean()
    err_wrong = np.abs(wrong - top_a)[mask].mean()
    assert err_right < 0.03 and err_wrong > 3 * err_right, (err_right, err_wrong)


def test_cp2_gradient_matches_finite_differences(scene):
    """d(photometric loss)/d(pose) by autograd through cp2 vs central differences, float64: rtol 1e-5.

    Measured max relative difference 3e-11 at step 1e-6 (bilinear sampling is piecewise linear, so a much
    larger step would cross cell boundaries and differ by ~1e-5).
    """
    a, b, grid, _, mask = scene
    target = PR.e2p(_t(a, torch.float64), grid)
    img_b = _t(b, torch.float64)
    m = torch.as_tensor(mask, dtype=torch.float64)

    def loss(pose: torch.Tensor) -> torch.Tensor:
        top = PR.cp2(img_b, pose[None], grid)
        return (((top - target) ** 2)[0, 0] * m).sum() / m.sum()

    pose0 = torch.tensor(POSE_B + np.array([0.06, -0.04, 0.03]), dtype=torch.float64, requires_grad=True)
    loss(pose0).backward()
    grad = pose0.grad.clone()
    assert torch.isfinite(grad).all() and grad.abs().max() > 1e-3
    fd = torch.zeros(3, dtype=torch.float64)
    step = 1e-6
    with torch.no_grad():
        for k in range(3):
            e = torch.zeros(3, dtype=torch.float64)
            e[k] = step
            fd[k] = (loss(pose0 + e) - loss(pose0 - e)) / (2 * step)
    rel = ((grad - fd).abs() / fd.abs().clamp_min(1e-8)).max().item()
    assert rel < 1e-5, f"autograd {grad.tolist()} vs finite differences {fd.tolist()} (max rel err {rel:.2e})"
    # the loss is smallest near the true pose: gradient descent direction points back towards it
    assert float(torch.dot(grad, pose0.detach() - torch.tensor(POSE_B))) > 0


def test_cp2_gradient_is_finite_when_b_sits_on_a_pixel_centre():
    grid = TopDownGrid(9, 160.0)  # odd size: the centre pixel's floor point is exactly (0, 0)
    pose = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    PR.cp2(torch.rand(1, 2, 16, 32, dtype=torch.float64), pose, grid).sum().backward()
    assert torch.isfinite(pose.grad).all()


def _reference_bilinear_wrap(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (H, W) img at texture coords with horizontal wrap and clamped rows."""
    h, w = img.shape
    x, y = u * w - 0.5, np.clip(v * h - 0.5, 0.0, h - 1.0)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    y1 = np.minimum(y0 + 1, h - 1)
    c0, c1 = x0 % w, (x0 + 1) % w
    top = img[y0, c0] * (1 - fx) + img[y0, c1] * fx
    bot = img[y1, c0] * (1 - fx) + img[y1, c1] * fx
    return top * (1 - fy) + bot * fy


def test_sample_equirect_wraps_at_the_seam():
    rng = np.random.default_rng(0)
    h, w = 6, 12
    img = rng.uniform(size=(h, w))
    img[:, 0], img[:, -1] = 0.0, 1.0
    feat = torch.as_tensor(img, dtype=torch.float64)[None, None]
    row = 2
    v = (row + 0.5) / h
    # u = 0 and u = 1 are the seam: halfway between the last and the first column
    uv = np.array([[0.0, v], [1.0, v], [0.5 / w, v], [1 - 0.5 / w, v], [0.25 / w, v]])
    g = torch.as_tensor(2 * uv - 1)[None, None]
    out = PR.sample_equirect(feat, g)[0, 0, 0].numpy()
    np.testing.assert_allclose(out[:2], 0.5, atol=1e-12)
    np.testing.assert_allclose(out[2:4], [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(out[4], 0.25, atol=1e-12)  # a quarter pixel left of column 0's centre
    # plain grid_sample would not wrap: it clamps to column 0 there
    plain = F.grid_sample(feat, g, mode="bilinear", padding_mode="border", align_corners=False)[0, 0, 0].numpy()
    assert abs(plain[0] - 0.0) < 1e-12
    # everywhere: equal to a bilinear lookup with horizontal wrap
    u, vv = rng.uniform(0, 1, 500), rng.uniform(0, 1, 500)
    g = torch.as_tensor(np.stack([2 * u - 1, 2 * vv - 1], -1))[None, None]
    out = PR.sample_equirect(feat, g)[0, 0, 0].numpy()
    np.testing.assert_allclose(out, _reference_bilinear_wrap(img, u, vv), atol=1e-12)


@pytest.mark.parametrize("height", [32, 64, 128])
@pytest.mark.parametrize("size,fov", [(16, 160.0), (48, 120.0), (96, 160.0)])
def test_e2p_cp2_shapes_and_accuracy_for_several_sizes(height, size, fov):
    grid = TopDownGrid(size, fov)
    a = render_floor_pano(height, [0.0, 0.0, 0.0], supersample=2)
    feat = torch.as_tensor(np.stack([a, 1 - a, a * a]), dtype=torch.float32)[None].repeat(2, 1, 1, 1)
    top = PR.e2p(feat, grid)
    assert top.shape == (2, 3, size, size)
    pose = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.2, 0.1]])
    top_b = PR.cp2(feat, pose, grid)
    assert top_b.shape == (2, 3, size, size)
    # zero pose: CP2 is E2P
    assert torch.allclose(top_b[0], top[0], atol=1e-6)
    pts = grid.floor_points()
    near = np.linalg.norm(pts, axis=-1) < 2.0
    if near.sum() < 10:
        return
    mae = np.abs(top[0, 0].numpy() - floor_texture(pts))[near].mean()
    # coarse panoramas blur the floor; even 64x32 stays within 0.05 of the truth near the camera
    assert mae < {32: 0.05, 64: 0.02, 128: 0.01}[height], mae


def test_e2p_grid_cached_and_cp2_grid_depends_on_pose():
    grid = TopDownGrid(32, 160.0)
    g1 = PR.e2p_grid(grid)
    assert PR.e2p_grid(TopDownGrid(32, 160.0)) is g1  # same object: built once
    assert g1.shape == (1, 32, 32, 2) and not g1.requires_grad
    assert PR.e2p_grid(grid, dtype=torch.float64) is not g1
    assert PR.e2p_grid(grid, dtype=torch.float64).dtype == torch.float64
    assert PR.e2p_grid(TopDownGrid(32, 120.0)) is not g1
    poses = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.5], [0.5, -0.3, 2.0]])
    c = PR.cp2_grid(poses, grid)
    assert c.shape == (4, 32, 32, 2)
    assert torch.allclose(c[0], g1[0], atol=1e-6)
    for k in range(1, 4):
        assert (c[k] - g1[0]).abs().max() > 1e-2
        # each pose of a batch gives the grid it gives alone
        assert torch.allclose(c[k], PR.cp2_grid(poses[k:k + 1], grid)[0], atol=1e-6)
    # CP2 of a pose equals the E2P formula applied to floor points moved into B's frame
    pts_b = P.apply_inverse(poses[3].double().numpy(), grid.floor_points().reshape(-1, 2))
    u, v = E.floor_to_uv(pts_b)
    expected = np.stack([2 * u - 1, 2 * v - 1], -1).reshape(32, 32, 2)
    np.testing.assert_allclose(c[3].numpy(), expected, atol=1e-5)
    with pytest.raises(ValueError, match="pose must have shape"):
        PR.cp2_grid(torch.zeros(3), grid)


@pytest.mark.parametrize("size,factor", [(8, 2), (8, 3), (7, 3)])
def test_widened_view_has_the_same_pixels_with_the_view_at_its_centre(size, factor):
    grid = TopDownGrid(size, 120.0)
    wide, o = grid.widened(factor), grid.widened_offset(factor)
    assert wide.size == factor * size and wide.pixel_size == pytest.approx(grid.pixel_size)
    np.testing.assert_allclose(wide.floor_points()[o:o + size, o:o + size], grid.floor_points(), atol=1e-12)


def test_a_view_that_cannot_be_widened_on_whole_pixels_is_refused():
    for size, factor in ((7, 2), (8, 0)):
        with pytest.raises(ValueError, match="whole pixels"):
            TopDownGrid(size, 120.0).widened(factor)


def test_topdown_grid_conventions():
    grid = TopDownGrid(8, 90.0)
    assert grid.half_extent == pytest.approx(1.0)
    # row 0 is forward (+x), column 0 is left (+y)
    np.testing.assert_allclose(grid.pixel_to_floor(np.array(0.0), np.array(0.0)), [0.875, 0.875])
    np.testing.assert_allclose(grid.pixel_to_floor(np.array(7.0), np.array(7.0)), [-0.875, -0.875])
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (50, 2))
    r, c = grid.floor_to_pixel(pts)
    np.testing.assert_allclose(grid.pixel_to_floor(r, c), pts, atol=1e-12)
    big = TopDownGrid(200, 160.0)
    square = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    m = big.rasterize(square)
    inside = np.linalg.norm(big.floor_points(), ord=np.inf, axis=-1) < 1.0
    assert (m == inside).all()  # exactly the pixels whose centres are inside
    assert m.sum() * big.pixel_size**2 == pytest.approx(4.0, rel=0.05)
    tri = np.array([[2.0, 0.0], [-1.0, 1.5], [-1.0, -1.5]])
    centres = big.floor_points()
    want = shapely.contains_xy(shapely.Polygon(tri), centres[..., 0], centres[..., 1])
    assert (big.rasterize(tri) != want).sum() <= 0.01 * want.sum()  # only boundary pixels may differ
    assert not big.rasterize(square[:2]).any()
    vis = PR.visible_floor_mask(big, 2.0)
    assert vis.shape == (200, 200) and vis.float().mean().item() == pytest.approx(math.pi * 4 / (2 * big.half_extent) ** 2, rel=0.03)
    for bad in [dict(size=0), dict(fov_deg=180.0)]:
        with pytest.raises(ValueError):
            TopDownGrid(**bad)
