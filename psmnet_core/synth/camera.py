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
    rows = np.arange(h)[:, None]
    edge = np.clip((rows - top[None, :]) / max(h / 200.0, 0.7), 0, 1)[..., None]
    col = np.array([0.05, 0.05, 0.07], np.float32) * rng.uniform(0.5, 2.0)
    shade = col * (0.7 + 0.6 * rng.random((h, 1, 1), dtype=np.float32) * 0.3)
    img[:] = img * (1 - edge) + shade * edge


def develop(linear: np.ndarray, rng: np.random.Generator, cfg: SynthConfig, exposure_bias: float,
            white_balance: np.ndarray) -> np.ndarray:
    """Linear radiance (H, W, 3) -> uint8 RGB as a camera would record it."""
    h, w = linear.shape[:2]
    img = linear.astype(np.float32)
    lum = img.mean(-1)
    # auto exposure on the clipped mean, as the camera would meter it
    target = 0.42 * exposure_bias
    img = img * (target / max(float(np.clip(lum, 0, 2.0).mean()), 1e-4))
    img = img * white_balance[None, None, :].astype(np.float32)
    # glare: bright windows and lamps bloom into their surroundings
    bright = np.clip(img - 1.0, 0, 6.0)
    if bright.max() > 0:
        sig = h / rng.uniform(35, 80)
        img = img + rng.uniform(0.15, 0.4) * cv2.GaussianBlur(bright, (0, 0), sig)
        img = img + 0.5 * cv2.GaussianBlur(bright, (0, 0), sig / 6)
    # soft-shoulder tone curve then display gamma
    img = img / (1.0 + 0.18 * img)
    img = np.clip(img * 1.18, 0, 1) ** (1 / 2.2)
    if cfg.camera_mount:
        _mount(rng, img)
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.35, 0.8))
    if cfg.photometric:
        sigma = rng.uniform(*cfg.noise_sigma_range)
        img = img + rng.normal(0, sigma, img.shape).astype(np.float32) * (0.5 + img)
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if cfg.photometric:
        q = int(rng.integers(cfg.jpeg_quality_range[0], cfg.jpeg_quality_range[1] + 1))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return out
