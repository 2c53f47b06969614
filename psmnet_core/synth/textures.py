"""Procedural materials in metric texture space (float32 RGB reflectance, H x W x 3).

Every generator takes the texture's size in texels and the texel size in metres,
so plank widths, tile sizes and wallpaper periods are real lengths.
"""
from __future__ import annotations

import math
from typing import Tuple

import cv2
import numpy as np


def value_noise(rng: np.random.Generator, shape: Tuple[int, int], cell: Tuple[float, float]) -> np.ndarray:
    """Smooth noise in [0, 1] with feature size ``cell`` = (rows, cols) in texels."""
    h, w = shape
    gh = max(2, int(math.ceil(h / max(cell[0], 1e-3))) + 2)
    gw = max(2, int(math.ceil(w / max(cell[1], 1e-3))) + 2)
    g = rng.random((gh, gw), dtype=np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def fbm(rng: np.random.Generator, shape: Tuple[int, int], cell: float, octaves: int = 3) -> np.ndarray:
    """Fractal noise, mean about 0.5."""
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        c = max(cell / (2 ** o), 1.0)
        out += amp * value_noise(rng, shape, (c, c))
        total += amp
        amp *= 0.5
    return out / total


def _hash(table: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    idx = (a.astype(np.int64) * 73856093) ^ (b.astype(np.int64) * 19349663)
    return table[np.mod(idx, len(table))]


def _coords(shape, texel: float, swap: bool):
    h, w = shape
    y = (np.arange(h, dtype=np.float32)[:, None] + 0.5) * texel
    x = (np.arange(w, dtype=np.float32)[None, :] + 0.5) * texel
    x, y = np.broadcast_to(x, shape), np.broadcast_to(y, shape)
    return (y, x) if swap else (x, y)


def wood_planks(rng: np.random.Generator, shape: Tuple[int, int], texel: float) -> np.ndarray:
    """Staggered planks with grain, per-plank tone and dark seams."""
    pw = rng.uniform(0.08, 0.22)
    pl = rng.uniform(0.7, 2.0)
    base = np.array([rng.uniform(0.35, 0.75), 0, 0], np.float32)
    hue = rng.uniform(0.55, 0.8)
    base[1], base[2] = base[0] * hue, base[0] * hue * rng.uniform(0.55, 0.8)
    if rng.random() < 0.25:  # grey modern laminate
        base[:] = rng.uniform(0.35, 0.7) * np.array([1.0, 0.97, 0.92])
    x, y = _coords(shape, texel, swap=rng.random() < 0.5)
    table = rng.random(8192).astype(np.float32)
    row = np.floor(y / pw)
    off = _hash(table, row, row * 0 + 7) * pl
    col = np.floor((x + off) / pl)
    tone = 0.84 + 0.32 * _hash(table, row, col)
    grain_n = value_noise(rng, shape, (0.004 / texel + 1, 0.35 / texel))
    grain = 0.85 + 0.3 * (0.5 + 0.5 * np.sin((y * rng.uniform(60, 140) + grain_n * 12.0) * 2.0))
    fy = np.mod(y, pw) / pw
    fx = np.mod(x + off, pl) / pl
    seam_w = max(0.003, texel * 0.7)
    seam = (fy < seam_w / pw) | (fx < seam_w / pl)
    shade = tone * (0.75 + 0.25 * grain)
    shade = np.where(seam, 0.72 * shade, shade)
    return base[None, None, :] * shade[..., None]


def tiles(rng: np.random.Generator, shape: Tuple[int, int], texel: float) -> np.ndarray:
    """Square or rectangular tiles with grout lines and mottled glaze."""
    ts = rng.uniform(0.2, 0.6)
    ts2 = ts * (1.0 if rng.random() < 0.7 else 2.0)
    g = rng.uniform(0.003, 0.008)
    palette = np.array([[0.85, 0.83, 0.78], [0.6, 0.58, 0.55], [0.4, 0.38, 0.36], [0.75, 0.68, 0.58], [0.92, 0.92, 0.92]],
                       np.float32)
    base = palette[rng.integers(len(palette))] * np.float32(rng.uniform(0.8, 1.1)) * rng.uniform(0.97, 1.03, 3).astype(np.float32)
    grout = np.float32(rng.uniform(0.35, 0.9)) * np.ones(3, np.float32)
    x, y = _coords(shape, texel, swap=False)
    table = rng.random(4096).astype(np.float32)
    tx, ty = np.floor(x / ts2), np.floor(y / ts)
    tone = 0.9 + 0.2 * _hash(table, tx, ty)
    mottle = 0.85 + 0.3 * fbm(rng, shape, 0.15 / texel)
    in_grout = (np.mod(x, ts2) < g) | (np.mod(y, ts) < g)
    out = base[None, None] * (tone * mottle)[..., None]
    return np.where(in_grout[..., None], grout[None, None], out)


def carpet(rng: np.random.Generator, shape: Tuple[int, int], texel: float) -> np.ndarray:
    palette = np.array([[0.55, 0.5, 0.45], [0.45, 0.43, 0.42], [0.62, 0.58, 0.5], [0.35, 0.33, 0.33], [0.5, 0.46, 0.4]],
                       np.float32)
    base = palette[rng.integers(len(palette))] * np.float32(rng.uniform(0.8, 1.15)) * rng.uniform(0.97, 1.03, 3).astype(np.float32)
    fine = rng.random(shape, dtype=np.float32)
    fine = cv2.GaussianBlur(fine, (0, 0), max(0.5, 0.004 / texel))
    low = fbm(rng, shape, 0.6 / texel)
    shade = 0.8 + 0.5 * (fine - fine.mean()) / (fine.std() + 1e-6) * 0.12 + 0.2 * (low - 0.5)
    return base[None, None] * shade[..., None]


def concrete(rng: np.random.Generator, shape: Tuple[int, int], texel: float) -> np.ndarray:
    base = np.float32(rng.uniform(0.4, 0.7)) * np.array([1.0, 0.98, 0.95], np.float32)
    n = fbm(rng, shape, 0.5 / texel, 4)
    return base[None, None] * (0.8 + 0.4 * n)[..., None]


FLOORS = {"wood": wood_planks, "tiles": tiles, "carpet": carpet, "concrete": concrete}
FLOOR_WEIGHTS = {"wood": 0.42, "tiles": 0.2, "carpet": 0.3, "concrete": 0.08}


def floor_material(rng: np.random.Generator, shape: Tuple[int, int], texel: float) -> Tuple[str, np.ndarray]:
    names = list(FLOORS)
    p = np.array([FLOOR_WEIGHTS[n] for n in names])
    name = names[int(rng.choice(len(names), p=p / p.sum()))]
    return name, FLOORS[name](rng, shape, texel).astype(np.float32)


_WALL_PAINTS = np.array([[0.93, 0.92, 0.88], [0.9, 0.88, 0.82], [0.95, 0.95, 0.95], [0.88, 0.86, 0.8],
                         [0.85, 0.88, 0.9], [0.8, 0.85, 0.78], [0.9, 0.82, 0.72], [0.7, 0.72, 0.75]], np.float32)


def wall_paint_color(rng: np.random.Generator) -> np.ndarray:
    c = _WALL_PAINTS[0 if rng.random() < 0.35 else rng.integers(len(_WALL_PAINTS))]
    return (c * rng.uniform(0.93, 1.05, 3)).clip(0, 1).astype(np.float32)


def wall_surface(rng: np.random.Generator, shape: Tuple[int, int], texel: float, color: np.ndarray,
                 wallpaper: bool) -> np.ndarray:
    """Painted plaster (subtle low-frequency noise) or striped / patterned wallpaper."""
    n = fbm(rng, shape, 0.8 / texel, 3)
    shade = 0.94 + 0.1 * n
    img = color[None, None] * shade[..., None]
    if wallpaper:
        x, y = _coords(shape, texel, swap=False)
        c2 = (color * rng.uniform(0.8, 0.95) * rng.uniform(0.96, 1.04, 3)).astype(np.float32)
        if rng.random() < 0.6:  # stripes
            period = rng.uniform(0.08, 0.4)
            m = np.mod(x, period) < period * rng.uniform(0.3, 0.6)
        else:  # a small repeating motif
            period = rng.uniform(0.05, 0.15)
            m = (np.sin(x / period * 2 * math.pi) * np.sin(y / period * 2 * math.pi)) > 0.5
        img = np.where(m[..., None], c2[None, None] * shade[..., None], img)
    return img.astype(np.float32)


def ceiling_surface(rng: np.random.Generator, shape: Tuple[int, int], texel: float) -> np.ndarray:
    """Off-white ceiling with popcorn / plaster texture."""
    c = np.float32(rng.uniform(0.85, 0.97)) * np.array([1.0, 0.99, 0.96], np.float32)
    fine = rng.random(shape, dtype=np.float32)
    fine = cv2.GaussianBlur(fine, (0, 0), max(0.5, 0.006 / texel))
    shade = 0.95 + (fine - 0.5) * rng.uniform(0.1, 0.35) + 0.05 * (fbm(rng, shape, 1.0 / texel) - 0.5)
    return c[None, None] * shade[..., None]


def object_material(rng: np.random.Generator, kind: int, size_px: int, texel: float) -> np.ndarray:
    """A tiling 1-channel modulation texture for furniture: 0 wood, 1 fabric, 2 paint, 3 metal."""
    shape = (size_px, size_px)
    if kind == 0:
        g = value_noise(rng, shape, (0.004 / texel + 1, 0.3 / texel))
        y = (np.arange(size_px, dtype=np.float32)[:, None] + 0.5) * texel
        # periodic along both axes so the tile wraps cleanly
        tex = 0.92 + 0.06 * np.sin(2 * math.pi * (np.round(size_px * texel * 25) * y / (size_px * texel)) + 3 * g) + 0.1 * (g - 0.5)
    elif kind == 1:
        tex = 0.85 + 0.3 * cv2.GaussianBlur(rng.random(shape, dtype=np.float32), (0, 0), 0.7)
    elif kind == 2:
        tex = 0.95 + 0.1 * value_noise(rng, shape, (0.3 / texel, 0.3 / texel))
    else:
        tex = 0.9 + 0.2 * value_noise(rng, shape, (0.05 / texel + 1, 1.0 / texel))
    return tex.astype(np.float32)


_MAX_LEVELS = 6


def mip_levels(img: np.ndarray) -> list:
    """Image pyramid (level k halves level k - 1) for distance-aware texture filtering."""
    levels = [img]
    while len(levels) < _MAX_LEVELS and min(levels[-1].shape[:2]) >= 8:
        h, w = levels[-1].shape[:2]
        levels.append(cv2.resize(levels[-1], ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA))
    return levels
