"""The tour's pose graph, solved with GTSAM (docs/floorplan.md, "The pose graph").

Variables: one ``Pose2(x, y, theta)`` per panorama, the pano frame in the map frame. Factors:

- a prior on the first pose at its guess, tight enough to fix the gauge;
- odometry: ``BetweenFactorPose2`` between consecutive panoramas, measured by the guessed step,
  sigmas from :meth:`tour.DriftModel.step_sigmas` (plain Gaussian);
- one ``BetweenFactorPose2`` per pair estimate, measured by the estimator's pose, noise from its
  covariance (plus a variance floor), wrapped in a robust kernel (Huber or Cauchy).

CONVENTIONS 3 gives a pair's pose as B's frame written in A's frame, p_A = R(yaw) p_B + t, which is
exactly GTSAM's ``pose_A.between(pose_B)`` for poses in one map frame; no conversion is needed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, List, Optional, Sequence, Tuple

import gtsam
import numpy as np

from ..geometry import pose2d
from .tour import DriftModel

ROBUST_KERNELS = ("huber", "cauchy")


@dataclass
class PairMeasurement:
    """One pair estimate: B's pose in A's frame (m, rad), its 3x3 covariance over (x, y, yaw) in A's frame,
    and the joint layout (N, 2) in A's frame, metres, CCW ((0, 2) when none)."""

    a: int
    b: int
    pose: np.ndarray
    covariance: np.ndarray
    layout: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    # False where the estimator's boundary registration failed: the translation is then SP2's, which barely
    # moves the guess (docs/pose_align.md), and the graph takes the pair's yaw alone (GraphConfig)
    translation_registered: bool = True
    # where the registration failed and the estimator searched wider: the reliable fits it found, best score
    # first (psmnet_core.estimate.TranslationCandidate); psmnet_core.floorplan.candidates chooses among them
    candidates: Tuple[Any, ...] = ()
    from_search: bool = False  # the translation is a chosen candidate's


