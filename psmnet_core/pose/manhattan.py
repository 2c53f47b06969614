"""The Manhattan yaw of an upright panorama: the direction of its walls modulo 90 degrees, from image lines.

Most rooms are Manhattan: their walls, door frames, skirting boards and ceiling edges run along two
perpendicular horizontal directions. A line segment of an upright equirectangular image lies on a great
circle of the view sphere; its plane's normal ``n`` is perpendicular to the world line, so a horizontal
world line runs along ``z x n``. A histogram of those directions (taken modulo 90 degrees, weighted by the
segments' lengths) peaks at the room's axes. Two panoramas of one room then fix their relative yaw up to
a multiple of 90 degrees without any learned part (``relative_yaw_candidates``), which is what a network
trained on synthetic rooms gets least right on real ones.

Vertical lines (door frames, wall corners) lie on great circles through the zenith (``n`` horizontal) and
carry no horizontal direction; they are left out, as are segments near the horizon, where a horizontal
line's great circle is the horizon itself and its direction is lost.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from ..geometry import equirect, pose2d


@dataclass(frozen=True)
class ManhattanConfig:
    """Options of :func:`manhattan_yaw` (angles in degrees)."""

    # the image is resized to this width first (2:1) so that results do not depend on the input size; 1024
    # measured 0.3 deg better on the real tour (median) but the line detector takes 5 times as long
    width: int = 512
    min_length_px: float = 12.0  # shorter segments are mostly texture
    min_normal_z: float = 0.35  # |n_z| below this: a vertical line or one too close to the horizon's circle
    max_abs_elevation_deg: float = 80.0  # segments nearer the poles than this are left out (stitching, tripod)
    bin_deg: float = 0.5
    smooth_deg: float = 2.0  # Gaussian smoothing of the circular histogram
    min_confidence: float = 0.15  # share of the weight within +-smooth_deg*2 of the peak, below this: no answer
    min_segments: int = 12


@dataclass(frozen=True)
class ManhattanYaw:
    """The result for one panorama. ``yaw`` (radians, in [0, pi/2)) is where one wall axis points in the pano
    frame (CONVENTIONS 1); None when the image has too few horizontal lines or no clear peak."""

    yaw: Optional[float]
    confidence: float
    segments: int
    reason: Optional[str] = None


def _segments(rgb: np.ndarray, cfg: ManhattanConfig) -> np.ndarray:
    """Line segments (N, 4) as x1, y1, x2, y2 in pixels of the image resized to cfg.width x cfg.width/2."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    if gray.dtype != np.uint8:
        gray = np.clip(gray * (255.0 if gray.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    h, w = cfg.width // 2, cfg.width
    if gray.shape != (h, w):
        gray = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA if gray.shape[1] > w else cv2.INTER_LINEAR)
    lines = cv2.createLineSegmentDetector().detect(gray)[0]
    return np.zeros((0, 4)) if lines is None else lines.reshape(-1, 4).astype(np.float64)


def horizontal_directions(rgb: np.ndarray, cfg: ManhattanConfig = ManhattanConfig()):
    """The horizontal direction (radians, modulo pi) and weight of every usable segment of ``rgb``."""
    seg = _segments(rgb, cfg)
    w, h = cfg.width, cfg.width // 2
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    # OpenCV puts pixel centres at integer coordinates, as the equirect owner's pixel indices do
    r1 = equirect.pixel_to_ray(seg[:, 0], seg[:, 1], w, h)
    r2 = equirect.pixel_to_ray(seg[:, 2], seg[:, 3], w, h)
    n = np.cross(r1, r2)
    norm = np.linalg.norm(n, axis=1)
    ok = (length >= cfg.min_length_px) & (norm > 1e-9)
    n = n / np.maximum(norm, 1e-12)[:, None]
    ok &= np.abs(n[:, 2]) >= cfg.min_normal_z
    mid_eps = np.arcsin(np.clip(0.5 * (r1[:, 2] + r2[:, 2]), -1.0, 1.0))
    ok &= np.abs(mid_eps) <= math.radians(cfg.max_abs_elevation_deg)
    d = np.stack([-n[:, 1], n[:, 0]], axis=1)  # z x n, the horizontal line's direction
    theta = np.mod(np.arctan2(d[:, 1], d[:, 0]), math.pi)
    return theta[ok], length[ok]


def manhattan_yaw(rgb: np.ndarray, cfg: ManhattanConfig = ManhattanConfig()) -> ManhattanYaw:
    """The dominant wall direction of an upright equirectangular RGB image, modulo 90 degrees."""
    if rgb.ndim not in (2, 3) or rgb.shape[1] != 2 * rgb.shape[0]:
        raise ValueError(f"manhattan_yaw needs a 2:1 equirectangular image, got shape {rgb.shape}")
    theta, weight = horizontal_directions(rgb, cfg)
    if len(theta) < cfg.min_segments:
        return ManhattanYaw(None, 0.0, len(theta), f"only {len(theta)} horizontal line segments (need {cfg.min_segments})")
    nbins = int(round(90.0 / cfg.bin_deg))
    b = np.floor(np.mod(np.degrees(theta), 90.0) / cfg.bin_deg).astype(int) % nbins
    hist = np.bincount(b, weights=weight, minlength=nbins)
    # circular Gaussian smoothing (the histogram wraps at 90 degrees)
    k = np.arange(-nbins // 2, nbins // 2)
    kernel = np.exp(-0.5 * (k * cfg.bin_deg / cfg.smooth_deg) ** 2)
    smooth = np.real(np.fft.ifft(np.fft.fft(hist) * np.fft.fft(np.fft.ifftshift(kernel))))
    peak = int(np.argmax(smooth))
    # refine the peak to the weighted circular mean of the segments near it
    centre = (peak + 0.5) * cfg.bin_deg
    delta = (np.mod(np.degrees(theta), 90.0) - centre + 45.0) % 90.0 - 45.0
    near = np.abs(delta) <= 2.0 * cfg.smooth_deg
    confidence = float(weight[near].sum() / max(weight.sum(), 1e-12))
    if confidence < cfg.min_confidence:
        return ManhattanYaw(None, confidence, len(theta), f"no dominant wall direction (peak share {confidence:.2f} < {cfg.min_confidence:.2f})")
    yaw_deg = (centre + float(np.average(delta[near], weights=weight[near]))) % 90.0
    return ManhattanYaw(math.radians(yaw_deg), confidence, len(theta))


def relative_yaw_candidates(anchor: ManhattanYaw, secondary: ManhattanYaw) -> Optional[np.ndarray]:
    """The four yaws of B in A (CONVENTIONS 3) that line up the two panoramas' wall axes, or None.

    A direction at angle psi_B in B's frame is at psi_B + yaw in A's, so yaw = psi_A - psi_B + k * 90 deg."""
    if anchor.yaw is None or secondary.yaw is None:
        return None
    base = anchor.yaw - secondary.yaw
    return pose2d.wrap_angle(base + np.arange(4) * (math.pi / 2))


def snap_yaw(yaw: float, candidates: np.ndarray) -> float:
    """The candidate nearest to ``yaw`` (radians)."""
    diff = np.abs(pose2d.wrap_angle(np.asarray(candidates) - yaw))
    return float(candidates[int(np.argmin(diff))])
