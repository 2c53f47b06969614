"""Training augmentations on :class:`PairRecord`, each consistent across images, poses and layouts.

Derivations (CONVENTIONS 2-3; pose = B in A, p_A = R(yaw) p_B + t):

- Anchor swap: the new pose is invert(pose); layouts swap; the joint layout moves
  into B's frame with p_B = R(yaw)^T (p_A - t).
- Yaw roll of B by k columns (new column = old column + k): azimuth drops by
  d = 2 pi k / W, so the new frame B' is B turned by +d: p_B' = R(-d) p_B and the
  pose becomes (t, yaw + d).
- Yaw roll of A by k columns: A' is A turned by +d: every A-frame polygon maps by
  R(-d) and the pose becomes (R(-d) t, yaw - d).
- Horizontal mirror of both images (column i -> W - 1 - i): azimuth changes sign,
  i.e. y -> -y in both frames; the pose becomes (x, -y, -yaw) and polygons are
  reflected and reversed to stay counter-clockwise.
- Pose noise (the paper): translation of uniform length in [0, max] in a uniform
  direction, rotation uniform in [-max, max]; the guess is pose + noise. This module owns
  the formula (``sample_pose_noise`` and its other draw order ``sample_pose_noise_signed``).
- Photometric jitter: brightness, contrast, saturation and gamma, per image.
- Appearance randomisation (``appearance.py``, off unless a probability is set): sun patches on
  each camera's visible floor and blown-out highlights before the jitter, then the camera's tone
  curve, a stitching seam and the sensor; labels unchanged.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Optional, Tuple

import numpy as np

from ..geometry import equirect, pose2d
from . import appearance
from .common import PairRecord

# camera height (m) assumed to convert metric noise when a source has no scale
DEFAULT_CAMERA_HEIGHT_M = 1.5


@dataclass
class AugmentConfig:
    """Which augmentations run, and how strong; probabilities in [0, 1]."""

    pose_noise: bool = True
    noise_translation_m: float = 1.0  # max translation noise (paper: U(0, 1 m))
    noise_rotation_deg: float = 40.0  # max rotation noise (paper: U(0, 40 deg))
    noise_probability: float = 1.0  # share of samples given a noisy guess (the rest get the true pose)
    swap_probability: float = 0.5
    mirror_probability: float = 0.5
    roll_anchor: bool = True
    roll_secondary: bool = True
    photometric: bool = True
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    gamma: float = 0.2
    # the camera's exposure, in stops, drawn uniformly per image after the jitter (a stop is a factor 2 in
    # linear light, 2 ** (1 / 2.2) in the stored values); the real tour's panoramas are about 1.4 stops darker
    # than the renders (docs/results.md, "Tone mapping of the inputs"). (0, 0): off, no draw
    exposure_stops: Tuple[float, float] = (0.0, 0.0)
    # appearance randomisation (appearance.py): the share of images given each change
    sun_patch_probability: float = 0.0
    highlight_probability: float = 0.0
    camera_tone_probability: float = 0.0
    seam_probability: float = 0.0
    sensor_probability: float = 0.0

    @classmethod
    def from_dict(cls, d: Optional[Mapping[str, Any]]) -> "AugmentConfig":
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"augment config: unknown keys {unknown}; known keys are {sorted(known)}")
        if isinstance(d.get("exposure_stops"), list):
            d["exposure_stops"] = tuple(d["exposure_stops"])  # YAML and checkpoint metadata keep it as a list
        return cls(**d)

    def __post_init__(self) -> None:
        e = self.exposure_stops
        if not (isinstance(e, tuple) and len(e) == 2
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in e)
                and e[0] <= e[1]):
            raise ValueError(f"augment config: exposure_stops must be [low, high], finite stops with low <= high, got {e!r}")
        self.exposure_stops = (float(e[0]), float(e[1]))
        if self.exposure_stops != (0.0, 0.0) and not self.photometric:
            raise ValueError("augment config: exposure_stops is applied with the photometric jitter; "
                             "it needs photometric: true")

    @classmethod
    def none(cls) -> "AugmentConfig":
        """No augmentation at all (evaluation)."""
        return cls(
            pose_noise=False,
            swap_probability=0.0,
            mirror_probability=0.0,
            roll_anchor=False,
            roll_secondary=False,
            photometric=False,
        )

    def to_dict(self) -> dict:
        return asdict(self)


def _rotate(points: np.ndarray, angle: float) -> np.ndarray:
    return pose2d.apply(np.array([0.0, 0.0, angle]), np.asarray(points, dtype=np.float64).reshape(-1, 2))


def swap_anchor(rec: PairRecord) -> PairRecord:
    """Exchange anchor and secondary."""
    out = rec.copy()
    pose = np.asarray(rec.pose, dtype=np.float64)
    out.anchor_rgb, out.secondary_rgb = rec.secondary_rgb.copy(), rec.anchor_rgb.copy()
    out.layout_anchor, out.layout_secondary = rec.layout_secondary.copy(), rec.layout_anchor.copy()
    out.pose = pose2d.invert(pose)
    out.joint_layout = pose2d.apply_inverse(pose, rec.joint_layout.reshape(-1, 2))
    if rec.pose_guess is not None:
        out.pose_guess = pose2d.invert(np.asarray(rec.pose_guess, dtype=np.float64))
    return out


def roll_secondary(rec: PairRecord, k: int) -> PairRecord:
    """Roll B's panorama by ``k`` columns (np.roll semantics) and adjust pose and B's layout."""
    out = rec.copy()
    w = rec.secondary_rgb.shape[1]
    d = equirect.roll_to_yaw(k, w)
    out.secondary_rgb = np.roll(rec.secondary_rgb, k, axis=1)
    out.layout_secondary = _rotate(rec.layout_secondary, -d)
    out.pose = np.array([rec.pose[0], rec.pose[1], pose2d.wrap_angle(float(rec.pose[2]) + d)])
    if rec.pose_guess is not None:
        g = rec.pose_guess
        out.pose_guess = np.array([g[0], g[1], pose2d.wrap_angle(float(g[2]) + d)])
    return out


def roll_anchor(rec: PairRecord, k: int) -> PairRecord:
    """Roll A's panorama by ``k`` columns and move every A-frame quantity with it."""
    out = rec.copy()
    w = rec.anchor_rgb.shape[1]
    d = equirect.roll_to_yaw(k, w)
    out.anchor_rgb = np.roll(rec.anchor_rgb, k, axis=1)
    out.layout_anchor = _rotate(rec.layout_anchor, -d)
    out.joint_layout = _rotate(rec.joint_layout, -d)

    def move(p: np.ndarray) -> np.ndarray:
        t = _rotate(np.asarray(p[:2])[None], -d)[0]
        return np.array([t[0], t[1], pose2d.wrap_angle(float(p[2]) - d)])

    out.pose = move(rec.pose)
    if rec.pose_guess is not None:
        out.pose_guess = move(rec.pose_guess)
    return out


