"""Appearance randomisation aimed at what real 360 cameras and real rooms show and our renders do not.

Each function takes and returns a float32 RGB equirect image in [0, 1] (H, 2H, 3) and draws only
from the generator it is given, so a seed fixes the result. They aim at the failure kinds of
docs/results.md ("Why real rooms are harder"):

- ``sun_patches``: patches of direct sun on the floor (sunlit carpet taken for wall): bright, warm,
  sharp-edged parallelograms inside the camera's visible floor, placed on the floor plane and
  projected exactly, so they foreshorten as real ones do;
- ``blown_highlights``: windows and lamps blown out to white with bloom spilling onto the walls and
  floor around them (floor called past windows and glass doors);
- ``camera_tone``: white balance, exposure and a tone curve of a consumer 360 camera (moderate: the
  photometric jitter of augment.py comes on top);
- ``stitch_seam``: the exposure step where a two-lens camera joins its halves;
- ``sensor``: chromatic fringes, softness, noise and JPEG compression.

The layout labels do not change: none of these moves a wall or the floor.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import shapely
from shapely.geometry import Polygon

from .common import as_polygon_array, equirect_floor_mask

LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def _check(image: np.ndarray) -> None:
    if image.dtype != np.float32 or image.ndim != 3 or image.shape[2] != 3 or image.shape[1] != 2 * image.shape[0]:
        raise ValueError(
            f"appearance: expected a float32 (H, 2H, 3) equirect image, got {image.dtype} {image.shape}")


def _point_in(geom: Polygon, rng: np.random.Generator, tries: int = 50) -> np.ndarray | None:
    x0, y0, x1, y1 = geom.bounds
    for _ in range(tries):
        p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        if shapely.contains_xy(geom, p[0], p[1]):
            return p
    return None


def sun_patch_mask(floor_polygon: np.ndarray, height: int, rng: np.random.Generator,
                   patches: int = 1) -> np.ndarray:
    """(H, 2H) float mask in [0, 1] of ``patches`` sun patches on the visible floor (camera-height units).

    Each patch is a parallelogram (a window's light: 0.6-2.0 by 0.4-1.2 camera heights, sheared as
    low sun shears it) centred on a random point of the floor and cut to it.
    """
    mask = np.zeros((height, 2 * height), np.float32)
    poly = as_polygon_array(floor_polygon)
    if len(poly) < 3:
        return mask
    floor = Polygon(poly).buffer(0)
    if floor.is_empty:
        return mask
    for _ in range(int(patches)):
        c = _point_in(floor, rng)
        if c is None:
            break
        a = rng.uniform(0, math.pi)
        u = np.array([math.cos(a), math.sin(a)]) * rng.uniform(0.6, 2.0)
        shear = rng.uniform(-0.6, 0.6)
        v = (np.array([-math.sin(a), math.cos(a)]) + shear * u / np.linalg.norm(u)) * rng.uniform(0.4, 1.2)
        quad = np.array([c - (u + v) / 2, c + (u - v) / 2, c + (u + v) / 2, c - (u - v) / 2])
        patch = Polygon(quad).intersection(floor)
        if patch.is_empty or patch.geom_type != "Polygon" or patch.area < 1e-4:
            continue
        mask = np.maximum(mask, equirect_floor_mask(np.asarray(patch.exterior.coords)[:-1], height)
                          .astype(np.float32))
    return mask


def sun_patches(image: np.ndarray, floor_polygon: np.ndarray, rng: np.random.Generator,
                max_patches: int = 2) -> np.ndarray:
    """Brighten 1..``max_patches`` sun patches on the floor by 1.4-2.5x, warm, clipped as a camera clips."""
    _check(image)
    mask = sun_patch_mask(floor_polygon, image.shape[0], rng, patches=int(rng.integers(1, max_patches + 1)))
    gain = rng.uniform(1.4, 2.5)
    tint = np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.75, 0.95)], np.float32)
    mask = cv2.GaussianBlur(mask, (0, 0), rng.uniform(0.3, 1.0))[..., None]
    lit = image * (gain * tint) + rng.uniform(0.0, 0.1)
    return np.clip(image + mask * (lit - image), 0.0, 1.0).astype(np.float32)


def blown_highlights(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Pixels brighter than a random level (windows, lamps; at most the brightest 5 %) pushed to white,
    with bloom spilling onto the walls and floor around them."""
    _check(image)
    luma = image @ LUMA
    level = max(rng.uniform(0.6, 0.85), float(np.quantile(luma, 0.95)))
    hot = np.clip((luma - level) / 0.05, 0.0, 1.0).astype(np.float32)  # a ramp above the level, not below
    if hot.mean() > 0.06:  # a bright, flat wall at the level: leave the picture as it is
        return image
    if not hot.any():
        return image
    sigma = rng.uniform(1.0, 4.0) * image.shape[0] / 128.0
    bloom = cv2.GaussianBlur(hot, (0, 0), sigma)
    amount = np.clip(hot + rng.uniform(0.3, 1.0) * bloom / max(1e-6, bloom.max()), 0.0, 1.0)[..., None]
    return np.clip(image + amount * (1.0 - image), 0.0, 1.0).astype(np.float32)


def camera_tone(image: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """White balance (+-8 %), exposure (+-0.35 stop) and an S- or flat tone curve, scaled by ``strength``."""
    _check(image)
    s = float(strength)
    wb = np.exp(rng.uniform(-0.08, 0.08, 3) * s).astype(np.float32)
    wb /= float(wb @ LUMA)  # keep the grey level: white balance, not exposure
    img = image * wb * float(2.0 ** (rng.uniform(-0.35, 0.35) * s))
    img = np.clip(img, 0.0, 1.0)
    k = float(math.exp(rng.uniform(-0.5, 0.5) * s))  # > 1: S-curve (punchy), < 1: flat (log-like)
    num = img ** k
    img = num / (num + (1.0 - img) ** k + 1e-6)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def stitch_seam(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One lens half (W / 2 columns from a random one, with soft edges) 3-12 % brighter or darker."""
    _check(image)
    h, w = image.shape[:2]
    start = int(rng.integers(0, w))
    ramp = max(1, int(round(rng.uniform(1.0, 4.0) * h / 128.0)))
    cols = (np.arange(w) - start) % w
    weight = np.clip(np.minimum(cols + 1, w // 2 - cols) / ramp, 0.0, 1.0).astype(np.float32)
    gain = 1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(0.03, 0.12)
    return np.clip(image * (1.0 + (gain - 1.0) * weight)[None, :, None], 0.0, 1.0).astype(np.float32)


def sensor(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Chromatic fringes (red and blue shifted apart by up to 1 px), blur, noise and a JPEG round trip."""
    _check(image)
    h, w = image.shape[:2]
    img = image.copy()
    shift = rng.uniform(-1.0, 1.0) * h / 128.0
    for ch, sgn in ((0, 1.0), (2, -1.0)):
        m = np.float32([[1, 0, sgn * shift], [0, 1, 0]])
        img[..., ch] = cv2.warpAffine(img[..., ch], m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    sigma = rng.uniform(0.0, 0.8) * h / 128.0
    if sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + rng.normal(0.0, rng.uniform(0.0, 0.02), img.shape).astype(np.float32)
    u8 = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 96))])
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 image
        raise RuntimeError("appearance.sensor: JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).astype(np.float32) / 255.0
