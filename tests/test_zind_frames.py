"""ZInD frames on the real sample tour (CONVENTIONS section 6): relative poses, layouts on real panoramas."""
from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

from psmnet_core.geometry import equirect as E
from psmnet_core.geometry import pose2d as P
from psmnet_core.geometry import zind_frames as Z


def _load_rooms(tour: Path) -> dict:
    """{(floor, complete_room): [(pano_key, pano_dict), ...]} of the tour's merger tree."""
    data = json.loads((tour / "zind_data.json").read_text())
    rooms = {}
    for floor, complete_rooms in data["merger"].items():
        for complete, partials in complete_rooms.items():
            panos = [(f"{partial}/{key}", pano) for partial, pp in partials.items() for key, pano in pp.items()]
            rooms[(floor, complete)] = panos
    return rooms


@pytest.fixture(scope="module")
def tour(zind_sample_dir):
    data = json.loads((zind_sample_dir / "zind_data.json").read_text())
    return zind_sample_dir, data, _load_rooms(zind_sample_dir)


def _polygon(vertices) -> np.ndarray:
    return Z.zind_local_to_pano(np.asarray(vertices, dtype=np.float64))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    pa, pb = Polygon(a).buffer(0), Polygon(b).buffer(0)
    return pa.intersection(pb).area / pa.union(pb).area


def test_local_pano_swap_and_global_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(20, 2))
    sw = Z.zind_local_to_pano(pts)
    np.testing.assert_array_equal(sw, pts[:, ::-1])
    np.testing.assert_array_equal(Z.pano_to_zind_local(sw), pts)
    tr = {"translation": [1.5, -2.0], "rotation": 123.0, "scale": 0.404}
    g = Z.zind_local_to_global(pts, tr)
    # g = s Rccw(theta) p + t, checked on one point by hand
    c, s = math.cos(math.radians(123.0)), math.sin(math.radians(123.0))
    expected0 = 0.404 * np.array([c * pts[0, 0] - s * pts[0, 1], s * pts[0, 0] + c * pts[0, 1]]) + [1.5, -2.0]
    np.testing.assert_allclose(g[0], expected0, atol=1e-12)
    np.testing.assert_allclose(Z.zind_global_to_local(g, tr), pts, atol=1e-12)