def _mirror_poly(poly: np.ndarray) -> np.ndarray:
    p = np.asarray(poly, dtype=np.float64).reshape(-1, 2) * np.array([1.0, -1.0])
    return p[::-1].copy()


def _mirror_pose(p: np.ndarray) -> np.ndarray:
    m = pose2d.mirror_y(np.asarray(p, dtype=np.float64).reshape(3))
    return np.array([float(m[0]), float(m[1]), pose2d.wrap_angle(float(m[2]))])


def mirror(rec: PairRecord) -> PairRecord:
    """Mirror both panoramas left-right: y -> -y in both frames."""
    out = rec.copy()
    out.anchor_rgb = rec.anchor_rgb[:, ::-1].copy()
    out.secondary_rgb = rec.secondary_rgb[:, ::-1].copy()
    out.layout_anchor = _mirror_poly(rec.layout_anchor)
    out.layout_secondary = _mirror_poly(rec.layout_secondary)
    out.joint_layout = _mirror_poly(rec.joint_layout)
    out.pose = _mirror_pose(rec.pose)
    if rec.pose_guess is not None:
        out.pose_guess = _mirror_pose(rec.pose_guess)
    return out


# The paper's pose noise (Sec. 4, Figure 5) has one owner, here: a translation of length
# U(0, max) in a direction U(-pi, pi), and a rotation of magnitude U(0, max) with a random sign,
# which is the same as U(-max, max). Two draw orders of it are in use and both stay as they are,
# because published numbers come from each: the training and evaluation stream draws the rotation
# in one go (three numbers), the synthetic sets' guesses draw magnitude and sign (four numbers).


