"""The result of estimating one panorama pair: what the inference API returns and the node publishes."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np


@dataclass(frozen=True)
class TranslationCandidate:
    """One place the wide translation search registered B at (psmnet_core.pose.pose_align.search_translation):
    the pose (3,) in metres and radians (the yaw held at the estimate's), its (3, 3) covariance in metres^2 /
    rad^2 (the translation block the registration's, the yaw the estimate's) and the registration score."""

    pose: np.ndarray
    covariance: np.ndarray
    score: float


@dataclass
class PairEstimate:
    """Refined pose and joint layout of one (anchor, secondary) pair, in metres (CONVENTIONS 3-4).

    pose:        (3,) x, y in metres, yaw in radians: B's pano frame in A's, wrapped to (-pi, pi].
    covariance:  (3, 3) over (x, y, yaw), metres^2 / rad^2.
    layout:      (N, 2) joint visible layout in A's frame, metres, CCW, no repeated vertex;
                 shape (0, 2) when none could be extracted, with ``layout_error`` saying why.
    topdown_prob:(S, S) probability of floor in the anchor top-down view (CONVENTIONS 5); with two-way
                 fusion the layout comes from a wider canvas and can reach past this view.
    timing_ms:   per-stage wall-clock times in milliseconds.
    refinement:  when the geometric alignment ran: method used ("align" or "sp2"), reliable, score, reason.
    translation_candidates: with ``PSMNetEstimator(translation_search_m=...)``, where the registration was not
                 reliable: the reliable registrations of a wider search, best score first (TranslationCandidate);
                 with ``translation_search_registered`` also where it was, the registration's own fit first.
    """

    pose: np.ndarray
    covariance: np.ndarray
    layout: np.ndarray
    topdown_prob: np.ndarray
    timing_ms: Dict[str, float] = field(default_factory=dict)
    layout_error: Optional[str] = None
    camera_height: float = 1.0
    refinement: Optional[Dict[str, Any]] = None  # how the pose was refined, when a refinement step ran
    translation_candidates: List["TranslationCandidate"] = field(default_factory=list)

    def to_json(self, pair_id: str) -> dict:
        """The batch-inference output line of CONVENTIONS section 7."""
        out = {
            "id": pair_id,
            "pose": {"x": float(self.pose[0]), "y": float(self.pose[1]), "yaw": float(self.pose[2])},
            "pose_covariance": [[float(v) for v in row] for row in np.asarray(self.covariance)],
            "layout": [[float(x), float(y)] for x, y in np.asarray(self.layout).reshape(-1, 2)],
            "timing_ms": {k: float(v) for k, v in self.timing_ms.items()},
        }
        if self.layout_error:
            out["layout_error"] = self.layout_error
        if self.refinement is not None:
            # a report number that does not exist (no score when the registration found no boundary) is null:
            # strict JSON has no NaN
            out["pose_refinement"] = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                      for k, v in self.refinement.items()}
        return out
