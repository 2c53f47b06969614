"""Vectorised equirectangular ray casting of a synthetic scene.

All walls and furniture are vertical prisms, so a pixel's ray meets them where its
column's horizontal ray does: the 2D intersections are computed once per column
(vectorised over walls and prisms), and each pixel only compares heights. Pixel
angles come from :mod:`psmnet_core.geometry.equirect` (CONVENTIONS section 2).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import equirect
from .appearance import Atlas
from .scene import HALF_WALL, LINTEL, Scene, _wall_frame
from .visibility import ray_segment_distances

# surface ids of the per-pixel buffer; the *_BEYOND ones are seen through an opening, outside the layout
FLOOR, CEILING, WALL, OBJECT, FLOOR_BEYOND, CEILING_BEYOND, WALL_BEYOND = 1, 2, 3, 4, 5, 6, 7


@dataclass
class Trace:
    """Per-pixel ray-casting result for one camera."""

    surface: np.ndarray  # (H, W) uint8: FLOOR / CEILING / WALL / OBJECT / *_BEYOND
    distance: np.ndarray  # (H, W) horizontal distance to the hit, metres
    floor_mask: np.ndarray  # (H, W) bool: the ray meets the floor inside the visible layout (furniture ignored)
    wall_distance: np.ndarray  # (W,) horizontal distance to the nearest full-height wall per column
    wall_index: np.ndarray  # (W,)
    obj_index: np.ndarray  # (H, W) int, -1 where no prism is hit
    obj_face: np.ndarray  # (H, W) int8: 0..3 side faces, 4 top, 5 bottom
    azimuth: np.ndarray  # (W,) room-frame azimuth of each column
    tan_eps: np.ndarray  # (H,)
    annex: np.ndarray  # (W,) int: the annex a column looks into through a gap, -1 none
    annex_distance: np.ndarray  # (W,) horizontal distance to the annex wall it meets
    annex_s: np.ndarray  # (W,) position along that annex wall, metres


def _through_gaps(scene: Scene, cam: np.ndarray, dirs: np.ndarray, d_wall: np.ndarray, w_idx: np.ndarray):
    """Per column: the annex seen through a see-through gap (-1 none), its wall's distance and
    the hit's position along it. Rays leave the room through the gap and end on the annex's far
    or side walls (it is a box, so the exit is the nearest of three planes)."""
    wdt = len(d_wall)
    idx = np.full(wdt, -1, np.int64)
    dist = np.full(wdt, np.inf)
    along = np.zeros(wdt)
    hit = cam + d_wall[:, None] * dirs  # where each column meets the room's walls
    for o, (_, k, s0, s1, _, a0, a1, depth) in enumerate(scene.annexes):
        start, e, inward = _wall_frame(scene.walls[int(k)])
        out = -inward  # away from the room
        s = (hit - start) @ e
        cols = (w_idx == int(k)) & (s >= s0) & (s <= s1)
        if not cols.any():
            continue
        u0, v0 = (cam - start) @ e, (cam - start) @ out
        du, dv = dirs[cols] @ e, np.maximum(dirs[cols] @ out, 1e-12)
        with np.errstate(divide="ignore"):
            t_far = (depth - v0) / dv
            t_side = np.where(du > 1e-12, (a1 - u0) / du, np.where(du < -1e-12, (a0 - u0) / du, np.inf))
        t = np.minimum(t_far, t_side)
        # along the annex's walls unrolled: side at a0 (0..depth), far wall, side at a1
        u, v = u0 + t * du, v0 + t * dv
        pos = np.where(t_far <= t_side, depth + (u - a0), np.where(du < 0, v, depth + (a1 - a0) + depth - v))
        idx[cols], dist[cols], along[cols] = o, t, pos
    return idx, dist, along


def column_angles(width: int):
    h = width // 2
    equirect.check_equirect_shape(width, h, "synthetic panorama")
    i = np.arange(width, dtype=np.float64)
    j = np.arange(h, dtype=np.float64)
    phi, _ = equirect.pixel_to_angles(i, np.zeros_like(i), width, h)
    _, eps = equirect.pixel_to_angles(np.zeros_like(j), j, width, h)
    return phi, eps


def trace(scene: Scene, pose: np.ndarray, width: int) -> Trace:
    """Cast every pixel ray of a camera at room-frame ``pose`` (x, y, yaw) and camera height of the scene."""
    phi, eps = column_angles(width)
    cam = np.asarray(pose[:2], dtype=np.float64)
    az = phi + float(pose[2])
    dirs = np.stack([np.cos(az), np.sin(az)], -1)  # (W, 2)
    hc, ceil = scene.camera_height, scene.ceiling_height
    d_wall, w_idx = ray_segment_distances(cam, az, scene.walls)
    if not np.all(np.isfinite(d_wall)):
        raise ValueError(f"camera at {cam.tolist()} is outside the room: some rays meet no wall")
    tan = np.tan(eps)  # (H,), never 0 at pixel centres
    d_plane = np.where(tan < 0, -hc / tan, (ceil - hc) / tan)
    is_wall = d_plane[:, None] >= d_wall[None, :]
    plane_id = np.where(tan < 0, FLOOR, CEILING).astype(np.uint8)
    surface = np.where(is_wall, np.uint8(WALL), plane_id[:, None])
    dist = np.minimum(d_plane[:, None], d_wall[None, :])
    floor_mask = (tan < 0)[:, None] & ~is_wall
    annex, d_annex, annex_s = _through_gaps(scene, cam, dirs, d_wall, w_idx)
    if (annex >= 0).any():
        top = np.where(annex >= 0, scene.annexes[np.maximum(annex, 0), 4], 0.0)
        z_at_wall = hc + d_wall[None, :] * tan[:, None]  # where the ray crosses the wall line
        through = is_wall & (annex >= 0)[None, :] & (z_at_wall <= top[None, :])
        beyond_plane = through & (d_plane[:, None] < d_annex[None, :])
        surface = np.where(beyond_plane, np.where(tan < 0, FLOOR_BEYOND, CEILING_BEYOND)[:, None].astype(np.uint8),
                           np.where(through, np.uint8(WALL_BEYOND), surface))
        dist = np.where(beyond_plane, d_plane[:, None], np.where(through, d_annex[None, :], dist))

    hgt, wdt = surface.shape
    obj_index = np.full((hgt, wdt), -1, np.int32)
    obj_face = np.zeros((hgt, wdt), np.int8)
    pr = scene.prisms
    if len(pr):
        q = pr.polys  # (P, 4, 2) CCW
        e = np.roll(q, -1, axis=1) - q
        nout = np.stack([e[..., 1], -e[..., 0]], -1)  # outward normals
        num = ((q - cam) * nout).sum(-1)  # (P, 4)
        den = np.einsum("wc,pkc->wpk", dirs, nout)  # (W, P, 4)
        enter, leave = den < -1e-12, den > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num[None] / den
        t_in_all = np.where(enter, t, -np.inf)
        face = np.argmax(t_in_all, axis=2)
        t_in = np.take_along_axis(t_in_all, face[..., None], 2)[..., 0]
        t_out = np.where(leave, t, np.inf).min(axis=2)
        miss = (~enter & ~leave & (num[None] < 0)).any(axis=2)
        valid = (t_in <= t_out) & (t_out > 0) & ~miss & (t_in < d_wall[:, None])
        t_in = np.maximum(t_in, 0.0)
        kmax = int(valid.sum(1).max())
        if kmax:
            order = np.argsort(~valid, axis=1, kind="stable")[:, :kmax]  # (W, K) hit prisms first
            best = dist.copy()
            for k in range(kmax):
                pid = order[:, k]
                col_ok = valid[np.arange(wdt), pid]
                tin = t_in[np.arange(wdt), pid]
                tout = t_out[np.arange(wdt), pid]
                z0 = pr.z0[pid] - hc
                z1 = pr.z1[pid] - hc
                with np.errstate(divide="ignore", invalid="ignore"):
                    da = z0[None, :] / tan[:, None]
                    db = z1[None, :] / tan[:, None]
                dlo, dhi = np.minimum(da, db), np.maximum(da, db)
                hit = np.maximum(tin[None, :], dlo)
                ok = col_ok[None, :] & (hit <= np.minimum(tout[None, :], dhi)) & (hit < best)
                if not ok.any():
                    continue
                best = np.where(ok, hit, best)
                obj_index = np.where(ok, pid[None, :], obj_index)
                side = tin[None, :] >= dlo
                fid = np.where(side, face[np.arange(wdt), pid][None, :], np.where(tan < 0, 4, 5)[:, None])
                obj_face = np.where(ok, fid.astype(np.int8), obj_face)
            hit_obj = obj_index >= 0
            surface = np.where(hit_obj, np.uint8(OBJECT), surface)
            dist = np.where(hit_obj, best, dist)
    return Trace(surface.astype(np.uint8), dist, floor_mask, d_wall, w_idx, obj_index, obj_face, az, tan,
                 annex, d_annex, annex_s)


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray, border: int = cv2.BORDER_REPLICATE) -> np.ndarray:
    """Bilinear lookups of ``img`` at fractional (column, row) positions (N,) -> (N, C)."""
    n = len(mx)
    ch = img.shape[2] if img.ndim == 3 else 1
    if n == 0:
        return np.zeros((0, ch), np.float32)
    # OpenCV wants map sides below 32767: lay the N lookups out as rows of 1024
    cols = 1024
    rows = -(-n // cols)
    fx = np.zeros(rows * cols, np.float32)
    fy = np.zeros(rows * cols, np.float32)
    fx[:n], fy[:n] = mx, my
    out = cv2.remap(img, fx.reshape(rows, cols), fy.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, ch)[:n]


def _sample_mip(levels: list, mx: np.ndarray, my: np.ndarray, footprint_texels: np.ndarray) -> np.ndarray:
    """Trilinear lookup: blend the two pyramid levels that bracket each pixel's footprint (in level-0 texels)."""
    lvl = np.clip(np.log2(np.maximum(footprint_texels, 1e-6)), 0, len(levels) - 1 - 1e-6)
    l0 = np.floor(lvl).astype(np.int64)
    frac = (lvl - l0).astype(np.float32)[:, None]
    out = np.empty((len(mx), levels[0].shape[2]), np.float32)
    for k in np.unique(l0):
        sel = l0 == k
        a = _remap(levels[k], (mx[sel] + 0.5) / 2 ** k - 0.5, (my[sel] + 0.5) / 2 ** k - 0.5)
        if k + 1 < len(levels):
            b = _remap(levels[k + 1], (mx[sel] + 0.5) / 2 ** (k + 1) - 0.5, (my[sel] + 0.5) / 2 ** (k + 1) - 0.5)
            out[sel] = a + (b - a) * frac[sel]
        else:
            out[sel] = a
    return out


