"""Pictures with OpenCV: layouts drawn on panoramas and top-down plots of polygons and cameras.

Images are RGB uint8 arrays (H, W, 3); colours are RGB tuples. Files are PNGs
written atomically (temporary file in the same folder, then os.replace).
"""
from __future__ import annotations

import math
import os
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from .atomic_io import atomic_write_bytes
from .geometry import equirect

Colour = Tuple[int, int, int]
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SHIFT = 4  # sub-pixel bits for cv2 drawing


def write_png(path: str | os.PathLike, image_rgb: np.ndarray) -> None:
    """Write an RGB image as a PNG, atomically."""
    path = os.fspath(path)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"could not encode a PNG for {path}")
    atomic_write_bytes(path, buf.tobytes())


def label(img: np.ndarray, text: str, org: Tuple[int, int] = (6, 6), scale: float = 0.5) -> None:
    """White text on a dark box whose top-left corner is ``org`` (in place)."""
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    x, y = org
    cv2.rectangle(img, (x, y), (x + tw + 8, y + th + base + 6), (20, 20, 20), -1)
    cv2.putText(img, text, (x + 4, y + th + 3), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)


# ----------------------------------------------------------------------------- layout on a panorama


def _dense_boundary(polygon: np.ndarray, width: int) -> np.ndarray:
    """Points along every edge of a closed polygon, dense enough for about one sample per image pixel."""
    p = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    out = []
    for a, b in zip(p, np.roll(p, -1, axis=0)):
        ab = b - a
        length = float(np.linalg.norm(ab))
        # distance from the camera to the segment bounds the angle it subtends
        t = float(np.clip(-np.dot(a, ab) / max(length * length, 1e-18), 0.0, 1.0))
        dist = max(float(np.linalg.norm(a + t * ab)), 1e-3 * max(length, 1e-9))
        n = int(np.clip(math.ceil(2.0 * length / dist * width / (2.0 * math.pi)) + 2, 2, 8 * width))
        s = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
        out.append(a + s * ab)
    out.append(p[:1])
    return np.concatenate(out)


def _seam_runs(cols: np.ndarray, rows: np.ndarray, width: int) -> list:
    """Split a polyline at the image seam; each piece is continued past the border so no gap shows."""
    pts = np.stack([cols, rows], -1)
    runs, cur = [], [pts[0]]
    for k in range(1, len(pts)):
        dc = pts[k, 0] - pts[k - 1, 0]
        if abs(dc) > width / 2.0:
            wrap = -width if dc > 0 else width
            cur.append(pts[k] + [wrap, 0.0])
            runs.append(np.array(cur))
            cur = [pts[k - 1] - [wrap, 0.0], pts[k]]
        else:
            cur.append(pts[k])
    runs.append(np.array(cur))
    return runs


def _polyline(img: np.ndarray, runs: list, colour: Colour, thickness: int) -> None:
    # pixel (i, j) centre is at integer coordinates for OpenCV, as in CONVENTIONS 2
    for run in runs:
        if len(run) >= 2:
            pts = np.round(run * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, tuple(int(c) for c in colour), thickness, cv2.LINE_AA, _SHIFT)