def test_relative_pose_matches_the_global_frame_on_random_transforms():
    """Mapping B's local points with the relative pose equals going through the ZInD global frame."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        s = rng.uniform(0.2, 1.0)
        ta = {"translation": rng.normal(size=2).tolist(), "rotation": rng.uniform(-360, 360), "scale": s}
        tb = {"translation": rng.normal(size=2).tolist(), "rotation": rng.uniform(-360, 360), "scale": s}
        pose = Z.zind_relative_pose(ta, tb)
        assert -math.pi < pose[2] <= math.pi
        pts_b_local = rng.normal(size=(9, 2))
        via_global = Z.zind_global_to_local(Z.zind_local_to_global(pts_b_local, tb), ta)
        via_pose = P.apply(pose, Z.zind_local_to_pano(pts_b_local))
        np.testing.assert_allclose(via_pose, Z.zind_local_to_pano(via_global), atol=1e-10)


def test_pano_pose_to_zind_transform_inverts_relative_pose():
    rng = np.random.default_rng(2)
    for k in range(50):
        pose = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-math.pi, math.pi)])
        scale = rng.uniform(0.2, 1.0)
        ref = None
        if k % 2:
            # a reference placed anywhere, even with a scale that differs from the new pano's
            ref = {"translation": rng.normal(size=2).tolist(), "rotation": rng.uniform(-360, 360),
                   "scale": scale if k % 4 == 1 else rng.uniform(0.2, 1.0)}
        tb = Z.pano_pose_to_zind_transform(pose, scale, ref)
        assert tb["scale"] == pytest.approx(scale)
        base = ref or {"translation": [0.0, 0.0], "rotation": 0.0, "scale": scale}
        back = Z.zind_relative_pose(base, tb)
        np.testing.assert_allclose(back[:2], pose[:2], atol=1e-10)
        assert abs(P.wrap_angle(back[2] - pose[2])) < 1e-10


def test_metres_per_unit():
    tr = {"translation": [0, 0], "rotation": 0, "scale": 0.4042260417272217}
    assert Z.metres_per_unit(tr, 3.550087732889448) == pytest.approx(1.435, abs=1e-3)
    assert Z.metres_per_unit(tr, None) is None


def test_layout_complete_maps_between_all_pairs_of_a_room(tour):
    """For the 83 unordered pairs of panos sharing a complete room, both orders: IoU >= 0.9999."""
    _, _, rooms = tour
    n_pairs, worst = 0, 1.0
    for panos in rooms.values():
        for (ka, a), (kb, b) in itertools.combinations(panos, 2):
            n_pairs += 1
            for (kx, x), (ky, y) in (((ka, a), (kb, b)), ((kb, b), (ka, a))):
                pose = Z.zind_relative_pose(x["floor_plan_transformation"], y["floor_plan_transformation"])
                poly_x = _polygon(x["layout_complete"]["vertices"])
                poly_y_in_x = P.apply(pose, _polygon(y["layout_complete"]["vertices"]))
                iou = _iou(poly_x, poly_y_in_x)
                worst = min(worst, iou)
                assert iou >= 0.9999, f"{kx} <- {ky}: IoU {iou:.6f} with pose {pose}"
                # the pose read back into a floor_plan_transformation reproduces y's placement
                back = Z.pano_pose_to_zind_transform(pose, y["floor_plan_transformation"]["scale"],
                                                     x["floor_plan_transformation"])
                g_true = Z.zind_local_to_global(np.zeros((1, 2)), y["floor_plan_transformation"])
                g_back = Z.zind_local_to_global(np.zeros((1, 2)), back)
                np.testing.assert_allclose(g_back, g_true, atol=1e-9)
                dr = back["rotation"] - y["floor_plan_transformation"]["rotation"]
                assert abs(math.remainder(dr, 360.0)) < 1e-9
    assert n_pairs == 83, f"expected 83 same-room pairs in the sample tour, found {n_pairs}"
    assert worst >= 0.9999


def _read_gray(tour_dir: Path, pano: dict):
    path = tour_dir / pano["image_path"]
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, f"cannot read {path}"
    return img


def _densify(poly: np.ndarray, step: float = 0.01) -> np.ndarray:
    out = []
    for k in range(len(poly)):
        a, b = poly[k], poly[(k + 1) % len(poly)]
        n = max(2, int(np.linalg.norm(b - a) / step))
        out.append(a + (b - a) * np.linspace(0.0, 1.0, n, endpoint=False)[:, None])
    return np.concatenate(out)


def _edge_strength(mag: np.ndarray, boundary: np.ndarray) -> float:
    """Mean image gradient magnitude under the floor boundary drawn on the panorama."""
    h, w = mag.shape
    i, j = E.floor_to_pixel(boundary, w, h, 1.0)
    ii = np.round(i).astype(int) % w
    jj = np.clip(np.round(j).astype(int), 0, h - 1)
    return float(mag[jj, ii].mean())


def test_layout_visible_lies_on_the_floor_of_the_real_panorama(tour):
    """A's layout_visible drawn on A's real panorama: on the floor half, and along the image's floor edges.

    The second part is what makes the convention checkable on real pictures: the floor-wall boundary is a
    strong image edge, so the true projection must sit on much stronger gradients than the same layout
    projected with a mirrored (y -> -y), swapped (x <-> y) or 90-degree rotated convention.
    """
    tour_dir, _, rooms = tour
    scores, checked, skipped = [], 0, 0
    for panos in rooms.values():
        for key, pano in panos:
            if "layout_visible" not in pano:
                skipped += 1
                continue
            img = _read_gray(tour_dir, pano)
            h, w = img.shape
            assert w == 2 * h, f"{pano['image_path']} is {w}x{h}, not 2:1"
            poly = _polygon(pano["layout_visible"]["vertices"])
            boundary = _densify(poly)
            i, j = E.floor_to_pixel(boundary, w, h, 1.0)
            assert (j > h / 2).all(), f"{key}: layout_visible rises to row {j.min():.1f} (H = {h})"
            assert (i >= -0.5).all() and (i < w - 0.5).all()
            # the ceiling outline (same polygon at ceiling height) stays in the upper half
            ceil_z = float(pano["ceiling_height"]) - 1.0
            eps = E.height_to_elevation(np.linalg.norm(boundary, axis=-1), ceil_z)
            assert (eps > 0).all(), f"{key}: ceiling outline below the horizon"

            small = cv2.resize(img, (512, 256), interpolation=cv2.INTER_AREA).astype(np.float32)
            small = cv2.GaussianBlur(small, (0, 0), 1.0)
            mag = np.hypot(cv2.Sobel(small, cv2.CV_32F, 1, 0), cv2.Sobel(small, cv2.CV_32F, 0, 1))
            wrong = [poly * [1.0, -1.0], poly[:, ::-1], P.apply(np.array([0.0, 0.0, math.pi / 2]), poly)]
            scores.append([_edge_strength(mag, _densify(p)) for p in [poly] + wrong])
            checked += 1
    assert checked >= 20, f"only {checked} panoramas with layout_visible (skipped {skipped} without)"
    s = np.array(scores)
    mean = s.mean(0)
    # measured on the sample tour: true 82.6, mirrored 38.2, swapped 31.6, rotated 27.6
    assert (mean[0] >= 1.8 * mean[1:]).all(), f"edge strength true vs wrong conventions: {mean}"
    assert (s[:, 0] > s[:, 1:].max(1)).mean() >= 0.75
