"""A tour's floor plan built while the tour is captured: keyframes, the pairs of each new keyframe, the pose
graph solved incrementally with GTSAM's iSAM2, rooms and an occupancy grid (docs/floorplan.md, "The node").

- :class:`KeyframeSelector`: a panorama becomes a keyframe when the camera has travelled ``distance_m`` or
  turned ``turn_deg`` (both summed over the poses offered since the last keyframe); the first is one.
  :func:`pose_at` gives a panorama its odometry pose from the samples around its stamp.
- :class:`IncrementalGraph`: the graph of ``graph.py`` (the same prior, odometry and robust pair factors, built
  by its functions), updated one keyframe at a time with iSAM2. Converged (:meth:`IncrementalGraph.refine`) it
  gives the poses that ``graph.optimise_tour`` gives for the same keyframes and pairs.
- :class:`IncrementalFloorplan`: the keyframes as a :class:`tour.Tour`, each new one paired with the earlier
  ones by ``pairs.py``'s rule and estimated by a ``measure`` callable (the signature of ``cli.Measure``), and
  the rooms of ``rooms.py`` through the current poses.
- :func:`occupancy_grid`: the rooms rasterised: floor 0, walls 100, unknown -1.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Callable, List, Optional, Sequence, Tuple

import cv2
import gtsam
import numpy as np

from ..geometry import pose2d
from .candidates import CandidateConfig, choose_candidates, demote_ambiguous
from .graph import (GraphConfig, GraphResult, PairMeasurement, odometry_factor, pair_factor, pair_noise_covariance,
                    pair_report, prior_factor, robust_kernel)
from .pairs import PairingConfig, pair_distance
from .rooms import Room, RoomConfig, build_rooms, room_layouts
from .tour import DriftModel, Tour, TourPano, relative_guess

# measure(tour, a, b, guess of b in a) -> PairMeasurement; a == b asks for the single view of panorama a
Measure = Callable[[Tour, int, int, np.ndarray], PairMeasurement]


# ------------------------------------------------------------------------------------------------ keyframes


@dataclass(frozen=True)
class KeyframeRule:
    distance_m: float = 1.0
    turn_deg: float = 30.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.distance_m) and self.distance_m >= 0):
            raise ValueError(f"keyframes: distance_m must be >= 0, got {self.distance_m}")
        if not (math.isfinite(self.turn_deg) and self.turn_deg >= 0):
            raise ValueError(f"keyframes: turn_deg must be >= 0, got {self.turn_deg}")


class KeyframeSelector:
    """Offer each panorama's odometry pose in capture order; :meth:`offer` says whether it is a keyframe,
    :meth:`accept` makes it one (a panorama that cannot be used, an unreadable image, is offered but not
    accepted, so the next panorama gets the keyframe).

    Distance and turn are summed over consecutive offered poses, so a camera that goes out and back, or turns
    on the spot, still makes keyframes. A rule of 0 m and 0 degrees makes every panorama a keyframe.
    """

    def __init__(self, rule: KeyframeRule = KeyframeRule()) -> None:
        self.rule = rule
        self._previous: Optional[np.ndarray] = None
        self.travelled_m = 0.0
        self.turned_rad = 0.0
        self.keyframes = 0

    def offer(self, pose: Sequence[float]) -> bool:
        pose = np.asarray(pose, np.float64).reshape(3)
        if self._previous is not None:
            self.travelled_m += float(np.hypot(*(pose[:2] - self._previous[:2])))
            self.turned_rad += abs(float(pose2d.wrap_angle(pose[2] - self._previous[2])))
        self._previous = pose
        if self.keyframes == 0:
            return True
        return (self.travelled_m >= self.rule.distance_m
                or math.degrees(self.turned_rad) >= self.rule.turn_deg)

    def accept(self) -> None:
        self.travelled_m, self.turned_rad = 0.0, 0.0
        self.keyframes += 1


def pose_at(stamps_ns: Sequence[int], poses: Sequence[np.ndarray], stamp_ns: int, max_gap_ns: int
            ) -> Optional[np.ndarray]:
    """The odometry pose at ``stamp_ns`` from samples sorted by stamp: interpolated (x, y linearly, yaw the short
    way) between the two samples around it when both lie within ``max_gap_ns``, else the nearer sample when it
    does, else None (no odometry for that time)."""
    i = bisect.bisect_left(stamps_ns, stamp_ns)
    before = i - 1 if i > 0 else None
    if i < len(stamps_ns) and stamps_ns[i] == stamp_ns:
        return np.asarray(poses[i], np.float64).copy()
    after = i if i < len(stamps_ns) else None
    near_b = before is not None and stamp_ns - stamps_ns[before] <= max_gap_ns
    near_a = after is not None and stamps_ns[after] - stamp_ns <= max_gap_ns
    if near_b and near_a:
        p0, p1 = np.asarray(poses[before], np.float64), np.asarray(poses[after], np.float64)
        f = (stamp_ns - stamps_ns[before]) / (stamps_ns[after] - stamps_ns[before])
        out = p0 + f * (p1 - p0)
        out[2] = pose2d.wrap_angle(p0[2] + f * pose2d.wrap_angle(p1[2] - p0[2]))
        return out
    if near_b or near_a:
        j = before if near_b and (not near_a or stamp_ns - stamps_ns[before] <= stamps_ns[after] - stamp_ns) else after
        return np.asarray(poses[j], np.float64).copy()
    return None


# ------------------------------------------------------------------------------------------------ iSAM2


@dataclass(frozen=True)
class IncrementalConfig:
    # iSAM2 relinearises a variable whose update exceeds this: small, so that refine() reaches the batch optimum
    # (at 0.01 it stopped 4 mm away on a 12-pose loop); the graphs of a tour are small enough
    relinearize_threshold: float = 1e-7
    refine_updates: int = 20  # at most this many extra iSAM2 updates per refine()
    refine_tolerance: float = 1e-9  # refine() stops when no pose moves more than this (m, rad)


def _xyyaw(values: Any, k: int) -> np.ndarray:
    p = values.atPose2(k)
    return np.array([p.x(), p.y(), p.theta()])


class IncrementalGraph:
    """The tour's pose graph, one keyframe at a time, solved with iSAM2.

    Key k is the k-th keyframe. Its odometry factor (to key k - 1) and its pair factors (to earlier keys) are
    added in one iSAM2 update; the new pose starts at the previous pose's estimate moved by the odometry step.
    """

    def __init__(self, drift: DriftModel = DriftModel(), cfg: GraphConfig = GraphConfig(),
                 inc: IncrementalConfig = IncrementalConfig()) -> None:
        self.drift, self.cfg, self.inc = drift, cfg, inc
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(inc.relinearize_threshold)
        params.relinearizeSkip = 1
        self.isam = gtsam.ISAM2(params)
        self.kernel = robust_kernel(cfg)
        self.guesses: List[np.ndarray] = []
        self.measurements: List[PairMeasurement] = []
        self._pair_factors: List[Tuple[Any, Any]] = []
        self._factor_index: List[int] = []  # each pair factor's index in iSAM2 (to replace it)
        self.updates = 0
        self._estimate: Optional[Any] = None

    def __len__(self) -> int:
        return len(self.guesses)

    def add_keyframe(self, guess: Sequence[float], measurements: Sequence[PairMeasurement] = ()) -> int:
        """Add the next pose (its odometry guess, map frame) with the pair estimates that end at it; its key."""
        guess = np.asarray(guess, np.float64).reshape(3)
        k = len(self.guesses)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if k == 0:
            graph.add(prior_factor(0, guess, self.cfg))
            start = guess
        else:
            graph.add(odometry_factor(k - 1, k, self.guesses[k - 1], guess, self.drift))
            step = pose2d.compose(pose2d.invert(self.guesses[k - 1]), guess)
            start = pose2d.compose(self.pose(k - 1), step)
        values.insert(k, gtsam.Pose2(*(float(v) for v in start)))
        new = []
        for m in measurements:
            if m.b != k or not 0 <= m.a < k:
                raise ValueError(f"incremental graph: pair ({m.a}, {m.b}) must join an earlier keyframe to the new "
                                 f"keyframe {k}")
            new.append((m, pair_factor(m, self.cfg, self.kernel)))
        for _, (factor, _) in new:
            graph.add(factor)
        indices = list(self.isam.update(graph, values).getNewFactorsIndices())
        self.updates += 1
        self.guesses.append(guess)
        for (m, fb), index in zip(new, indices[len(indices) - len(new):]):  # the pair factors come last
            self.measurements.append(m)
            self._pair_factors.append(fb)
            self._factor_index.append(int(index))
        self._estimate = self.isam.calculateEstimate()
        return k

    def replace_pair(self, i: int, m: PairMeasurement) -> None:
        """Swap pair factor ``i`` for one measuring ``m`` (the same two keyframes), in one iSAM2 update."""
        old = self.measurements[i]
        if (m.a, m.b) != (old.a, old.b):
            raise ValueError(f"incremental graph: pair {i} joins ({old.a}, {old.b}), not ({m.a}, {m.b})")
        fb = pair_factor(m, self.cfg, self.kernel)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(fb[0])
        res = self.isam.update(graph, gtsam.Values(), [self._factor_index[i]])
        self.updates += 1
        self.measurements[i], self._pair_factors[i] = m, fb
        self._factor_index[i] = int(list(res.getNewFactorsIndices())[-1])
        self._estimate = self.isam.calculateEstimate()

    def pose(self, k: int) -> np.ndarray:
        return _xyyaw(self._estimate, k)

    @property
    def poses(self) -> np.ndarray:
        if self._estimate is None:
            return np.zeros((0, 3))
        return np.array([_xyyaw(self._estimate, k) for k in range(len(self.guesses))])

    def refine(self, max_updates: Optional[int] = None) -> int:
        """Extra iSAM2 updates (relinearising) until no pose moves more than the tolerance; how many ran."""
        if self._estimate is None:
            return 0
        n = self.inc.refine_updates if max_updates is None else max_updates
        before = self.poses
        for i in range(n):
            self.isam.update()
            self.updates += 1
            self._estimate = self.isam.calculateEstimate()
            after = self.poses
            moved = np.abs(after - before)
            moved[:, 2] = np.abs(pose2d.wrap_angle(after[:, 2] - before[:, 2]))
            if float(moved.max()) <= self.inc.refine_tolerance:
                return i + 1
            before = after
        return n

    def result(self) -> GraphResult:
        """The current solution in the form ``graph.optimise_tour`` returns (``iterations``: iSAM2 updates)."""
        if self._estimate is None:
            raise ValueError("incremental graph: no keyframe yet")
        reports = [pair_report(i, m, f, base, self.kernel, self._estimate, self.cfg)
                   for i, (m, (f, base)) in enumerate(zip(self.measurements, self._pair_factors))]
        factors = self.isam.getFactorsUnsafe()
        initial = gtsam.Values()
        for k, g in enumerate(self.guesses):
            initial.insert(k, gtsam.Pose2(*(float(v) for v in g)))
        return GraphResult(self.poses, np.array(self.guesses), reports, self.updates, float(factors.error(initial)),
                           float(factors.error(self._estimate)))


# ------------------------------------------------------------------------------------------------ the live tour


@dataclass
class KeyframeReport:
    """What adding one keyframe did: its index, the pairs estimated and those that failed (with why)."""

    index: int
    pairs: List[Tuple[int, int]] = field(default_factory=list)
    failed: List[str] = field(default_factory=list)
    single_view: bool = False
    from_search: int = 0  # pairs whose translation is a translation-search candidate the graph took


class IncrementalFloorplan:
    """Keyframes in, poses and rooms out, as psmnet-floorplan makes them for the same keyframes.

    ``measure`` estimates a pair (the ``cli.Measure`` signature: the tour, the anchor's and the secondary's
    indices, the guess of the secondary in the anchor's frame from the odometry). A pair that fails (any
    exception of ``measure``, a pose that is not finite or a covariance the graph cannot take) is reported and
    left out, so the tour and the graph always hold the same keyframes. Every keyframe is run against itself
    (its single view) when the rooms are made of single views (``room_cfg.layouts``, the default), else only a
    keyframe that no pair reached, whose layout is then used only while no pair gives the keyframe one, as in
    psmnet-floorplan.
    ``pairing.max_pairs`` keeps the nearest N earlier keyframes of each new one.
    """

    def __init__(self, measure: Measure, source: str = "live", pairing: PairingConfig = PairingConfig(),
                 drift: DriftModel = DriftModel(), graph_cfg: GraphConfig = GraphConfig(),
                 room_cfg: RoomConfig = RoomConfig(), single_views: bool = True,
                 inc: IncrementalConfig = IncrementalConfig(),
                 candidate_cfg: Optional[CandidateConfig] = CandidateConfig()) -> None:
        self.measure = measure
        self.candidate_cfg = candidate_cfg
        self.tour = Tour([], source)
        self.pairing, self.graph_cfg, self.room_cfg = pairing, graph_cfg, room_cfg
        self.single_views = single_views
        self.graph = IncrementalGraph(drift, graph_cfg, inc)
        self.singles: List[PairMeasurement] = []
        self.failed: List[str] = []

    def __len__(self) -> int:
        return len(self.tour)

    def _estimate(self, a: int, b: int, guess: np.ndarray) -> PairMeasurement:
        m = self.measure(self.tour, a, b, guess)
        if not np.all(np.isfinite(m.pose)):
            raise ValueError(f"the estimated pose {m.pose} is not finite")
        if a != b:
            pair_noise_covariance(m, self.graph_cfg)  # fails here, not in the solver
        return m

    def add_keyframe(self, pano: TourPano) -> KeyframeReport:
        """Pair the new keyframe with the earlier ones in reach, estimate the pairs and update the graph."""
        self.tour.panos.append(pano)
        k = len(self.tour) - 1
        report = KeyframeReport(k)
        reach = [(d, a) for a in range(k) for d in [pair_distance(self.tour, a, k, self.pairing)] if d is not None]
        if self.pairing.max_pairs is not None:
            reach = sorted(reach)[: self.pairing.max_pairs]
        measurements = []
        for _, a in sorted(reach, key=lambda t: t[1]):
            try:
                measurements.append(self._estimate(a, k, relative_guess(self.tour, a, k)))
                report.pairs.append((a, k))
            except Exception as exc:  # noqa: BLE001 - an estimator's failure costs its pair, not the tour's state
                report.failed.append(f"{self.tour.panos[a].id} - {pano.id}: {type(exc).__name__}: {exc}")
        if self.candidate_cfg is not None:  # an ambiguous registration enters with its yaw alone, as in psmnet-floorplan
            measurements = demote_ambiguous(measurements, self.candidate_cfg)[0]
        try:
            self.graph.add_keyframe(pano.pose_guess, measurements)
        except Exception:
            self.tour.panos.pop()  # the graph refused it: the keyframe is not kept
            raise
        try:
            report.from_search = self._take_candidates(len(measurements))
        except Exception as exc:  # noqa: BLE001 - the keyframe stays with its yaw-only pairs
            report.failed.append(f"{pano.id} (translation search): {type(exc).__name__}: {exc}")
        # every keyframe's own layout when the rooms are made of single views, else only where no pair gave one
        wanted = self.room_cfg.layouts == "single_views" or not any(len(m.layout) >= 3 for m in measurements)
        if self.single_views and wanted:
            try:
                self.singles.append(self._estimate(k, k, np.zeros(3)))
                report.single_view = True
            except Exception as exc:  # noqa: BLE001 - as above
                report.failed.append(f"{pano.id} (single view): {type(exc).__name__}: {exc}")
        self.failed.extend(report.failed)
        return report

    def _take_candidates(self, n_new: int) -> int:
        """The new keyframe's pairs with translation candidates (the estimator's wide search) checked against the
        graph as it now stands, as psmnet-floorplan checks them against its first solution; how many it took."""
        if self.candidate_cfg is None:
            return 0
        ms = self.graph.measurements
        chosen, changed = choose_candidates(np.array(self.graph.guesses), ms, self.graph.poses, self.graph.drift,
                                            self.graph_cfg, self.candidate_cfg, among=range(len(ms) - n_new, len(ms)))
        for i in changed:
            self.graph.replace_pair(i, chosen[i])
        return len(changed)

    def solve(self) -> Tuple[GraphResult, List[Room]]:
        """The graph refined to convergence, and the rooms through its poses (without the layouts of the pairs
        the robust kernel down-weighted), built as psmnet-floorplan builds them."""
        self.graph.refine()
        result = self.graph.result()
        measurements = self.graph.measurements
        kept = [m for m, r in zip(measurements, result.pairs) if not r.down_weighted]
        h = float(np.median([p.camera_height for p in self.tour.panos]))
        return result, build_rooms(room_layouts(kept, self.singles, self.room_cfg), result.poses, h, self.room_cfg)


# ------------------------------------------------------------------------------------------------ occupancy grid

FREE, OCCUPIED, UNKNOWN = 0, 100, -1  # nav_msgs/OccupancyGrid cell values
_SHIFT = 4  # sub-cell precision of the rasterisation (1/16 cell)


@dataclass
class Grid:
    """Cells (rows along y, columns along x: ``cells[j, i]`` covers x in origin_x + [i, i + 1) * resolution,
    y likewise with j), int8."""

    cells: np.ndarray
    resolution: float  # metres per cell
    origin: Tuple[float, float]  # map position of the corner of cell (0, 0)


def occupancy_grid(polygons: Sequence[np.ndarray], resolution: float = 0.05, margin_m: float = 0.5,
                   wall_cells: int = 1) -> Optional[Grid]:
    """The rooms (map frame, metres) rasterised: inside a room 0 (free), the rooms' outlines 100 (walls,
    ``wall_cells`` wide), everything else -1 (unknown). The grid covers the rooms plus ``margin_m``; its origin
    is a multiple of ``resolution``, so successive grids of a growing plan line up. None without a room."""
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"occupancy grid: resolution must be > 0, got {resolution}")
    polys = [np.asarray(p, np.float64).reshape(-1, 2) for p in polygons]
    polys = [p for p in polys if len(p) >= 3]
    if not polys:
        return None
    allp = np.concatenate(polys)
    lo = np.floor((allp.min(0) - margin_m) / resolution) * resolution
    hi = allp.max(0) + margin_m
    width, height = (int(v) for v in np.ceil((hi - lo) / resolution - 1e-9))
    # drawn as labels on uint8 (OpenCV's drawing does not take int8), then mapped to the cell values
    labels = np.zeros((height, width), np.uint8)
    # cell (i, j) has its centre at lo + (i + 0.5, j + 0.5) * resolution: OpenCV's pixel centres are integers
    pts = [np.round(((p - lo) / resolution - 0.5) * (1 << _SHIFT)).astype(np.int32) for p in polys]
    cv2.fillPoly(labels, pts, 1, cv2.LINE_8, _SHIFT)
    cv2.polylines(labels, pts, True, 2, max(1, int(wall_cells)), cv2.LINE_8, _SHIFT)
    cells = np.array([UNKNOWN, FREE, OCCUPIED], np.int8)[labels]
    return Grid(cells, float(resolution), (float(lo[0]), float(lo[1])))


__all__: Sequence[str] = ("KeyframeRule", "KeyframeSelector", "pose_at", "IncrementalConfig", "IncrementalGraph",
                          "KeyframeReport", "IncrementalFloorplan", "Grid", "occupancy_grid", "Measure")