def _noise(length: float, direction: float, dyaw: float) -> np.ndarray:
    """(dx, dy, dyaw) for a translation of ``length`` towards azimuth ``direction`` (radians)."""
    return np.array([length * math.cos(direction), length * math.sin(direction), dyaw])


def _direction(rng: np.random.Generator) -> float:
    return rng.uniform(-math.pi, math.pi)


def _sign(rng: np.random.Generator) -> float:
    return 1.0 if rng.uniform() < 0.5 else -1.0


def sample_pose_noise(
    rng: np.random.Generator, max_translation: float, max_rotation_rad: float
) -> np.ndarray:
    """The paper's noise (dx, dy, dyaw): |t| ~ U(0, max) in a uniform direction, dyaw ~ U(-max, max).

    The training and evaluation stream: three draws (length, direction, rotation).
    """
    length = rng.uniform(0.0, max_translation)
    direction = _direction(rng)
    return _noise(length, direction, rng.uniform(-max_rotation_rad, max_rotation_rad))


def sample_pose_noise_signed(rng: np.random.Generator, max_translation: float, max_rotation_deg: float) -> np.ndarray:
    """The paper's noise (dx, dy, dyaw) with the rotation drawn as a magnitude U(0, max_rotation_deg) and a sign.

    Same distribution as :func:`sample_pose_noise`, in the draw order of the synthetic sets' published
    guesses (``synth.export.pose_guess``): length, direction, magnitude in degrees, sign.
    """
    length = rng.uniform(0.0, max_translation)
    direction = _direction(rng)
    dyaw = math.radians(rng.uniform(0.0, max_rotation_deg)) * _sign(rng)
    return _noise(length, direction, dyaw)


def fixed_pose_noise(rng: np.random.Generator, translation: float, rotation_rad: float) -> np.ndarray:
    """Noise of fixed size (the paper's Figure 5): |t| = translation in a random direction, dyaw = +-rotation."""
    direction = _direction(rng)
    return _noise(translation, direction, _sign(rng) * rotation_rad)


def units_per_metre_at(camera_height: Optional[float]) -> float:
    """Camera-height units per metre; the default height where ``camera_height`` is unknown (None, NaN, <= 0)."""
    h = camera_height
    return 1.0 / (h if (h is not None and math.isfinite(h) and h > 0) else DEFAULT_CAMERA_HEIGHT_M)


def units_per_metre(rec: PairRecord) -> float:
    return units_per_metre_at(rec.camera_height)


def add_pose_noise(rec: PairRecord, noise_units: np.ndarray) -> PairRecord:
    out = rec.copy()
    out.pose_guess = pose2d.add_delta(np.asarray(rec.pose, dtype=np.float64), np.asarray(noise_units, dtype=np.float64))
    return out


