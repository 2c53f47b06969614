"""The look of a scene: radiance atlases (reflectance x baked diffuse light + emission) in metric texture space.

Lighting is view-independent (diffuse): ceiling fixtures and windows as light
sources with inverse-square falloff and cosine terms, ambient light, darkening
near corners, contact shadows under furniture and sun patches on the floor. Baking it
into the atlases keeps rendering a pure lookup and makes the two panoramas of a
pair photometrically consistent, as real diffuse rooms are.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Tuple

import cv2
import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union

from . import textures as tx
from .scene import DOOR, DOORWAY, OUTLET, PICTURE, SWITCH, TV, WINDOW, Scene


@dataclass
class Atlas:
    """Radiance images and how metric coordinates map onto them."""

    texel: float
    floor: np.ndarray  # (Hf, Wf, 3): row <-> y, column <-> x
    ceiling: np.ndarray
    origin: Tuple[float, float]  # (x0, y0) of the floor/ceiling atlas corner
    walls: np.ndarray  # (Hz, Wsum, 3): row <-> height from the ceiling down, column <-> s + offset
    wall_offset: np.ndarray  # (S,) column offset of each wall, metres
    light_map: np.ndarray  # (Hf, Wf, 3) irradiance at floor level (for shading furniture)
    objects: Dict[int, np.ndarray]  # material -> tiling modulation texture
    object_tile_m: float
    wall_color: np.ndarray
    # the spaces seen through openings (one row per scene annex): wall and baseboard radiance,
    # and one door or window on their walls (along0, along1, z0, z1, r, g, b; along0 > along1: none)
    annex_walls: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    annex_baseboard: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    annex_features: np.ndarray = field(default_factory=lambda: np.zeros((0, 7), np.float32))
    baseboard_height: float = 0.1

    def mips(self, name: str) -> list:
        """Pyramid of the floor, ceiling or walls image (built once)."""
        cache = self.__dict__.setdefault("_mips", {})
        if name not in cache:
            cache[name] = tx.mip_levels(getattr(self, name))
        return cache[name]


def _wall_frames(scene: Scene):
    w = scene.walls
    a, b = w[:, :2], w[:, 2:]
    lens = np.linalg.norm(b - a, axis=1)
    e = (b - a) / lens[:, None]
    n = np.stack([-e[:, 1], e[:, 0]], -1)  # inward for boundary edges of a CCW polygon
    return a, e, n, lens


def _light_sources(scene: Scene, rng: np.random.Generator, window_radiance: float):
    """Lights (x, y, z, power, kind: 0 ceiling fixture / 1 window, normal x, normal y, size^2)."""
    lights = []
    a, e, n, lens = _wall_frames(scene)
    for lx, ly in scene.lights:
        lights.append((lx, ly, scene.ceiling_height - 0.05, rng.uniform(0.6, 1.4), 0, 0.0, 0.0, 0.35 ** 2))
    for k, s0, s1, z0, z1, kind in scene.decor:
        if kind != WINDOW:
            continue
        k = int(k)
        c = a[k] + e[k] * (s0 + s1) / 2 + n[k] * 0.05
        area = (s1 - s0) * (z1 - z0)
        lights.append((c[0], c[1], (z0 + z1) / 2, window_radiance * area, 1, n[k, 0], n[k, 1], 0.5 * area))
    return np.asarray(lights, dtype=np.float64).reshape(-1, 8)


def _irradiance(points: np.ndarray, normals: np.ndarray, lights: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Diffuse RGB irradiance (N, 3) at 3D points (N, 3) with normals (N, 3) from the point lights (no shadows).

    ``colors`` (2, 3): the tint of ceiling fixtures (warm) and of windows (daylight).
    """
    e = np.zeros((len(points), 3))
    for lx, ly, lz, power, kind, nx, ny, size2 in lights:
        v = np.array([lx, ly, lz]) - points
        r2 = (v * v).sum(-1)
        r = np.sqrt(np.maximum(r2, 1e-6))
        # lamps and windows have a size: soften the inverse square near them (no hot spots)
        r2 = r2 + size2
        cos_r = np.clip((v * normals).sum(-1) / r, 0, 1)
        if kind == 0:  # ceiling fixture: mostly downward, a little sideways and upward spill
            cos_e = np.clip((lz - points[:, 2]) / r, 0, 1) * 0.85 + 0.15
        else:
            cos_e = np.clip(-(v[:, 0] * nx + v[:, 1] * ny) / r, 0, 1)
        e += (power * cos_r * cos_e / r2)[:, None] * colors[int(kind)][None, :]
    return e


