"""What a consumer 360 camera does to the light: exposure, white balance, glare, tone curve,
blur, the tripod at the nadir, sensor noise and JPEG compression."""
from __future__ import annotations

import math

import cv2
import numpy as np

from .config import SynthConfig


def _mount(rng: np.random.Generator, img: np.ndarray) -> None:
    """Dark camera mount over the bottom rows: a band with a wavy top edge, as in real ZInD panoramas."""
    h, w = img.shape[:2]
    deg = rng.uniform(5.0, 11.0)
    base = h * (1.0 - deg / 180.0)
    cols = np.arange(w)
    wave = (rng.uniform(0.5, 2.0) * np.sin(2 * math.pi * cols / w * rng.integers(1, 4) + rng.uniform(0, 6.3))
            + rng.uniform(0.2, 0.8) * np.sin(2 * math.pi * cols / w * rng.integers(4, 9) + rng.uniform(0, 6.3)))
    top = base - wave * h / 180.0
    r0 = max(int(np.floor(top.min())) - 2, 0)  # only the bottom rows change
    rows = np.arange(r0, h, dtype=np.float32)[:, None]
    edge = np.clip((rows - top[None, :].astype(np.float32)) / max(h / 200.0, 0.7), 0, 1)[..., None]
    col = np.array([0.05, 0.05, 0.07], np.float32) * np.float32(rng.uniform(0.5, 2.0))
    shade = col * (0.7 + 0.18 * rng.random((h - r0, 1, 1), dtype=np.float32))
    img[r0:] = img[r0:] * (1 - edge) + shade * edge


_LUT_SIZE = 8192


def develop(linear: np.ndarray, rng: np.random.Generator, cfg: SynthConfig, exposure_bias: float,
            white_balance: np.ndarray) -> np.ndarray:
    """Linear radiance (H, W, 3) -> uint8 RGB as a camera would record it."""
    h, w = linear.shape[:2]
    img = linear.astype(np.float32)
    lum = img.mean(-1)
    # auto exposure on the clipped mean, as the camera would meter it
    target = 0.42 * exposure_bias
    img = img * (np.float32(target / max(float(np.clip(lum, 0, 2.0).mean()), 1e-4))
                 * white_balance[None, None, :].astype(np.float32))
    # glare: bright windows and lamps bloom into their surroundings
    bright = np.clip(img - 1.0, 0, 6.0)
    if bright.max() > 0:
        sig = h / rng.uniform(35, 80)
        # the wide halo is smooth: blur it at a quarter of the resolution
        small = cv2.resize(bright, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
        halo = cv2.resize(cv2.GaussianBlur(small, (0, 0), sig / 4), (w, h), interpolation=cv2.INTER_LINEAR)
        img = img + np.float32(rng.uniform(0.15, 0.4)) * halo
        img = img + np.float32(0.5) * cv2.GaussianBlur(bright, (0, 0), sig / 6)
    # soft-shoulder tone curve, then a display gamma and contrast that vary between cameras;
    # all pointwise, so applied as one lookup table over [0, 1] (values above 1 clip to white)
    k = rng.uniform(0.1, 0.3)
    gamma = 1.0 / rng.uniform(2.0, 2.5)
    c = rng.uniform(-0.08, 0.15)  # S-curve strength around mid-grey
    x = np.linspace(0.0, 1.0, _LUT_SIZE)
    y = np.clip(x * (1.0 + k) / (1.0 + k * x), 0, 1) ** gamma
    lut = np.clip(y + c * y * (1.0 - y) * (2.0 * y - 1.0) * 2.0, 0, 1).astype(np.float32)
    idx = np.clip(img * np.float32(_LUT_SIZE - 1) + np.float32(0.5), 0, _LUT_SIZE - 1).astype(np.int32)
    img = np.take(lut, idx)
    if cfg.camera_mount:
        _mount(rng, img)
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.35, 0.8))
    if cfg.photometric:
        sigma = rng.uniform(*cfg.noise_sigma_range)
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sigma) * (1.2 - 0.6 * img)  # shadows are noisier
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if cfg.photometric:
        q = int(rng.integers(cfg.jpeg_quality_range[0], cfg.jpeg_quality_range[1] + 1))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return out