def render_linear(scene: Scene, atlas: Atlas, pose: np.ndarray, width: int, key_dir: np.ndarray):
    """Trace and shade one camera: (linear radiance (H, W, 3) float32, trace)."""
    tr = trace(scene, pose, width)
    hgt, wdt = tr.surface.shape
    out = np.zeros((hgt, wdt, 3), np.float32)
    t = atlas.texel
    x0, y0 = atlas.origin
    hc, ceil = scene.camera_height, scene.ceiling_height
    cx, cy = float(pose[0]), float(pose[1])
    cos_az, sin_az = np.cos(tr.azimuth), np.sin(tr.azimuth)
    surf = tr.surface.ravel()
    dist = tr.distance.ravel()
    flat_out = out.reshape(-1, 3)
    alpha = np.pi / hgt  # angular size of a pixel
    for sids, levels, dz in (((FLOOR, FLOOR_BEYOND), atlas.mips("floor"), hc),
                             ((CEILING, CEILING_BEYOND), atlas.mips("ceiling"), ceil - hc)):
        flat = np.flatnonzero(np.isin(surf, sids))
        ii = flat % wdt
        d = dist[flat]
        px, py = cx + d * cos_az[ii], cy + d * sin_az[ii]
        # footprint on a horizontal plane: radial R^2 a / dz, tangential d a (geometric mean)
        r2 = d * d + dz * dz
        fp = alpha * np.sqrt(r2 / dz * np.maximum(d, 1e-3)) / t
        flat_out[flat] = _sample_mip(levels, (px - x0) / t - 0.5, (py - y0) / t - 0.5, fp)
    flat = np.flatnonzero(surf == WALL)
    if len(flat):
        # walls are vertical: position along the wall and incidence depend on the column only
        k = tr.wall_index
        w = scene.walls[k]
        dcol = tr.wall_distance
        pxc, pyc = cx + dcol * cos_az, cy + dcol * sin_az
        seg = w[:, 2:] - w[:, :2]
        ln = np.linalg.norm(seg, axis=1)
        s_col = ((pxc - w[:, 0]) * seg[:, 0] + (pyc - w[:, 1]) * seg[:, 1]) / ln + atlas.wall_offset[k]
        cos_inc = np.maximum(np.abs((cos_az * seg[:, 1] - sin_az * seg[:, 0]) / ln), 0.05)
        ii, jj = flat % wdt, flat // wdt
        d = dcol[ii]
        zrel = d * tr.tan_eps[jj]
        rng_ = np.sqrt(d * d + zrel * zrel)
        fp = alpha * rng_ / np.sqrt(cos_inc[ii] * np.maximum(d / rng_, 0.05)) / t
        flat_out[flat] = _sample_mip(atlas.mips("walls"), s_col[ii] / t - 0.5, (ceil - hc - zrel) / t - 0.5, fp)
    flat = np.flatnonzero(surf == WALL_BEYOND)
    if len(flat):
        ii, jj = flat % wdt, flat // wdt
        o = tr.annex[ii]
        z = hc + tr.annex_distance[ii] * tr.tan_eps[jj]
        col = atlas.annex_walls[o] * (1 - 0.3 * np.exp(-z / 0.25))[:, None] * (1 - 0.25 * np.exp(-(ceil - z) / 0.3))[:, None]
        col = np.where((z < atlas.baseboard_height)[:, None], atlas.annex_baseboard[o], col)
        f = atlas.annex_features[o]  # along0, along1, z0, z1, r, g, b (a door or window on the far side)
        s_ = tr.annex_s[ii]
        inside = (s_ >= f[:, 0]) & (s_ <= f[:, 1]) & (z >= f[:, 2]) & (z <= f[:, 3])
        flat_out[flat] = np.where(inside[:, None], f[:, 4:7], col).astype(np.float32)
    flat = np.flatnonzero(surf == OBJECT)
    if len(flat):
        pr = scene.prisms
        ii, jj = flat % wdt, flat // wdt
        d = dist[flat]
        pid = tr.obj_index.ravel()[flat]
        fid = tr.obj_face.ravel()[flat].astype(np.int64)
        px, py = cx + d * cos_az[ii], cy + d * sin_az[ii]
        z = hc + d * tr.tan_eps[jj]
        side = fid < 4
        fs = np.where(side, fid, 0)
        q0 = pr.polys[pid, fs]
        q1 = pr.polys[pid, (fs + 1) % 4]
        e = q1 - q0
        ln = np.maximum(np.linalg.norm(e, axis=1), 1e-9)
        along = ((px - q0[:, 0]) * e[:, 0] + (py - q0[:, 1]) * e[:, 1]) / ln
        u = np.where(side, along, px)
        v = np.where(side, z, py)
        nrm = np.stack([e[:, 1], -e[:, 0]], -1) / ln[:, None]
        face_shade = np.where(side, 0.72 + 0.28 * np.clip(nrm @ key_dir, -1, 1),
                              np.where(fid == 4, 1.08, 0.5))
        color = pr.color[pid].astype(np.float32)
        wall_like = (pr.kind[pid] == LINTEL) | (pr.kind[pid] == HALF_WALL)
        color = np.where(wall_like[:, None], atlas.wall_color[None, :], color)
        mod = np.ones(len(flat), np.float32)
        for m, tex in atlas.objects.items():
            sel = pr.material[pid] == m
            if sel.any():
                mod[sel] = _remap(tex, u[sel] / t, v[sel] / t, cv2.BORDER_WRAP)[:, 0]
        # cabinet fronts: door seams every ~0.5 m and a drawer line under the top
        tall = (pr.z1[pid] - pr.z0[pid] > 0.5) & (pr.material[pid] != 1) & (pr.kind[pid] == 0) & side
        seam = (np.mod(along, 0.5) < 0.012) | ((pr.z1[pid] - z) < 0.2) & ((pr.z1[pid] - z) > 0.185)
        mod = np.where(tall & seam, mod * 0.7, mod)
        light = _remap(atlas.light_map, (px - x0) / t - 0.5, (py - y0) / t - 0.5)
        ao = 0.6 + 0.4 * np.clip(z / 0.25, 0, 1)
        ao = np.where(wall_like, 1.0, ao)
        flat_out[flat] = color * light * (mod * face_shade * ao)[:, None]
    return out, tr