def _paint_rect(img: np.ndarray, c0: float, c1: float, r0: float, r1: float, value) -> None:
    h, w = img.shape[:2]
    i0, i1 = int(np.clip(round(c0), 0, w)), int(np.clip(round(c1), 0, w))
    j0, j1 = int(np.clip(round(r0), 0, h)), int(np.clip(round(r1), 0, h))
    if i1 > i0 and j1 > j0:
        if np.ndim(value) > 1 and value.shape[:2] != (j1 - j0, i1 - i0):
            value = cv2.resize(np.ascontiguousarray(value, dtype=np.float32), (i1 - i0, j1 - j0),
                               interpolation=cv2.INTER_LINEAR).reshape(j1 - j0, i1 - i0, -1)
        img[j0:j1, i0:i1] = value


def _window_view(rng, hpx: int, wpx: int, radiance: float, cell_px: float) -> np.ndarray:
    """Bright outdoor view, mostly blown out: sky above, soft darker foliage or houses low in the frame."""
    y = np.linspace(0, 1, hpx, dtype=np.float32)[:, None, None]
    sky = np.array([0.92, 0.96, 1.0], np.float32) * (1.0 - 0.25 * y) + 0.1
    img = np.broadcast_to(sky, (hpx, wpx, 3)).copy() * radiance
    if hpx > 3 and wpx > 3 and rng.random() < 0.8:
        fol = tx.fbm(rng, (hpx, wpx), max(cell_px, 1.5), 4)
        level = rng.uniform(0.25, 0.8)  # how high the outdoor clutter reaches
        m = np.clip((fol - (1.0 - y[..., 0]) / level * 0.6) * 4.0, 0, 1)[..., None]
        tint = np.array([0.55, 0.62, 0.45], np.float32) if rng.random() < 0.7 else np.array([0.6, 0.58, 0.55], np.float32)
        dark = tint * radiance * rng.uniform(0.2, 0.5)
        img = img * (1 - m) + dark * m
    return img


def _decorate_walls(rng, scene: Scene, walls: np.ndarray, offs_px: np.ndarray, texel: float, wall_color,
                    window_radiance: float, emissive: np.ndarray) -> None:
    """Paint doors, windows, pictures and outlets into the wall atlas; window views are marked ``emissive``."""
    hc = scene.ceiling_height
    trim_wood = rng.random() < 0.55
    trim = (np.array([0.62, 0.38, 0.18], np.float32) * rng.uniform(0.8, 1.15)) if trim_wood else \
        np.array([0.93, 0.93, 0.91], np.float32)
    door_slab = trim * 0.95 if rng.random() < 0.7 else np.array([0.92, 0.92, 0.9], np.float32)

    def zrow(z):  # metres above floor -> atlas row
        return (hc - z) / texel

    for k, s0, s1, z0, z1, kind in scene.decor:
        k = int(k)
        c0, c1 = offs_px[k] + s0 / texel, offs_px[k] + s1 / texel
        r0, r1 = zrow(z1), zrow(z0)
        if kind in (DOOR, DOORWAY):
            f = 0.07 / texel
            _paint_rect(walls, c0 - f, c1 + f, r0 - f, r1, trim)
            if kind == DOOR:
                _paint_rect(walls, c0, c1, r0, r1, door_slab)
                for pr0, pr1 in ((0.12, 0.45), (0.55, 0.9)):  # recessed panels
                    zt, zb = z0 + (z1 - z0) * pr1, z0 + (z1 - z0) * pr0
                    _paint_rect(walls, c0 + 0.1 / texel, c1 - 0.1 / texel, zrow(zt), zrow(zb), door_slab * 0.88)
                if s1 - s0 > 1.1:  # double or closet doors: two leaves, sometimes mirrored sliders
                    cm = (c0 + c1) / 2
                    if rng.random() < 0.3:
                        mirror = (wall_color * 0.55 + 0.15).astype(np.float32)
                        _paint_rect(walls, c0 + 0.02 / texel, c1 - 0.02 / texel, r0 + 0.02 / texel, r1, mirror)
                    _paint_rect(walls, cm - 0.01 / texel, cm + 0.01 / texel, r0, r1, door_slab * 0.6)
                kx = c1 - 0.08 / texel if rng.random() < 0.5 else c0 + 0.06 / texel
                _paint_rect(walls, kx, kx + 0.03 / texel, zrow(0.98), zrow(0.93), np.array([0.25, 0.22, 0.18]))
            # an open doorway is a gap: the renderer shows the space behind it (render._through_gaps)
        elif kind == WINDOW:
            f = 0.06 / texel
            _paint_rect(walls, c0 - f, c1 + f, r0 - f, r1 + f, trim)
            hpx, wpx = max(int(round(r1 - r0)), 1), max(int(round(c1 - c0)), 1)
            view = _window_view(rng, hpx, wpx, window_radiance, rng.uniform(0.15, 0.4) / texel)
            if rng.random() < 0.45:  # blinds
                rows = np.arange(hpx)[:, None] * texel
                period = rng.uniform(0.04, 0.07)
                slat = (np.mod(rows, period) < period * 0.75)[..., None]
                closed = rng.uniform(0.0, 0.7)
                view = np.where(slat & (np.arange(hpx)[:, None, None] < closed * hpx), trim * 1.2, view)
            _paint_rect(walls, c0, c1, r0, r1, view)
            _paint_rect(emissive, c0, c1, r0, r1, True)
            n_mull = int(rng.integers(0, 3))
            for m in range(1, n_mull + 1):
                cm = c0 + (c1 - c0) * m / (n_mull + 1)
                _paint_rect(walls, cm - 0.02 / texel, cm + 0.02 / texel, r0, r1, trim)
                _paint_rect(emissive, cm - 0.02 / texel, cm + 0.02 / texel, r0, r1, False)
            if z0 > 0.2:
                _paint_rect(walls, c0 - 2 * f, c1 + 2 * f, r1, r1 + 0.04 / texel, trim * 1.05)
            if rng.random() < 0.3:  # curtains either side, with soft vertical folds
                cw = rng.uniform(0.2, 0.4) / texel
                top = r0 - 0.12 / texel
                bottom = zrow(0.02) if rng.random() < 0.5 else r1 + 0.1 / texel
                fabric = np.clip(rng.uniform(0.3, 0.9) * np.array([1.0, rng.uniform(0.85, 1.0), rng.uniform(0.7, 1.0)]),
                                 0, 1).astype(np.float32)
                wpx = max(int(round(cw)), 1)
                folds = (0.8 + 0.2 * np.sin(np.arange(wpx) * texel * 2 * math.pi / rng.uniform(0.06, 0.12)))
                strip = np.broadcast_to((fabric[None, :] * folds[:, None].astype(np.float32))[None],
                                        (max(int(round(bottom - top)), 1), wpx, 3))
                _paint_rect(walls, c0 - f - cw * 0.6, c0 - f + cw * 0.4, top, bottom, strip)
                _paint_rect(walls, c1 + f - cw * 0.4, c1 + f + cw * 0.6, top, bottom, strip)
        elif kind in (PICTURE, TV):
            if kind == TV:
                _paint_rect(walls, c0, c1, r0, r1, np.array([0.03, 0.03, 0.035], np.float32))
            else:
                fcol = np.array([0.1, 0.08, 0.06], np.float32) if rng.random() < 0.5 else trim
                _paint_rect(walls, c0, c1, r0, r1, fcol)
                hpx, wpx = max(int(round(r1 - r0)) - 4, 1), max(int(round(c1 - c0)) - 4, 1)
                art = tx.value_noise(rng, (hpx, wpx), (max(hpx / 3, 1), max(wpx / 3, 1)))[..., None]
                col_a, col_b = rng.uniform(0.1, 0.9, 3), rng.uniform(0.1, 0.9, 3)
                img = (col_a * art + col_b * (1 - art)).astype(np.float32)
                m = 0.04 / texel
                _paint_rect(walls, c0 + m, c1 - m, r0 + m, r1 - m, img)
        elif kind in (OUTLET, SWITCH):
            _paint_rect(walls, c0, c1, r0, r1, (wall_color * 0.97 + 0.03).astype(np.float32))


