"""One fixed look for a whole synthetic "building" that the generator and the training never produce.

What it is for: measuring adaptation to a user's building (docs/adapt.md) on synthetic pairs whose
truth is known, but whose appearance lies outside what the shipped models were trained on. Every
panorama of the building gets the same look, as every room of one real home shares its paint, its
floors, its light and its camera:

- the hues turned by ``hue_deg`` around the colour wheel (wood floors turn teal or violet, white
  walls stay white): surface colours the generator's palettes do not hold;
- a white balance the photometric jitter never reaches (tungsten light by default: red up, blue down);
- a flatter tone curve (``gamma`` > 1 lifts the shadows);
- the stronger JPEG compression of a cheap camera.

The labels do not change: nothing here moves a wall or the floor. It is deterministic: the same image
and look give the same bytes.

    look = BuildingLook()                      # the measured default
    out = apply_building_look(rgb_uint8, look)
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Tuple

import cv2
import numpy as np

from ..atomic_io import atomic_write_bytes, atomic_write_text
from ..image_decode import read_image_file
from .export import encode_jpeg


@dataclass(frozen=True)
class BuildingLook:
    hue_deg: float = 120.0  # turn of every hue, degrees
    white_balance: Tuple[float, float, float] = (1.18, 1.0, 0.78)  # per-channel gains (R, G, B)
    gamma: float = 1.3  # exponent 1 / gamma on [0, 1]: > 1 lifts the shadows
    jpeg_quality: int = 45  # 0: no JPEG round trip

    def __post_init__(self) -> None:
        if len(self.white_balance) != 3 or min(self.white_balance) <= 0:
            raise ValueError(f"BuildingLook: white_balance must be three positive gains, got {self.white_balance}")
        if self.gamma <= 0:
            raise ValueError(f"BuildingLook: gamma must be positive, got {self.gamma}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ValueError(f"BuildingLook: jpeg_quality must be in [0, 100], got {self.jpeg_quality}")

    def to_dict(self) -> dict:
        return asdict(self)


def rotate_hue(rgb: np.ndarray, degrees: float) -> np.ndarray:
    """uint8 RGB (H, W, 3) with every hue turned by ``degrees`` (saturation and value kept; OpenCV's full-range
    HSV, whose 8-bit hue runs over [0, 256) for the whole circle)."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV_FULL)  # hue over [0, 256) for the full circle
    shift = int(round(degrees / 360.0 * 256.0)) % 256
    hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + shift) % 256).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)


def apply_building_look(rgb: np.ndarray, look: BuildingLook = BuildingLook()) -> np.ndarray:
    """The look applied to a uint8 RGB panorama (H, W, 3); a uint8 RGB panorama of the same shape."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"apply_building_look: expected a uint8 (H, W, 3) RGB image, got "
                         f"{getattr(rgb, 'dtype', type(rgb).__name__)} {getattr(rgb, 'shape', '')}")
    out = rotate_hue(rgb, look.hue_deg) if look.hue_deg % 360.0 else rgb.copy()
    x = out.astype(np.float32) / 255.0
    x = np.clip(x * np.asarray(look.white_balance, np.float32), 0.0, 1.0)
    if look.gamma != 1.0:
        x = np.power(x, 1.0 / look.gamma)
    out = np.round(x * 255.0).astype(np.uint8)
    if look.jpeg_quality:
        buf = np.frombuffer(encode_jpeg(out, look.jpeg_quality), np.uint8)
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def write_building(src: Path | str, dst: Path | str, look: BuildingLook = BuildingLook(),
                   jpeg_quality: int = 95) -> int:
    """A copy of a synthetic pair set (``psmnet-synth``'s pairs.jsonl, ground_truth.jsonl and images/) in
    ``dst`` with every image in the look (JPEG files at ``jpeg_quality``, others in their own format); the
    truth files are copied as they are, and ``look.json`` records the look. Each file is written atomically. Returns the number of images."""
    src, dst = Path(src), Path(dst)
    if dst.resolve() == src.resolve():
        raise ValueError(f"write_building: the copy {dst} would overwrite its source; give another folder")
    pairs = src / "pairs.jsonl"
    if not pairs.is_file():
        raise FileNotFoundError(f"{src}: no pairs.jsonl (expected a psmnet-synth pair set)")
    names = []
    for n, line in enumerate(pairs.read_text().splitlines(), 1):
        if line.strip():
            rec = json.loads(line)
            try:
                names += [rec["anchor_image"], rec["secondary_image"]]
            except KeyError as exc:
                raise ValueError(f"{pairs}:{n}: no {exc.args[0]} field") from None
    for name in names:
        rgb = read_image_file(src / name, what=str(src / name))
        out = apply_building_look(rgb, look)
        if Path(name).suffix.lower() in (".jpg", ".jpeg"):
            data = encode_jpeg(out, jpeg_quality)
        else:  # the format the name says (PNG and the like: lossless)
            ok, buf = cv2.imencode(Path(name).suffix, np.ascontiguousarray(out[..., ::-1]))
            if not ok:
                raise ValueError(f"{src / name}: cannot write an image as {Path(name).suffix!r}")
            data = buf.tobytes()
        atomic_write_bytes(dst / name, data)
    for f in ("pairs.jsonl", "ground_truth.jsonl"):
        if (src / f).is_file():
            atomic_write_bytes(dst / f, (src / f).read_bytes())
    atomic_write_text(dst / "look.json", json.dumps({"source": str(src), "look": look.to_dict()}, indent=1) + "\n")
    return len(names)


__all__ = ("BuildingLook", "rotate_hue", "apply_building_look", "write_building")