@dataclass(frozen=True)
class GraphConfig:
    robust: str = "huber"
    # Huber's 1.345 keeps 95 % efficiency on Gaussian residuals; a whitened residual r gets weight k / r beyond it
    robust_k: float = 1.345
    # variance floor added to every pair covariance: the network's Laplace scales can be over-confident
    pair_sigma_floor_m: float = 0.05
    pair_sigma_floor_deg: float = 1.0
    # a pair whose translation the registration did not give (translation_registered False) constrains the
    # yaw only: its translation sigma is set to this (0: its covariance as given). Its translation is about
    # the guess's, and taken at the network's confidence it held the odometry's drift in place
    # (docs/floorplan.md, "Yaw-only pairs")
    unregistered_translation_sigma_m: float = 10.0
    prior_sigma: float = 1e-6  # the first pose is held at its guess
    down_weight_threshold: float = 0.5
    max_iterations: int = 100

    def __post_init__(self) -> None:
        if self.robust not in ROBUST_KERNELS:
            raise ValueError(f"graph: robust must be one of {ROBUST_KERNELS}, got {self.robust!r}")
        for name in ("robust_k", "prior_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"graph: {name} must be > 0, got {v}")
        for name in ("pair_sigma_floor_m", "pair_sigma_floor_deg", "unregistered_translation_sigma_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"graph: {name} must be >= 0, got {v}")


@dataclass
class PairFactorReport:
    """A pair factor at the solution: its residual in sigmas and the robust kernel's weight there."""

    index: int  # into the measurements given to optimise_tour
    a: int
    b: int
    whitened_error: float
    weight: float
    down_weighted: bool


@dataclass
class GraphResult:
    poses: np.ndarray  # (N, 3) optimised, map frame
    initial: np.ndarray  # (N, 3) the guesses it started from
    pairs: List[PairFactorReport]
    iterations: int
    error_initial: float  # the graph's total (robust) error at the guesses and at the solution
    error_final: float

    @property
    def down_weighted(self) -> List[PairFactorReport]:
        return [p for p in self.pairs if p.down_weighted]


def _pose2(p: Sequence[float]) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def pair_noise_covariance(m: PairMeasurement, cfg: GraphConfig) -> np.ndarray:
    """The covariance of the pair factor's error, which GTSAM takes in the measured pose's (B's) frame:
    the estimator's covariance is over A's axes, so its x-y block is rotated by -yaw; then the floor. A pair
    without a registered translation gets ``unregistered_translation_sigma_m`` for it."""
    cov = np.asarray(m.covariance, np.float64).reshape(3, 3)
    if not np.all(np.isfinite(cov)):
        raise ValueError(f"pair ({m.a}, {m.b}): covariance is not finite")
    cov = 0.5 * (cov + cov.T)
    if not m.translation_registered and cfg.unregistered_translation_sigma_m > 0:
        cov[:2, :] = cov[:, :2] = 0.0
        cov[0, 0] = cov[1, 1] = cfg.unregistered_translation_sigma_m ** 2
    j = np.eye(3)
    j[:2, :2] = pose2d.rot2(np.float64(m.pose[2])).T
    cov = j @ cov @ j.T
    cov = cov + np.diag([cfg.pair_sigma_floor_m ** 2] * 2 + [math.radians(cfg.pair_sigma_floor_deg) ** 2])
    if np.min(np.linalg.eigvalsh(cov)) <= 0:
        raise ValueError(f"pair ({m.a}, {m.b}): covariance is not positive definite (and no floor was set)")
    return cov


def robust_kernel(cfg: GraphConfig) -> Any:
    """The pair factors' robust kernel (Huber or Cauchy at ``robust_k`` sigmas)."""
    return (gtsam.noiseModel.mEstimator.Huber.Create(cfg.robust_k) if cfg.robust == "huber"
            else gtsam.noiseModel.mEstimator.Cauchy.Create(cfg.robust_k))


def prior_factor(key: int, guess: Sequence[float], cfg: GraphConfig) -> Any:
    """The gauge: the first pose held at its guess."""
    return gtsam.PriorFactorPose2(key, _pose2(guess), gtsam.noiseModel.Isotropic.Sigma(3, cfg.prior_sigma))


def odometry_factor(key_a: int, key_b: int, guess_a: Sequence[float], guess_b: Sequence[float],
                    drift: DriftModel) -> Any:
    """Odometry between consecutive panoramas: measured by the guessed step, plain Gaussian noise of the drift model."""
    step = pose2d.compose(pose2d.invert(np.asarray(guess_a, np.float64)), np.asarray(guess_b, np.float64))
    noise = gtsam.noiseModel.Diagonal.Sigmas(drift.step_sigmas(step))
    return gtsam.BetweenFactorPose2(key_a, key_b, _pose2(step), noise)


def pair_factor(m: PairMeasurement, cfg: GraphConfig, kernel: Any) -> Tuple[Any, Any]:
    """(the robust pair factor, its base Gaussian noise) of one pair estimate."""
    base = gtsam.noiseModel.Gaussian.Covariance(pair_noise_covariance(m, cfg))
    factor = gtsam.BetweenFactorPose2(m.a, m.b, _pose2(m.pose), gtsam.noiseModel.Robust.Create(kernel, base))
    return factor, base


def pair_report(index: int, m: PairMeasurement, factor: Any, base: Any, kernel: Any, values: Any,
                cfg: GraphConfig) -> PairFactorReport:
    """A pair factor at ``values``: its residual in sigmas and the kernel's weight there."""
    # the kernel's weight is a function of the Mahalanobis norm of the residual under the base noise
    r = float(np.linalg.norm(base.whiten(factor.unwhitenedError(values))))
    w = float(kernel.weight(r))
    return PairFactorReport(index, m.a, m.b, r, w, w < cfg.down_weight_threshold)


def build_graph(guesses: np.ndarray, measurements: Sequence[PairMeasurement], drift: DriftModel = DriftModel(),
                cfg: GraphConfig = GraphConfig()) -> Tuple[Any, Any, List[Tuple[Any, Any]]]:
    """The tour's factor graph (the prior, the odometry, one robust factor per pair), the kernel and each pair's
    (factor, base noise): ``optimise_tour``'s graph, and the one its marginals are taken from (candidates.py)."""
    n = len(guesses)
    if n == 0:
        raise ValueError("pose graph: the tour has no panoramas")
    graph = gtsam.NonlinearFactorGraph()
    graph.add(prior_factor(0, guesses[0], cfg))
    for k in range(1, n):
        graph.add(odometry_factor(k - 1, k, guesses[k - 1], guesses[k], drift))
    kernel = robust_kernel(cfg)
    pair_factors = []
    for m in measurements:
        if not (0 <= m.a < n and 0 <= m.b < n) or m.a == m.b:
            raise ValueError(f"pose graph: pair ({m.a}, {m.b}) does not name two panoramas of {n}")
        factor, base = pair_factor(m, cfg, kernel)
        graph.add(factor)
        pair_factors.append((factor, base))
    return graph, kernel, pair_factors


def optimise_tour(guesses: np.ndarray, measurements: Sequence[PairMeasurement], drift: DriftModel = DriftModel(),
                  cfg: GraphConfig = GraphConfig()) -> GraphResult:
    """Optimise the poses (N, 3) of a tour from its guesses (also the initial values) and pair estimates."""
    guesses = np.asarray(guesses, np.float64).reshape(-1, 3)
    n = len(guesses)
    graph, kernel, pair_factors = build_graph(guesses, measurements, drift, cfg)
    initial = gtsam.Values()
    for k in range(n):
        initial.insert(k, _pose2(guesses[k]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    values = optimizer.optimize()
    poses = np.array([[values.atPose2(k).x(), values.atPose2(k).y(), values.atPose2(k).theta()] for k in range(n)])
    reports = [pair_report(i, m, factor, base, kernel, values, cfg)
               for i, ((factor, base), m) in enumerate(zip(pair_factors, measurements))]
    return GraphResult(poses, guesses.copy(), reports, int(optimizer.iterations()), float(graph.error(initial)),
                       float(graph.error(values)))


def measurement_from_truth(true_poses: np.ndarray, a: int, b: int, sigma_m: float = 1e-3, sigma_rad: float = 1e-3,
                           layout: Optional[np.ndarray] = None) -> PairMeasurement:
    """An exact pair measurement from true poses (tests, and what a perfect estimator would say)."""
    rel = pose2d.compose(pose2d.invert(np.asarray(true_poses[a], np.float64)), np.asarray(true_poses[b], np.float64))
    cov = np.diag([sigma_m ** 2, sigma_m ** 2, sigma_rad ** 2])
    return PairMeasurement(a, b, rel, cov, np.zeros((0, 2)) if layout is None else np.asarray(layout, np.float64))