@dataclass(frozen=True)
class _AtlasGrid:
    """The floor and ceiling atlases' grid: ``texel`` metres per texel, corner (x0, y0), ny rows by nx columns."""

    texel: float
    x0: float
    y0: float
    nx: int
    ny: int

    def texel_of(self, x: float, y: float) -> Tuple[int, int]:
        """(column, row) of the texel at (x, y), metres."""
        return int(round((x - self.x0) / self.texel)), int(round((y - self.y0) / self.texel))


@dataclass
class _WallAtlas:
    """The wall atlas (every wall side by side; row = height from the ceiling down) and what was chosen for it."""

    image: np.ndarray  # (hz, wsum, 3) reflectance, then radiance
    offsets: np.ndarray  # (S,) start of each wall along the atlas, metres
    hz: int
    wsum: int
    color: np.ndarray  # the paint
    baseboard_height: float
    baseboard_color: np.ndarray
    window_radiance: float
    emissive: np.ndarray  # (hz, wsum) bool: window views, which keep their own brightness


@dataclass(frozen=True)
class _Lighting:
    """The light of the room: point sources, their tints (fixtures, windows) and the ambient level."""

    sources: np.ndarray  # (L, 8), see _light_sources
    colors: np.ndarray  # (2, 3)
    ambient: float
    ambient_rgb: np.ndarray  # (3,) float32