def photometric_jitter(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    img = image.astype(np.float32) / 255.0
    if cfg.saturation > 0:
        grey = img @ np.array([0.299, 0.587, 0.114], np.float32)
        s = 1.0 + rng.uniform(-cfg.saturation, cfg.saturation)
        img = grey[..., None] + s * (img - grey[..., None])
    if cfg.contrast > 0:
        c = 1.0 + rng.uniform(-cfg.contrast, cfg.contrast)
        img = (img - img.mean()) * c + img.mean()
    if cfg.brightness > 0:
        img = img + rng.uniform(-cfg.brightness, cfg.brightness) * 0.5
    img = np.clip(img, 0.0, 1.0)
    if cfg.gamma > 0:
        img = img ** float(math.exp(rng.uniform(-cfg.gamma, cfg.gamma)))
    lo, hi = cfg.exposure_stops
    # drawn only when on, so configs without it keep their draws bit for bit; when on, it takes a number from
    # the jitter's generator, so the second view's jitter is drawn anew (from the same distributions)
    if lo != 0.0 or hi != 0.0:
        img = np.clip(img * float(2.0 ** (rng.uniform(lo, hi) / 2.2)), 0.0, 1.0)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def appearance_on(cfg: AugmentConfig) -> bool:
    return any(p > 0 for p in (cfg.sun_patch_probability, cfg.highlight_probability, cfg.camera_tone_probability,
                               cfg.seam_probability, cfg.sensor_probability))


# the appearance steps in their order, each with a generator of its own per image, so that
# switching one off or a step drawing more numbers does not change what the others draw
_LOOK_STEPS = ("sun_patch", "highlight", "camera_tone", "seam", "sensor")


_LOOK = {
    "sun_patch": lambda img, floor, g: appearance.sun_patches(img, floor, g),
    "highlight": lambda img, floor, g: appearance.blown_highlights(img, g),
    "camera_tone": lambda img, floor, g: appearance.camera_tone(img, g),
    "seam": lambda img, floor, g: appearance.stitch_seam(img, g),
    "sensor": lambda img, floor, g: appearance.sensor(img, g),
}


def _look(image: np.ndarray, floor: np.ndarray, steps: tuple, seeds: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    """The appearance ``steps`` (a subset of _LOOK_STEPS, in that order) on one uint8 image, each step with
    its own seed and probability; ``floor`` is the image's visible layout (its camera's frame)."""
    img = image.astype(np.float32) / 255.0
    for name, seed in zip(_LOOK_STEPS, seeds):
        if name not in steps:
            continue
        g = np.random.default_rng(int(seed))
        if g.uniform() < getattr(cfg, f"{name}_probability"):
            img = _LOOK[name](img, floor, g)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def augment_record(rec: PairRecord, cfg: AugmentConfig, rng: np.random.Generator) -> PairRecord:
    """All enabled augmentations in a fixed order, drawing from ``rng`` (seed it per sample)."""
    # draw every random number up front, in a fixed order, so switching one
    # augmentation off does not change the draws of the others
    swap = rng.uniform() < cfg.swap_probability
    flip = rng.uniform() < cfg.mirror_probability
    ka = int(rng.integers(0, rec.anchor_rgb.shape[1]))
    kb = int(rng.integers(0, rec.secondary_rgb.shape[1]))
    noisy = rng.uniform() < cfg.noise_probability
    noise = sample_pose_noise(rng, cfg.noise_translation_m, math.radians(cfg.noise_rotation_deg))
    photo_seed = int(rng.integers(0, 2**31 - 1))
    # drawn last and only when on, so configs without it keep their draws bit for bit
    look_seed = int(rng.integers(0, 2**31 - 1)) if appearance_on(cfg) else None

    out = rec
    if swap:
        out = swap_anchor(out)
    if flip:
        out = mirror(out)
    if cfg.roll_anchor:
        out = roll_anchor(out, ka)
    if cfg.roll_secondary:
        out = roll_secondary(out, kb)
    if cfg.pose_noise and noisy:
        scale = units_per_metre(out)
        out = add_pose_noise(out, noise * np.array([scale, scale, 1.0]))
    elif cfg.pose_noise:
        out = out.copy()
        out.pose_guess = np.asarray(out.pose, dtype=np.float64).copy()
    if look_seed is not None:
        seeds = np.random.default_rng(look_seed).integers(0, 2**31 - 1, size=(2, len(_LOOK_STEPS)))
        out = out if out is not rec else rec.copy()
        # scene light first (it is in the room), the camera's own changes after the jitter
        scene = ("sun_patch", "highlight")
        out.anchor_rgb = _look(out.anchor_rgb, out.layout_anchor, scene, seeds[0], cfg)
        out.secondary_rgb = _look(out.secondary_rgb, out.layout_secondary, scene, seeds[1], cfg)
    if cfg.photometric:
        prng = np.random.default_rng(photo_seed)
        out = out if out is not rec else rec.copy()
        out.anchor_rgb = photometric_jitter(out.anchor_rgb, prng, cfg)
        out.secondary_rgb = photometric_jitter(out.secondary_rgb, prng, cfg)
    if look_seed is not None:
        camera = ("camera_tone", "seam", "sensor")
        out.anchor_rgb = _look(out.anchor_rgb, out.layout_anchor, camera, seeds[0], cfg)
        out.secondary_rgb = _look(out.secondary_rgb, out.layout_secondary, camera, seeds[1], cfg)
    return out
