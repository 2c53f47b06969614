"""Settings of the synthetic scene generator (all lengths in metres)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Optional, Tuple

from .footprints import KINDS


@dataclass
class SynthConfig:
    # room shapes
    kinds: Tuple[str, ...] = KINDS
    kind_weights: Tuple[float, ...] = (0.3, 0.16, 0.07, 0.07, 0.07, 0.18, 0.15)
    angled_prob: float = 0.2  # share of rooms with non-Manhattan walls
    size_range: Tuple[float, float] = (2.2, 15.0)
    ceiling_height_range: Tuple[float, float] = (2.2, 3.2)
    camera_height_range: Tuple[float, float] = (1.2, 1.7)
    # clutter
    furniture_count_range: Tuple[int, int] = (0, 9)
    empty_room_prob: float = 0.35  # share of rooms with at most two pieces of furniture
    half_wall_prob: float = 0.25
    island_prob: float = 0.3  # for open-plan and large rooms
    # chance a room tries for a wide opening onto a space outside its layout (another room's).
    # Off by default: ZInD's layouts pass through most openings (the 'joined' and 'open_plan'
    # footprints build those), and training with 0.15 cost PSMNet 2 points on the real tour
    opening_prob: float = 0.0
    doorway_share: float = 0.6  # share of doors that stand open
    # camera pairs: target shares of the overlap strata High (> 0.9), Medium (0.5-0.9), Low (< 0.5)
    strata_probs: Tuple[float, float, float] = (0.3, 0.4, 0.3)
    max_position_tries: int = 40
    max_room_tries: int = 6
    wall_clearance: float = 0.45
    furniture_clearance: float = 0.3
    min_camera_distance: float = 0.7
    min_overlap: float = 0.05  # pairs must share some floor (their joint layout is one polygon)
    # appearance
    photometric: bool = True  # exposure / white balance / sensor noise / JPEG
    camera_mount: bool = True  # dark tripod blob at the bottom of the image
    jpeg_quality_range: Tuple[int, int] = (55, 95)
    noise_sigma_range: Tuple[float, float] = (0.002, 0.012)
    sun_prob: float = 0.45
    texel_m: Optional[float] = None  # texture resolution; None picks it from the image width

    def __post_init__(self) -> None:
        if len(self.kinds) != len(self.kind_weights):
            raise ValueError(f"SynthConfig: {len(self.kinds)} kinds but {len(self.kind_weights)} kind_weights")
        bad = [k for k in self.kinds if k not in KINDS]
        if bad:
            raise ValueError(f"SynthConfig: unknown room kinds {bad}; expected some of {KINDS}")
        lo, hi = self.camera_height_range
        if not 0 < lo <= hi < self.ceiling_height_range[0]:
            raise ValueError(f"SynthConfig: camera heights {self.camera_height_range} must be positive and below "
                             f"the lowest ceiling {self.ceiling_height_range[0]}")
        if len(self.strata_probs) != 3 or min(self.strata_probs) < 0 or sum(self.strata_probs) <= 0:
            raise ValueError(f"SynthConfig: strata_probs must be three non-negative weights, got {self.strata_probs}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SynthConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"SynthConfig: unknown fields {unknown}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)