def build_atlas(scene: Scene, rng: np.random.Generator, texel: float, sun_prob: float = 0.35) -> Atlas:
    """Materials, decoration and baked light of ``scene`` at ``texel`` metres per texel.

    The steps draw from ``rng`` in a fixed order (the annexes from a stream of their own), so a seed
    keeps its atlas.
    """
    arng = rng.spawn(1)[0]  # the annexes' looks: their own stream, so rooms without one look as before
    quads = scene.annex_quads()
    grid = _atlas_grid(scene, quads, texel)
    texel = grid.texel
    floor, masks = _floor_reflectance(scene, rng, arng, quads, grid)
    ceiling = tx.ceiling_surface(rng, (grid.ny, grid.nx), texel)
    frames = _wall_frames(scene)
    wall = _wall_reflectance(scene, rng, frames[3], texel)
    _add_rug(scene, rng, floor, grid)

    light = _lighting(scene, rng, wall.window_radiance)
    floor, ceiling, floor_light, e_floor = _bake_floor_and_ceiling(scene, light, floor, ceiling, grid)
    if rng.random() < sun_prob:
        floor = _sun_patch(scene, rng, arng, frames, light, floor, floor_light, grid)
    annex = _annex_looks(arng, quads, masks, floor, ceiling,
                         tx.wall_paint_color(arng) if arng.random() < 0.5 else wall.color, wall.baseboard_color,
                         (light.ambient_rgb + e_floor).reshape(-1, 3).mean(0), wall.window_radiance)
    _ceiling_fixtures(scene, rng, ceiling, grid)
    _air_vents(scene, rng, ceiling, floor, grid)
    walls = _bake_walls(scene, light, wall, frames, texel)
    tile_m = 1.0
    size_px = max(8, int(round(tile_m / texel)))
    objects = {m: tx.object_material(rng, m, size_px, texel) for m in range(4)}
    return Atlas(texel, floor.astype(np.float32), ceiling.astype(np.float32), (grid.x0, grid.y0), walls.astype(np.float32),
                 wall.offsets, floor_light, objects, tile_m, wall.color, *annex, baseboard_height=float(wall.baseboard_height))


def _atlas_grid(scene: Scene, quads: np.ndarray, texel: float) -> _AtlasGrid:
    """The floor and ceiling atlases' grid: the room and its annexes with a margin, at ``texel`` or coarser
    where the wall atlas would outgrow OpenCV's image sides (< 32767)."""
    poly = scene.polygon
    perimeter = float(np.linalg.norm(scene.walls[:, 2:] - scene.walls[:, :2], axis=1).sum())
    texel = max(texel, (perimeter + 4 * texel * len(scene.walls)) / 30000.0, 17.0 / 30000.0)
    minx, miny, maxx, maxy = poly.bounds
    if len(quads):  # the floor and ceiling atlases reach into the annexes
        minx, miny = min(minx, quads[..., 0].min()), min(miny, quads[..., 1].min())
        maxx, maxy = max(maxx, quads[..., 0].max()), max(maxy, quads[..., 1].max())
    pad = 2 * texel
    x0, y0 = minx - pad, miny - pad
    nx = int(math.ceil((maxx - minx + 2 * pad) / texel))
    ny = int(math.ceil((maxy - miny + 2 * pad) / texel))
    return _AtlasGrid(texel, x0, y0, nx, ny)


def _floor_reflectance(scene: Scene, rng: np.random.Generator, arng: np.random.Generator, quads: np.ndarray,
                       grid: _AtlasGrid) -> Tuple[np.ndarray, list]:
    """The floor's material, a second one beyond a partition now and then, and the annexes' floors.
    Returns the floor atlas and the annex masks (:func:`_annex_masks`)."""
    poly = scene.polygon
    texel, x0, y0, nx, ny = grid.texel, grid.x0, grid.y0, grid.nx, grid.ny
    floor_name, floor = tx.floor_material(rng, (ny, nx), texel)
    # a second floor beyond a partition line or across the room (carpet meets planks or tiles)
    parts = scene.footprint.partitions
    if (len(parts) and rng.random() < 0.5) or rng.random() < 0.12:
        if len(parts):
            p0, p1 = parts[0, :2], parts[0, 2:]
        else:
            c = np.asarray(poly.centroid.coords[0]) + rng.uniform(-1, 1, 2)
            p0 = c
            p1 = c + (np.array([1.0, 0.0]) if rng.random() < 0.5 else np.array([0.0, 1.0]))
        _, other = tx.floor_material(rng, (ny, nx), texel)
        gx = x0 + (np.arange(nx, dtype=np.float32) + 0.5) * texel
        gy = y0 + (np.arange(ny, dtype=np.float32) + 0.5) * texel
        d = p1 - p0
        side = (gx[None, :] - p0[0]) * d[1] - (gy[:, None] - p0[1]) * d[0] > 0
        floor = np.where(side[..., None], other, floor)
    masks = _annex_masks(quads, (x0, y0), texel, (ny, nx))
    for inside, _ in masks:
        if arng.random() < 0.5 and inside.any():  # another floor past the threshold (a hall's tiles, the next room's carpet)
            rows, cols = np.flatnonzero(inside.any(1)), np.flatnonzero(inside.any(0))
            r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            other = tx.floor_material(arng, (r1 - r0, c1 - c0), texel)[1]
            floor[r0:r1, c0:c1] = np.where(inside[r0:r1, c0:c1, None], other, floor[r0:r1, c0:c1])
    return floor, masks


