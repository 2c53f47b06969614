"""Translation candidates checked against the tour's pose graph (docs/floorplan.md, "Translation search").

Where the estimator's boundary registration fails, a pair gives its yaw alone, and a room whose pairs all
fail hangs off the rest of the tour by odometry: one drifted step across a door leaves the whole room (or
every room after it) off by that step's error. The estimator's wide search
(``PSMNetEstimator(translation_search_m=...)``) registers such a pair from a grid of starts and returns every
reliable fit; in a room of similar walls several are wrong. The graph knows how far each pair's relative
pose can be off: the pass without the candidates gives it, with its covariance. A candidate is taken when it
lies within ``gate`` (a squared Mahalanobis distance over the translation) of that relative pose, the best
score of those that do; the pair then measures that translation, and the graph is solved again.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import gtsam
import numpy as np

from ..geometry import pose2d
from .graph import GraphConfig, PairMeasurement, _pose2, build_graph
from .tour import DriftModel


@dataclass(frozen=True)
class CandidateConfig:
    # squared Mahalanobis distance (2 dof) of a candidate's translation from the first pass's relative
    # translation, under both covariances: a right fit lies beyond 16 with probability 3e-4 (chosen on synthetic
    # tours 20-39, docs/floorplan.md)
    gate: float = 16.0
    sigma_floor_m: float = 0.05  # added to the two covariances' sum in the gate
    # added (as a variance) to a taken candidate's translation sigmas: a fit found by searching is less sure
    # than its registration's covariance says (other fits lay near)
    covariance_floor_m: float = 0.0
    # least registration score of a taken candidate. The search returns the reliable fits (AlignConfig.min_score,
    # 0.5), but a fit found among many starts is more often a wrong one that happens to score: at 0.5 the ZInD
    # tour took three, two of them wrong (docs/floorplan.md, "Translation search")
    min_score: float = 0.6
    # a registered pair is ambiguous when the search around it (``PSMNetEstimator(translation_search_registered=
    # True)``) found another fit farther than ``ambiguous_distance_m`` from its own that scores at least its own
    # score minus ``ambiguous_margin`` (and ``min_score``): in a room of similar walls the registration then
    # picked one of two near-equal places. Such a pair gives its yaw alone in the first pass and takes the gated
    # candidate like a failed one, its own fit among them (None: off, registered pairs are trusted as they are;
    # measured and left off, docs/floorplan.md)
    ambiguous_margin: Optional[float] = None
    ambiguous_distance_m: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gate) and self.gate > 0):
            raise ValueError(f"candidates: gate must be > 0, got {self.gate}")
        if not -1.0 <= self.min_score <= 1.0:
            raise ValueError(f"candidates: min_score must be in [-1, 1], got {self.min_score}")
        if self.ambiguous_margin is not None and not (math.isfinite(self.ambiguous_margin)
                                                      and 0.0 <= self.ambiguous_margin <= 2.0):
            raise ValueError(f"candidates: ambiguous_margin must be in [0, 2] or None, got {self.ambiguous_margin}")
        for name in ("sigma_floor_m", "covariance_floor_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"candidates: {name} must be finite and >= 0, got {v}")
        if not (math.isfinite(self.ambiguous_distance_m) and self.ambiguous_distance_m > 0):
            raise ValueError(f"candidates: ambiguous_distance_m must be finite and > 0 (a fit at the pair's own place is "
                             f"the same fit), got {self.ambiguous_distance_m}")


def relative_translation_covariances(guesses: np.ndarray, measurements: Sequence[PairMeasurement],
                                     poses: np.ndarray, pairs: Sequence[Tuple[int, int]],
                                     drift: DriftModel = DriftModel(), cfg: GraphConfig = GraphConfig()) -> List[np.ndarray]:
    """The (2, 2) covariance, in A's frame, of B's position relative to A at the graph's solution ``poses``
    (N, 3), for each (a, b) of ``pairs``: from the joint marginal of the two poses (the graph rebuilt as
    ``optimise_tour`` builds it, linearised at ``poses``)."""
    graph, _, _ = build_graph(np.asarray(guesses, np.float64).reshape(-1, 3), measurements, drift, cfg)
    values = gtsam.Values()
    for k, p in enumerate(np.asarray(poses, np.float64).reshape(-1, 3)):
        values.insert(k, _pose2(p))
    marginals = gtsam.Marginals(graph, values)
    out = []
    for a, b in pairs:
        joint = marginals.jointMarginalCovariance(gtsam.KeyVector([a, b])).fullMatrix()
        rel = values.atPose2(a).between(values.atPose2(b))
        # A perturbed by d_a and B by d_b (each in its own frame) move the relative pose by d_b - Ad(rel^-1) d_a,
        # in B's frame; its translation block is then turned into A's frame
        jac = np.hstack([-rel.inverse().AdjointMap(), np.eye(3)])
        cov_b = jac @ joint @ jac.T
        rot = pose2d.rot2(np.float64(rel.theta()))
        out.append(rot @ cov_b[:2, :2] @ rot.T)
    return out


def choose_candidate(m: PairMeasurement, relative: np.ndarray, relative_cov: np.ndarray,
                     cfg: CandidateConfig = CandidateConfig()) -> Optional[PairMeasurement]:
    """``m`` measuring its best-scoring candidate inside the gate around the graph's relative pose ``relative``
    (B in A, (3,)) with its translation covariance ``relative_cov`` (2, 2; A's frame), or None when none lies
    inside (or the pair's translation was registered, or it has no candidates). The yaw stays the pair's."""
    if not _searched(m):
        return None
    floor = np.eye(2) * cfg.sigma_floor_m ** 2
    best = None
    for c in m.candidates:
        if c.score < cfg.min_score:
            continue
        d = np.asarray(c.pose, np.float64)[:2] - np.asarray(relative, np.float64)[:2]
        cov_c = np.asarray(c.covariance, np.float64)[:2, :2]
        if d @ np.linalg.solve(relative_cov + cov_c + floor, d) <= cfg.gate and (best is None or c.score > best.score):
            best = c
    if best is None:
        return None
    pose = np.asarray(m.pose, np.float64).copy()
    pose[:2] = best.pose[:2]
    cov = np.asarray(m.covariance, np.float64).copy()
    cov[:2, :] = cov[:, :2] = 0.0
    cov[:2, :2] = np.asarray(best.covariance, np.float64)[:2, :2] + np.eye(2) * cfg.covariance_floor_m ** 2
    return dataclasses.replace(m, pose=pose, covariance=cov, translation_registered=True, from_search=True)


OWN_FIT_TOLERANCE_M = 1e-3  # a registered pair's first candidate is its own fit when it lies this near its pose


def is_ambiguous(m: PairMeasurement, cfg: CandidateConfig = CandidateConfig()) -> bool:
    """Whether a registered pair's search found a near-equal fit elsewhere (``CandidateConfig.ambiguous_margin``).
    Its candidates start with its own fit (the estimator's ``translation_search_registered``); a pair whose first
    candidate is not at its pose, or whose own fit scores below ``min_score`` (the gate could not take it back),
    is not ambiguous: it stays as registered."""
    if cfg.ambiguous_margin is None or not m.translation_registered or len(m.candidates) < 2:
        return False
    own = m.candidates[0]
    t_own = np.asarray(own.pose, np.float64)[:2]
    if np.hypot(*(t_own - np.asarray(m.pose, np.float64)[:2])) > OWN_FIT_TOLERANCE_M or own.score < cfg.min_score:
        return False
    return any(c.score >= max(own.score - cfg.ambiguous_margin, cfg.min_score)
               and np.hypot(*(np.asarray(c.pose, np.float64)[:2] - t_own)) > cfg.ambiguous_distance_m
               for c in m.candidates[1:])


def demote_ambiguous(measurements: Sequence[PairMeasurement],
                     cfg: CandidateConfig = CandidateConfig()) -> Tuple[List[PairMeasurement], List[int]]:
    """The measurements with each ambiguous registered pair (``is_ambiguous``) giving its yaw alone, its
    candidates (its own fit among them) kept for ``choose_candidates``, and the indices of those pairs."""
    out, changed = list(measurements), []
    for i, m in enumerate(measurements):
        if is_ambiguous(m, cfg):
            out[i] = dataclasses.replace(m, translation_registered=False)
            changed.append(i)
    return out, changed


def _searched(m: PairMeasurement) -> bool:
    """A pair with search fits to choose among: its registration failed and the estimator searched wider."""
    return bool(m.candidates) and not m.translation_registered


def choose_candidates(guesses: np.ndarray, measurements: Sequence[PairMeasurement], poses: np.ndarray,
                      drift: DriftModel = DriftModel(), graph_cfg: GraphConfig = GraphConfig(),
                      cfg: CandidateConfig = CandidateConfig(),
                      among: Optional[Sequence[int]] = None) -> Tuple[List[PairMeasurement], List[int]]:
    """The measurements with each candidate-bearing pair's translation replaced by its best candidate inside
    the gate around the graph's solution ``poses`` (N, 3; solved without those candidates), and the indices of
    the pairs changed. ``among``: only these pairs (None: all; the node, a new keyframe's). A pair whose
    translation was registered, or whose candidates all lie outside the gate, is kept as it is."""
    todo = [i for i in (range(len(measurements)) if among is None else among) if _searched(measurements[i])]
    out = list(measurements)
    if not todo:
        return out, []
    covs = relative_translation_covariances(guesses, measurements, poses,
                                            [(measurements[i].a, measurements[i].b) for i in todo], drift, graph_cfg)
    changed = []
    for i, cov_rel in zip(todo, covs):
        m = measurements[i]
        chosen = choose_candidate(m, pose2d.compose(pose2d.invert(poses[m.a]), poses[m.b]), cov_rel, cfg)
        if chosen is not None:
            out[i] = chosen
            changed.append(i)
    return out, changed
