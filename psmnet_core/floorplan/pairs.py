"""Which panoramas of a tour are paired for the two-view estimator.

A pair (a, b), a before b in capture order (a is the anchor), is kept when the guessed positions lie
within ``max_distance_m`` of each other and, with ``same_room``, when both panoramas carry the same
true room label (ZInD's complete room; a tour JSONL's ``room_true.id``). Each unordered pair is listed
once. ``max_pairs`` keeps the nearest pairs (by guessed distance) to bound the run time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from .tour import Tour


@dataclass(frozen=True)
class PairingConfig:
    max_distance_m: float = 6.0  # the estimator's top-down view reaches about 5.7 camera heights
    same_room: bool = False
    max_pairs: Optional[int] = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_distance_m) and self.max_distance_m > 0):
            raise ValueError(f"pairing: max_distance_m must be > 0, got {self.max_distance_m}")
        if self.max_pairs is not None and self.max_pairs < 0:
            raise ValueError(f"pairing: max_pairs must be >= 0, got {self.max_pairs}")


def pair_distance(tour: Tour, a: int, b: int, cfg: PairingConfig = PairingConfig()) -> Optional[float]:
    """The guessed distance of panoramas a and b when the rule pairs them, else None."""
    g_a, g_b = tour.panos[a].pose_guess, tour.panos[b].pose_guess
    d = float(np.hypot(g_b[0] - g_a[0], g_b[1] - g_a[1]))
    if d > cfg.max_distance_m:
        return None
    if cfg.same_room:
        ra, rb = tour.panos[a].room_true, tour.panos[b].room_true
        if ra is None or ra != rb:
            return None
    return d


def select_pairs(tour: Tour, cfg: PairingConfig = PairingConfig()) -> List[Tuple[int, int]]:
    """Index pairs (a, b) with a < b, sorted by a then b."""
    out = []
    for a in range(len(tour)):
        for b in range(a + 1, len(tour)):
            d = pair_distance(tour, a, b, cfg)
            if d is not None:
                out.append((d, a, b))
    if cfg.max_pairs is not None:
        out = sorted(out)[: cfg.max_pairs]
    return sorted((a, b) for _, a, b in out)