def _wall_reflectance(scene: Scene, rng: np.random.Generator, lens: np.ndarray, texel: float) -> _WallAtlas:
    """The wall atlas: paint or wallpaper, an accent wall now and then, baseboards, then the doors,
    windows, pictures and outlets (:func:`_decorate_walls`)."""
    hc = scene.ceiling_height
    gap = 4 * texel
    offsets = np.concatenate([[0.0], np.cumsum(lens + gap)[:-1]])
    wsum = int(math.ceil((offsets[-1] + lens[-1] + gap) / texel))
    hz = int(math.ceil(hc / texel)) + 1
    wall_color = tx.wall_paint_color(rng)
    walls = tx.wall_surface(rng, (hz, wsum), texel, wall_color, wallpaper=rng.random() < 0.07)
    offs_px = offsets / texel
    if rng.random() < 0.2:  # one accent wall
        k = int(rng.integers(len(lens)))
        acc = tx.wall_surface(rng, (hz, int(lens[k] / texel) + 1), texel, tx.wall_paint_color(rng) * rng.uniform(0.6, 1.0),
                              wallpaper=rng.random() < 0.4)
        _paint_rect(walls, offs_px[k], offs_px[k] + acc.shape[1], 0, hz, acc)
    # baseboards
    bb_h = rng.uniform(0.06, 0.15)
    bb_col = np.array([0.6, 0.37, 0.18], np.float32) * rng.uniform(0.8, 1.2) if rng.random() < 0.5 else \
        np.array([0.92, 0.92, 0.9], np.float32)
    walls[int((hc - bb_h) / texel):] = bb_col
    walls[int((hc - bb_h) / texel)] *= 0.85  # its top edge catches a shadow line
    window_radiance = rng.uniform(3.0, 8.0)
    walls = np.minimum(walls, 0.97)  # reflectance: paint never reflects more than it receives
    emissive = np.zeros(walls.shape[:2], bool)
    _decorate_walls(rng, scene, walls, offs_px, texel, wall_color, window_radiance, emissive)
    return _WallAtlas(walls, offsets, hz, wsum, wall_color, bb_h, bb_col, window_radiance, emissive)


def _add_rug(scene: Scene, rng: np.random.Generator, floor: np.ndarray, grid: _AtlasGrid) -> None:
    """A rug on the floor now and then (painted into ``floor``)."""
    if rng.random() < 0.3:
        texel = grid.texel
        cx, cy = scene.polygon.representative_point().coords[0]
        rw, rh = rng.uniform(1.2, 3.0), rng.uniform(0.8, 2.2)
        i0, j0 = int((cx - rw / 2 - grid.x0) / texel), int((cy - rh / 2 - grid.y0) / texel)
        tint = (rng.uniform(0.5, 1.2) * np.array([1.0, rng.uniform(0.85, 1.0), rng.uniform(0.7, 1.0)])).astype(np.float32)
        rug = tx.carpet(rng, (int(rh / texel), int(rw / texel)), texel) * tint
        _paint_rect(floor, i0, i0 + rug.shape[1], j0, j0 + rug.shape[0], rug.clip(0, 1))


def _lighting(scene: Scene, rng: np.random.Generator, window_radiance: float) -> _Lighting:
    """Light sources, ambient level and colour temperatures: warm lamps, daylight from the windows,
    ambient in between."""
    lights = _light_sources(scene, rng, window_radiance * 0.25)
    ambient = rng.uniform(0.25, 0.6)
    warm, cool = rng.uniform(0.0, 0.25), rng.uniform(0.0, 0.12)
    colors = np.array([[1 + warm, 1.0, 1 - 1.6 * warm], [1 - cool, 1.0, 1 + cool]])
    colors /= colors.mean(1, keepdims=True)
    n_win = int((lights[:, 4] == 1).sum())
    amb = ambient * (colors[0] * 0.5 + colors[1] * 0.5 if n_win else colors[0]).astype(np.float32)
    return _Lighting(lights, colors, ambient, amb)