def draw_layout_on_pano(
    image_rgb: np.ndarray,
    polygon_in_this_pano_frame: np.ndarray,
    camera_height: float,
    ceiling_height: Optional[float],
    color: Colour = (0, 255, 0),
    thickness: int = 2,
    ceiling_color: Optional[Colour] = None,
    corners: bool = True,
) -> np.ndarray:
    """A copy of an equirectangular RGB image with the layout's floor and ceiling boundaries drawn.

    polygon_in_this_pano_frame: floor polygon (N, 2) in the panorama's own frame, same unit as
    the heights (metres, or camera heights with camera_height = 1). ceiling_height is floor to
    ceiling; None (or a value that is not finite or not above the camera) draws the floor boundary
    alone (no ceiling line, no corners). Every edge is sampled densely on the floor, projected with the equirect formulas,
    and broken at the image seam; ``corners`` adds the vertical wall-wall lines.
    """
    img = np.array(image_rgb, dtype=np.uint8, copy=True)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"draw_layout_on_pano: expected an RGB image (H, W, 3), got shape {img.shape}")
    h_img, w_img = img.shape[:2]
    equirect.check_equirect_shape(w_img, h_img, "panorama")
    poly = np.asarray(polygon_in_this_pano_frame, dtype=np.float64).reshape(-1, 2)
    if len(poly) < 2 or not np.isfinite(poly).all():
        return img
    ceiling_color = color if ceiling_color is None else ceiling_color
    pts = _dense_boundary(poly, w_img)
    col_f, row_f = equirect.floor_to_pixel(pts, w_img, h_img, float(camera_height))
    if ceiling_height is None or not math.isfinite(float(ceiling_height)) or float(ceiling_height) <= float(camera_height):
        _polyline(img, _seam_runs(col_f, row_f, w_img), color, thickness)
        return img
    up = float(ceiling_height) - float(camera_height)
    phi, _ = equirect.floor_to_angles(pts, float(camera_height))
    dist = np.linalg.norm(pts, axis=-1)
    col_c, row_c = equirect.angles_to_pixel(phi, equirect.height_to_elevation(dist, up), w_img, h_img)
    _polyline(img, _seam_runs(col_f, row_f, w_img), color, thickness)
    _polyline(img, _seam_runs(col_c, row_c, w_img), ceiling_color, thickness)
    if corners:
        vf_c, vf_r = equirect.floor_to_pixel(poly, w_img, h_img, float(camera_height))
        vphi, _ = equirect.floor_to_angles(poly, float(camera_height))
        vc_c, vc_r = equirect.angles_to_pixel(vphi, equirect.height_to_elevation(np.linalg.norm(poly, axis=-1), up), w_img, h_img)
        for c0, r0, r1 in zip(vf_c, vf_r, vc_r):
            _polyline(img, [np.array([[c0, r0], [c0, r1]])], color, max(1, thickness // 2))
    return img


# ----------------------------------------------------------------------------- top-down plot


def _nice_step(span_m: float, max_lines: int = 16) -> float:
    for step in (0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0):
        if span_m / step <= max_lines:
            return step
    return 10.0 ** math.ceil(math.log10(span_m / max_lines))


def plot_topdown(
    path_or_none: Optional[str | os.PathLike],
    layers: Sequence[Tuple[str, np.ndarray, Colour]],
    cameras: Sequence[Tuple[str, np.ndarray]] = (),
    size: int = 800,
    title: Optional[str] = None,
    margin: float = 0.08,
) -> np.ndarray:
    """A top-down picture (RGB, size x size) of polygons in metres, drawn as seen from above:
    +x up, +y left (the pano frame's top-down view, CONVENTIONS 5).

    layers:  (label, polygon (N, 2) metres, RGB colour) - e.g. GT, prediction, baseline; an
             empty polygon still gets its legend entry, marked "(none)".
    cameras: (label, pose (x, y, yaw)) drawn as dots with a heading tick.
    The extent fits every polygon and camera; a metre grid and a scale bar give the scale.
    Writes a PNG to ``path_or_none`` when given. Returns the image.
    """
    if size < 100:
        raise ValueError(f"plot_topdown: size must be at least 100 pixels, got {size}")
    polys = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for _, p, _ in layers]
    cams = [np.asarray(p, dtype=np.float64).reshape(-1)[:3] for _, p in cameras]
    pts = [p for p in polys if len(p) and np.isfinite(p).all()] + [c[None, :2] for c in cams if np.isfinite(c).all()]
    allp = np.concatenate(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(0), allp.max(0)
    centre = 0.5 * (lo + hi)
    span = max(float((hi - lo).max()), 1.0) * (1.0 + 2.0 * margin)
    scale = size / span  # pixels per metre

    def to_px(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
        col = size / 2.0 - (p[:, 1] - centre[1]) * scale  # +y to the left
        row = size / 2.0 - (p[:, 0] - centre[0]) * scale  # +x up
        return np.stack([col, row], -1)

    def ipts(p: np.ndarray) -> np.ndarray:
        return np.round(to_px(p) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)

    img = np.full((size, size, 3), 255, np.uint8)
    # metre grid
    step = _nice_step(span)
    grid_c = (225, 225, 225)
    x0, x1 = centre[0] - span / 2, centre[0] + span / 2
    y0, y1 = centre[1] - span / 2, centre[1] + span / 2
    for gx in np.arange(math.ceil(x0 / step) * step, x1, step):
        r = int(round(size / 2.0 - (gx - centre[0]) * scale))
        cv2.line(img, (0, r), (size - 1, r), grid_c, 1)
    for gy in np.arange(math.ceil(y0 / step) * step, y1, step):
        c = int(round(size / 2.0 - (gy - centre[1]) * scale))
        cv2.line(img, (c, 0), (c, size - 1), grid_c, 1)
    # layers: translucent fill, then outlines on top
    fill = img.copy()
    for (label, _, colour), p in zip(layers, polys):
        if len(p) >= 3 and np.isfinite(p).all():
            cv2.fillPoly(fill, [ipts(p)], tuple(int(v) for v in colour), cv2.LINE_AA, _SHIFT)
    img = cv2.addWeighted(fill, 0.18, img, 0.82, 0.0)
    for (label, _, colour), p in zip(layers, polys):
        if len(p) >= 2 and np.isfinite(p).all():
            cv2.polylines(img, [ipts(p)], True, tuple(int(v) for v in colour), 2, cv2.LINE_AA, _SHIFT)
    # cameras: dot + heading tick + label
    tick = max(12.0, 0.04 * size)
    for (label, _), c in zip(cameras, cams):
        if not np.isfinite(c).all():
            continue
        pc = to_px(c[:2])[0]
        head = to_px(c[:2] + np.array([math.cos(c[2]), math.sin(c[2])]) * tick / scale)[0]
        cv2.line(img, tuple(np.round(pc).astype(int)), tuple(np.round(head).astype(int)), (20, 20, 20), 2, cv2.LINE_AA)
        cv2.circle(img, tuple(np.round(pc).astype(int)), 5, (20, 20, 20), -1, cv2.LINE_AA)
        cv2.putText(img, str(label), (int(pc[0]) + 8, int(pc[1]) + 16), _FONT, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    # legend, on a white panel so that it stays readable over the drawing
    rows_needed = len(layers) + (1 if cameras else 0) + (1 if title else 0)
    labels = [str(lab) + " (none)" for lab, _, _ in layers] + (["camera (tick: heading)"] if cameras else []) + ([title] if title else [])
    width_needed = max([cv2.getTextSize(t, _FONT, 0.55, 1)[0][0] for t in labels] + [0]) + 54
    if rows_needed:
        panel = img.copy()
        cv2.rectangle(panel, (4, 4), (min(size - 4, width_needed), 10 + 21 * rows_needed), (255, 255, 255), -1)
        img = cv2.addWeighted(panel, 0.85, img, 0.15, 0.0)
    y = 22
    if title:
        cv2.putText(img, title, (10, y), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        y += 24
    for (label, _, colour), p in zip(layers, polys):
        cv2.line(img, (12, y - 5), (36, y - 5), tuple(int(v) for v in colour), 3, cv2.LINE_AA)
        text = str(label) + ("" if len(p) >= 3 else " (none)")
        cv2.putText(img, text, (44, y), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        y += 20
    if cameras:
        cv2.circle(img, (24, y - 5), 5, (20, 20, 20), -1, cv2.LINE_AA)
        cv2.putText(img, "camera (tick: heading)", (44, y), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    # scale bar (bottom right) and axes (bottom left)
    bar = int(round(step * scale))
    xr, yb = size - 20, size - 20
    cv2.line(img, (xr - bar, yb), (xr, yb), (0, 0, 0), 3)
    for xe in (xr - bar, xr):
        cv2.line(img, (xe, yb - 6), (xe, yb + 4), (0, 0, 0), 2)
    label = f"{step:g} m (grid {step:g} m)"
    (tw, _), _ = cv2.getTextSize(label, _FONT, 0.5, 1)
    cv2.putText(img, label, (xr - tw, yb - 10), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    ox, oy = 30, size - 20
    cv2.arrowedLine(img, (ox, oy), (ox, oy - 40), (0, 0, 0), 2, cv2.LINE_AA, tipLength=0.25)
    cv2.arrowedLine(img, (ox, oy), (ox - 25, oy), (0, 0, 0), 2, cv2.LINE_AA, tipLength=0.3)
    cv2.putText(img, "x", (ox + 5, oy - 34), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "y", (ox - 28, oy - 8), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if path_or_none is not None:
        write_png(path_or_none, img)
    return img


__all__ = ["draw_layout_on_pano", "label", "plot_topdown", "write_png"]
