"""Pictures: layout boundaries land on the projected pixels, seams do not streak, top-down plots are oriented."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from psmnet_core.geometry import equirect, zind_frames
from psmnet_core.viz import draw_layout_on_pano, plot_topdown

GREEN, MAGENTA = (0, 255, 0), (255, 0, 255)


def _is(img: np.ndarray, r: float, c: float, colour) -> bool:
    return bool(np.array_equal(img[int(round(r)), int(round(c)) % img.shape[1]], colour))


def test_floor_and_ceiling_boundaries_are_drawn_where_they_project() -> None:
    w, h = 256, 128
    cam, ceil = 1.4, 2.8
    room = np.array([[-2.0, -3.0], [3.0, -3.0], [3.0, 2.0], [-2.0, 2.0]])
    base = np.zeros((h, w, 3), np.uint8)
    img = draw_layout_on_pano(base, room, cam, ceil, color=GREEN, thickness=3, ceiling_color=MAGENTA)
    assert img.shape == base.shape and img.dtype == np.uint8 and not base.any()  # input left untouched
    for p in ([3.0, 0.5], [-2.0, -1.0], [1.0, 2.0], [0.0, -3.0]):  # points on the walls' feet
        c, r = equirect.floor_to_pixel(np.array(p), w, h, cam)
        assert _is(img, r, c, GREEN), p
        phi, _ = equirect.floor_to_angles(np.array(p), cam)
        eps = equirect.height_to_elevation(np.linalg.norm(p), ceil - cam)
        cc, rc = equirect.angles_to_pixel(phi, eps, w, h)
        assert _is(img, rc, cc, MAGENTA), p
        assert rc < h / 2 < r  # ceiling above the horizon, floor below
    # the horizon row and the bottom rows stay untouched (apart from vertical corner lines)
    assert (img[h - 5:] == 0).all()


def test_unknown_ceiling_draws_the_floor_boundary_alone() -> None:
    w, h, cam = 256, 128, 1.4
    room = np.array([[-2.0, -3.0], [3.0, -3.0], [3.0, 2.0], [-2.0, 2.0]])
    img = draw_layout_on_pano(np.zeros((h, w, 3), np.uint8), room, cam, None, color=GREEN, thickness=3)
    for p in ([3.0, 0.5], [-2.0, -1.0], [1.0, 2.0], [0.0, -3.0]):
        c, r = equirect.floor_to_pixel(np.array(p), w, h, cam)
        assert _is(img, r, c, GREEN), p
    assert not img[: h // 2].any()  # nothing above the horizon: no ceiling line, no corner lines
    for bad in (float("nan"), cam):  # an unknown or impossible ceiling is drawn as no ceiling
        assert np.array_equal(draw_layout_on_pano(np.zeros((h, w, 3), np.uint8), room, cam, bad, color=GREEN, thickness=3), img)


def test_lines_break_at_the_seam_without_streaking() -> None:
    # Turning the room by 180 degrees about the camera shifts its picture by exactly W/2 columns.
    # The room's edge from (-2.5, 1) to (-1, -3) crosses the seam (phi = 180 deg) in one picture and
    # the centre column in the other: with a streak across the image the two would differ by a row.
    w, h = 256, 128
    room = np.array([[-1.0, -3.0], [2.0, -1.0], [1.5, 2.0], [-2.5, 1.0]])
    draw = lambda poly: draw_layout_on_pano(np.zeros((h, w, 3), np.uint8), poly, 1.0, 2.5, color=GREEN, thickness=1)
    img = draw(room)
    turned = np.roll(draw(-room), w // 2, axis=1)
    differ = np.abs(img.astype(int) - turned.astype(int)).max(-1) > 40
    assert differ.sum() < 0.005 * w * h
    # the boundary runs through both border columns near the seam crossing
    c, r = equirect.floor_to_pixel(np.array([-2.125, 0.0]), w, h, 1.0)
    rr = int(round(r))
    assert img[rr - 2:rr + 3, 0].any() and img[rr - 2:rr + 3, w - 1].any()
    # rows between the floor line and the horizon stay empty where no corner line is drawn
    empty_row = int(round(equirect.floor_to_pixel(np.array([-12.0, 0.0]), w, h, 1.0)[1]))
    assert img[empty_row].any(-1).mean() < 0.05


def test_bad_images_and_empty_polygons() -> None:
    with pytest.raises(ValueError, match="width = 2 x height"):
        draw_layout_on_pano(np.zeros((100, 100, 3), np.uint8), np.ones((4, 2)), 1.0, 2.0)
    img = np.full((64, 128, 3), 7, np.uint8)
    assert np.array_equal(draw_layout_on_pano(img, np.zeros((0, 2)), 1.0, 2.0), img)


def test_plot_topdown_orientation_and_file(tmp_path) -> None:
    red, blue = (230, 0, 0), (0, 0, 230)
    far_forward = np.array([[4.0, -0.5], [5.0, -0.5], [5.0, 0.5], [4.0, 0.5]])
    to_the_left = np.array([[0.0, 2.0], [1.0, 2.0], [1.0, 3.0], [0.0, 3.0]])
    path = tmp_path / "top.png"
    img = plot_topdown(path, [("forward", far_forward, red), ("left", to_the_left, blue), ("none", np.zeros((0, 2)), (0, 200, 0))],
                       [("A", np.array([0.0, 0.0, 0.0])), ("B", np.array([1.0, -1.0, 1.5]))], size=400)
    assert img.shape == (400, 400, 3)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, img)

    def centroid(colour):
        rr, cc = np.nonzero(np.all(img == colour, -1))
        assert len(rr) > 20
        return rr.mean(), cc.mean()

    r_fwd, c_fwd = centroid(red)
    r_left, c_left = centroid(blue)
    assert r_fwd < r_left  # +x is up
    assert c_left < c_fwd  # +y is left
    # cameras are dark dots: the pixel at camera A's place is drawn
    assert (np.abs(img.astype(int) - 20).max(-1) <= 5).sum() > 30


def test_real_zind_panorama_with_its_visible_layout(zind_sample_dir) -> None:
    data = json.loads((zind_sample_dir / "zind_data.json").read_text())
    pano = None
    for rooms in data["merger"].values():
        for parts in rooms.values():
            for ps in parts.values():
                for p in ps.values():
                    if pano is None and "layout_visible" in p:
                        pano = p
    assert pano is not None
    img = cv2.cvtColor(cv2.imread(str(zind_sample_dir / pano["image_path"])), cv2.COLOR_BGR2RGB)
    img = cv2.resize(img, (512, 256), interpolation=cv2.INTER_AREA)
    layout = zind_frames.zind_local_to_pano(np.asarray(pano["layout_visible"]["vertices"], dtype=np.float64))
    out = draw_layout_on_pano(img, layout, 1.0, float(pano["ceiling_height"]), color=GREEN, thickness=2, corners=False)
    drawn = np.all(out == GREEN, -1) & ~np.all(img == GREEN, -1)
    # every column carries the floor line (below the horizon) and the ceiling line (above it)
    cols_floor = drawn[128:].any(0).mean()
    cols_ceil = drawn[:128].any(0).mean()
    assert cols_floor > 0.95 and cols_ceil > 0.95