def _bake_floor_and_ceiling(scene: Scene, light: _Lighting, floor: np.ndarray, ceiling: np.ndarray,
                            grid: _AtlasGrid) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Floor and ceiling radiance: reflectance x (ambient + the sources' irradiance) x darkening near walls
    and under furniture, on a coarse grid resized to the atlas. Returns (floor, ceiling, the floor's
    light at atlas resolution, the coarse floor irradiance)."""
    texel, x0, y0, nx, ny = grid.texel, grid.x0, grid.y0, grid.nx, grid.ny
    hc = scene.ceiling_height
    lights, colors, amb = light.sources, light.colors, light.ambient_rgb
    cs = _light_cell(texel)  # coarse lighting grid
    cnx, cny = max(2, int(math.ceil(nx * texel / cs))), max(2, int(math.ceil(ny * texel / cs)))
    gx = x0 + (np.arange(cnx) + 0.5) * (nx * texel / cnx)
    gy = y0 + (np.arange(cny) + 0.5) * (ny * texel / cny)
    GX, GY = np.meshgrid(gx, gy)
    pts = np.stack([GX.ravel(), GY.ravel(), np.zeros(GX.size)], -1)
    e_floor = _irradiance(pts, np.tile([0, 0, 1.0], (len(pts), 1)), lights, colors).reshape(cny, cnx, 3)
    pts[:, 2] = hc
    e_ceil = _irradiance(pts, np.tile([0, 0, -1.0], (len(pts), 1)), lights, colors).reshape(cny, cnx, 3)
    ao_floor, ao_ceil = _occlusion(scene, x0, y0, (cny, cnx), 1.0 / (nx * texel / cnx))
    light_floor = (amb + e_floor).astype(np.float32)
    lf_full = cv2.resize(light_floor, (nx, ny), interpolation=cv2.INTER_LINEAR)
    floor = floor * cv2.resize((light_floor * ao_floor[..., None]).astype(np.float32), (nx, ny),
                               interpolation=cv2.INTER_LINEAR)
    ceiling = ceiling * cv2.resize(((amb * 1.25 + 0.8 * e_ceil) * ao_ceil[..., None]).astype(np.float32), (nx, ny),
                                   interpolation=cv2.INTER_LINEAR)
    return floor, ceiling, lf_full, e_floor


def _light_cell(texel: float) -> float:
    """Side (m) of the coarse grid the light is baked on."""
    return max(texel, 0.06)


def _occlusion(scene: Scene, x0: float, y0: float, shape: Tuple[int, int], scale: float) -> Tuple[np.ndarray, np.ndarray]:
    """Darkening near walls (floor and ceiling) and contact shadows under furniture, on the coarse grid
    ``shape`` whose cells are 1 / ``scale`` metres from (x0, y0)."""
    cny, cnx = shape
    wall_img = np.full((cny, cnx), 255, np.uint8)
    for s in scene.solid_segments():  # not across the gaps of openings
        p0 = (int(round((s[0] - x0) * scale)), int(round((s[1] - y0) * scale)))
        p1 = (int(round((s[2] - x0) * scale)), int(round((s[3] - y0) * scale)))
        cv2.line(wall_img, p0, p1, 0, 1)
    d_wall = cv2.distanceTransform(wall_img, cv2.DIST_L2, 3) / scale
    furn = np.full((cny, cnx), 255, np.uint8)
    under = np.zeros((cny, cnx), np.float32)
    for q, z0, z1 in zip(scene.prisms.polys, scene.prisms.z0, scene.prisms.z1):
        pq = np.round((q - [x0, y0]) * scale).astype(np.int32)
        if z0 < 0.05:
            cv2.fillPoly(furn, [pq], 0)
        elif z0 < 1.0:
            cv2.fillPoly(under, [pq], 1.0)
    d_furn = cv2.distanceTransform(furn, cv2.DIST_L2, 3) / scale
    under = cv2.GaussianBlur(under, (0, 0), max(0.15 * scale, 0.5))
    ao_floor = (1 - 0.35 * np.exp(-d_wall / 0.35)) * (1 - 0.55 * np.exp(-d_furn / 0.12)) * (1 - 0.4 * under)
    ao_ceil = 1 - 0.3 * np.exp(-d_wall / 0.4)
    return ao_floor, ao_ceil


def _sun_patch(scene: Scene, rng: np.random.Generator, arng: np.random.Generator, frames, light: _Lighting,
               floor: np.ndarray, floor_light: np.ndarray, grid: _AtlasGrid) -> np.ndarray:
    """Sun through one window onto the floor, one patch per pane (the frame and mullions cast sharp dark
    bars across the light). Returns the new floor."""
    a, e, n, _ = frames
    texel, x0, y0, nx, ny = grid.texel, grid.x0, grid.y0, grid.nx, grid.ny
    wins = [d for d in scene.decor if d[5] == WINDOW]
    if not wins:
        return floor
    k, s0, s1, z0, z1, _ = wins[int(rng.integers(len(wins)))]
    k = int(k)
    el = math.radians(rng.uniform(20, 55))
    rot = math.radians(rng.uniform(-50, 50))
    dh = np.array([n[k, 0] * math.cos(rot) - n[k, 1] * math.sin(rot), n[k, 0] * math.sin(rot) + n[k, 1] * math.cos(rot)])
    n_v, n_h = int(arng.integers(1, 4)), int(arng.integers(1, 3))
    bar = arng.uniform(0.03, 0.08)
    panes = []
    for iv in range(n_v):
        for ih in range(n_h):
            ps0 = s0 + (s1 - s0) * iv / n_v + bar / 2
            ps1 = s0 + (s1 - s0) * (iv + 1) / n_v - bar / 2
            pz0 = z0 + (z1 - z0) * ih / n_h + bar / 2
            pz1 = z0 + (z1 - z0) * (ih + 1) / n_h - bar / 2
            if ps1 - ps0 > 0.05 and pz1 - pz0 > 0.05:
                panes.append(Polygon([a[k] + e[k] * s_ + dh * (z_ / math.tan(el))
                                      for s_, z_ in ((ps0, pz0), (ps1, pz0), (ps1, pz1), (ps0, pz1))]).buffer(0))
    patch = unary_union(panes).intersection(scene.polygon) if panes else Polygon()
    if patch.is_empty or not patch.area > 0.05:
        return floor
    m = np.zeros((ny, nx), np.float32)
    geoms = getattr(patch, "geoms", [patch])
    for g in geoms:
        if g.geom_type == "Polygon":
            pp = np.round((np.asarray(g.exterior.coords) - [x0, y0]) / texel * 16).astype(np.int32)
            cv2.fillPoly(m, [pp], 1.0, lineType=cv2.LINE_AA, shift=4)
    m = cv2.GaussianBlur(m, (0, 0), max(0.01 / texel, 0.5))
    sun = rng.uniform(0.8, 2.5) * light.ambient * (arng.uniform(1.0, 2.5) if arng.random() < 0.5 else 1.0)  # often blown out
    sun_col = (light.colors[1] * np.array([1.08, 1.0, 0.9])).astype(np.float32)  # direct sun is warmer than sky
    return floor + (floor / np.maximum(floor_light, 1e-3)) * m[..., None] * sun * sun_col


def _ceiling_fixtures(scene: Scene, rng: np.random.Generator, ceiling: np.ndarray, grid: _AtlasGrid) -> None:
    """Emissive ceiling fixtures at the scene's lights (drawn into ``ceiling``): flush domes, small recessed
    cans, or fans with a light kit."""
    texel = grid.texel
    glow = lambda: tuple(float(v) for v in np.array([6.0, 5.8, 5.2]) * rng.uniform(0.7, 1.3))  # noqa: E731
    style = int(rng.choice(3, p=[0.6, 0.25, 0.15]))
    for lx, ly in scene.lights:
        c = grid.texel_of(lx, ly)
        if style == 1:
            r = rng.uniform(0.05, 0.08)
            cv2.circle(ceiling, c, int(round((r + 0.02) / texel)), (0.75, 0.75, 0.75), -1)
            cv2.circle(ceiling, c, max(int(round(r / texel)), 1), glow(), -1)
            continue
        if style == 2:
            blade_col = (0.25, 0.17, 0.1) if rng.random() < 0.6 else (0.85, 0.85, 0.83)
            a0 = rng.uniform(0, math.pi / 2)
            for b in range(4):
                ang = a0 + b * math.pi / 2
                d = np.array([math.cos(ang), math.sin(ang)])
                nrm = np.array([-d[1], d[0]])
                quad = np.array([[lx, ly] + d * 0.15 + nrm * 0.06, [lx, ly] + d * 0.65 + nrm * 0.07,
                                 [lx, ly] + d * 0.65 - nrm * 0.07, [lx, ly] + d * 0.15 - nrm * 0.06])
                cv2.fillPoly(ceiling, [np.round((quad - [grid.x0, grid.y0]) / texel).astype(np.int32)], blade_col)
        r = rng.uniform(0.1, 0.25)
        cv2.circle(ceiling, c, int(round((r + 0.03) / texel)), (0.6, 0.6, 0.6), -1)
        cv2.circle(ceiling, c, int(round(r / texel)), glow(), -1)


def _air_vents(scene: Scene, rng: np.random.Generator, ceiling: np.ndarray, floor: np.ndarray, grid: _AtlasGrid) -> None:
    """A few air vents on the ceiling and the floor (drawn into them)."""
    poly = scene.polygon
    texel = grid.texel
    for target, n_v, col in ((ceiling, int(rng.integers(0, 3)), 0.55), (floor, int(rng.integers(0, 3)), 0.25)):
        for _ in range(n_v):
            p = np.asarray(poly.buffer(-0.3).representative_point().coords[0]) if not poly.buffer(-0.3).is_empty else None
            if p is None:
                break
            p = p + rng.uniform(-2, 2, 2)
            if not poly.buffer(-0.2).contains(Polygon([p, p + [0.3, 0], p + [0.3, 0.15], p + [0, 0.15]])):
                continue
            c0, r0 = grid.texel_of(*p)
            c1, r1 = grid.texel_of(*(p + [0.3, 0.15]))
            target[r0:r1, c0:c1] = target[r0:r1, c0:c1] * col
            for rr in range(r0, r1, max(int(0.02 / texel), 2)):
                target[rr, c0:c1] *= 0.6


def _bake_walls(scene: Scene, light: _Lighting, wall: _WallAtlas, frames, texel: float) -> np.ndarray:
    """Wall radiance: reflectance x light from the fixtures and windows on a coarse (s, z) grid per wall,
    darker into the corners; window views keep their own brightness."""
    a, e, n, lens = frames
    hc, hz, wsum = scene.ceiling_height, wall.hz, wall.wsum
    lights, colors, amb = light.sources, light.colors, light.ambient_rgb
    cs = _light_cell(texel)
    offs_px = wall.offsets / texel
    chz = max(2, int(math.ceil(hc / cs)))
    zc = hc - (np.arange(chz) + 0.5) * hc / chz
    wall_light = np.zeros((hz, wsum, 3), np.float32)
    for k in range(len(lens)):
        ns = max(2, int(math.ceil(lens[k] / cs)))
        sc = (np.arange(ns) + 0.5) * lens[k] / ns
        S, Z = np.meshgrid(sc, zc)
        p2 = a[k] + e[k] * S.ravel()[:, None]
        P = np.concatenate([p2, Z.ravel()[:, None]], 1)
        nrm = np.tile([n[k, 0], n[k, 1], 0.0], (len(P), 1))
        ek = _irradiance(P, nrm, lights, colors)
        if k >= scene.n_boundary:  # partitions are seen from both sides
            ek = 0.5 * (ek + _irradiance(P, -nrm, lights, colors))
        ek = ek.reshape(chz, ns, 3)
        ao = (1 - 0.3 * np.exp(-Z / 0.25)) * (1 - 0.25 * np.exp(-(hc - Z) / 0.3))
        ao *= (1 - 0.3 * np.exp(-S / 0.3)) * (1 - 0.3 * np.exp(-(lens[k] - S) / 0.3))
        lk = ((amb + ek) * ao[..., None]).astype(np.float32)
        w_px = int(math.ceil(lens[k] / texel)) + 1
        c0 = int(round(offs_px[k]))
        w_px = min(w_px, wsum - c0)
        wall_light[:, c0:c0 + w_px] = cv2.resize(lk, (w_px, hz), interpolation=cv2.INTER_LINEAR)
    return np.where(wall.emissive[..., None], wall.image, wall.image * wall_light)


def _annex_masks(quads: np.ndarray, origin, texel: float, shape) -> list:
    """Per annex: (inside (Hf, Wf) bool, distance past the wall line (Hf, Wf)) on the floor atlas grid."""
    ny, nx = shape
    GX, GY = np.meshgrid(origin[0] + (np.arange(nx) + 0.5) * texel, origin[1] + (np.arange(ny) + 0.5) * texel)
    out = []
    for q in quads:
        width, depth = float(np.linalg.norm(q[1] - q[0])), float(np.linalg.norm(q[3] - q[0]))
        e, away = (q[1] - q[0]) / width, (q[3] - q[0]) / depth
        u = (GX - q[0][0]) * e[0] + (GY - q[0][1]) * e[1]
        v = (GX - q[0][0]) * away[0] + (GY - q[0][1]) * away[1]
        out.append(((u >= -texel) & (u <= width + texel) & (v > 0) & (v <= depth + texel), v))
    return out


def _annex_looks(rng, quads: np.ndarray, masks: list, floor: np.ndarray, ceiling: np.ndarray, paint: np.ndarray,
                 bb_col: np.ndarray, room_light: np.ndarray, window_radiance: float):
    """Light of the spaces behind openings (scales ``floor`` and ``ceiling`` in place) and their walls.

    Another room has its own light: its floor and ceiling fade to a level of their own within
    a metre or so past the gap. Returns the Atlas's annex fields.
    """
    n = len(quads)
    walls_rad = np.zeros((n, 3), np.float32)
    bb = np.zeros((n, 3), np.float32)
    feats = np.tile(np.array([1, 0, 0, 0, 0, 0, 0], np.float32), (n, 1))
    for o, (q, (inside, v)) in enumerate(zip(quads, masks)):
        level = rng.uniform(0.35, 1.1)
        gain = np.where(inside, 1.0 + (level - 1.0) * np.clip(v / rng.uniform(0.3, 1.2), 0, 1), 1.0)
        floor *= gain[..., None].astype(np.float32)
        ceiling *= gain[..., None].astype(np.float32)
        light = room_light * level * rng.uniform(0.7, 1.0)
        walls_rad[o] = np.minimum(paint, 0.97) * light
        bb[o] = bb_col * light
        width, depth = float(np.linalg.norm(q[1] - q[0])), float(np.linalg.norm(q[3] - q[0]))
        r = rng.random()
        if r < 0.5 and width > 1.2:  # a door or a window on the far wall
            w = rng.uniform(0.7, min(1.6, width - 0.3))
            s0 = depth + rng.uniform(0.1, width - w - 0.1)
            if r < 0.3:  # a door in the baseboard's wood or paint
                feats[o] = [s0, s0 + w, 0.0, 2.05, *(bb_col * light * rng.uniform(0.6, 1.0))]
            else:
                feats[o] = [s0, s0 + w, rng.uniform(0.8, 1.1), rng.uniform(1.9, 2.3), *np.full(3, window_radiance * 0.6)]
    return walls_rad, bb, feats
