"""psmnet-floorplan: consistent camera poses and a floor plan of room polygons from a whole tour.

    psmnet-floorplan INPUT --out DIR [--seed S] [--max-pair-distance M] [--same-room] [--max-pairs N]
                     [--num-threads N] [--checkpoint P] [--device D] [--robust huber|cauchy] ...

INPUT is a tour JSONL file (CONVENTIONS 8), a ZInD tour folder or a rosbag (a panorama image topic and an
odometry topic; its keyframe panoramas go to DIR/keyframes/). Writes DIR/poses.jsonl,
DIR/floorplan.geojson, DIR/floorplan.png and DIR/summary.json (docs/floorplan.md).
Exit codes: 0 done, 1 no pair could be estimated, 2 a bad command line or input.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from .. import cli_io
from ..cli_io import OutputPathError, float_in, int_in
from ..estimator_options import EstimatorOptions
from ..geometry import pose2d
from . import metrics as fp_metrics
from .candidates import CandidateConfig, choose_candidates, demote_ambiguous
from .graph import GraphConfig, PairMeasurement, optimise_tour, pair_noise_covariance
from .incremental import KeyframeRule
from .output import write_geojson, write_json, write_picture, write_poses_jsonl
from .pairs import PairingConfig, select_pairs
from .rooms import ROOM_LAYOUTS, RoomConfig, build_rooms, room_layouts
from .tour import DriftModel, Tour, read_tour, relative_guess

# measure(tour, a, b, guess of b in a) -> PairMeasurement; a == b asks for the single view of panorama a
Measure = Callable[[Tour, int, int, np.ndarray], PairMeasurement]
POSE_REFINEMENTS = ("sp2", "sp2+align")  # inference.POSE_REFINEMENTS less "none"; no torch import at parse time
OUTPUTS = ("poses.jsonl", "floorplan.geojson", "floorplan.png", "summary.json")
# the wide translation search's radius for the pairs whose registration fails (docs/floorplan.md, "Translation
# search"): an odometry step across a door can be off by metres
TRANSLATION_SEARCH_M = 2.5
# the floor level of the single views a floor plan's rooms are made of: a room is the union of its views, each
# claiming a little floor beyond the walls, so each is cut tighter than a pair's layout (0.6; chosen on synthetic
# tours 20-39, docs/floorplan.md "The single views' threshold")
SINGLE_VIEW_THRESHOLD = 0.9


class EstimatorMeasure:
    """Pair measurements from the PSMNet estimator, panoramas read through the shared decoder (a few cached:
    pairs are taken anchor by anchor, so the anchor's image is reused). A panorama with itself (a == b) is its
    single-view layout from the estimator's single-view model (PSMNet with itself when it has none)."""

    def __init__(self, checkpoint: Optional[Path], device: str, num_threads: Optional[int], cache: int = 6,
                 pose_refinement: str = "sp2+align", translation_search_m: float = 0.0,
                 single_view_threshold: Optional[float] = None, align_config: Optional[Any] = None,
                 boundary_snap: bool = EstimatorOptions().boundary_snap, search_registered: bool = False):
        from ..inference import PSMNetEstimator  # torch loads only once the outputs have been checked

        self.estimator = PSMNetEstimator(checkpoint=checkpoint, device=device, num_threads=num_threads,
                                         pose_refinement=pose_refinement, translation_search_m=translation_search_m,
                                         align_config=align_config, boundary_snap=boundary_snap,
                                         translation_search_registered=search_registered)
        self.single_view_threshold = single_view_threshold
        self._images: "OrderedDict[Path, np.ndarray]" = OrderedDict()
        self._cache = cache

    def _image(self, path: Path) -> np.ndarray:
        from ..image_decode import read_image_file

        if path in self._images:
            self._images.move_to_end(path)
            return self._images[path]
        img = read_image_file(path, what="panorama")
        self._images[path] = img
        while len(self._images) > self._cache:
            self._images.popitem(last=False)
        return img

    def __call__(self, tour: Tour, a: int, b: int, guess: np.ndarray) -> PairMeasurement:
        pa, pb = tour.panos[a], tour.panos[b]
        return estimator_measurement(self.estimator, a, b, self._image(pa.image), self._image(pb.image), guess,
                                     pa.camera_height, single_view_threshold=self.single_view_threshold)


def estimator_measurement(estimator: Any, a: int, b: int, rgb_a: np.ndarray, rgb_b: np.ndarray, guess: np.ndarray,
                          camera_height: float, check: Optional[Callable[[Any], None]] = None,
                          single_view_threshold: Optional[float] = None) -> PairMeasurement:
    """Panoramas ``a`` and ``b`` measured by a ``PSMNetEstimator`` (psmnet-floorplan's and the node's way): a
    panorama with itself (a == b) is its own single-view layout where the estimator has a single-view model
    (PSMNet run with itself where not), at ``single_view_threshold`` (None: the estimator's mask threshold);
    ``check`` may refuse an estimate before it becomes a measurement."""
    if a == b and getattr(estimator, "single_view_model", None) is not None:
        layout = estimator.single_view_layout(rgb_a, camera_height, single_view_threshold)
        return PairMeasurement(a, a, np.zeros(3), np.eye(3), np.asarray(layout, np.float64).reshape(-1, 2))
    est = estimator.estimate(rgb_a, rgb_b, tuple(float(v) for v in guess), camera_height)
    if check is not None:
        check(est)
    registered = translation_registered(estimator, est)
    return PairMeasurement(a, b, np.asarray(est.pose, np.float64).reshape(3),
                           np.asarray(est.covariance, np.float64).reshape(3, 3),
                           np.asarray(est.layout, np.float64).reshape(-1, 2), registered,
                           tuple(getattr(est, "translation_candidates", ()) or ()))


def translation_registered(estimator: Any, est: Any) -> bool:
    """Whether an estimate's translation was measured by the boundary registration: only ``sp2+align`` measures
    one, and only where the registration was reliable (SP2's translation barely moves the guess, and with
    ``none`` the pose is the guess). An estimator without a ``pose_refinement`` is taken at its word
    (``refinement["reliable"]`` where it gives one)."""
    ref = est.refinement or {}
    mode = getattr(estimator, "pose_refinement", None)
    if mode is None:
        return bool(ref.get("reliable", True))
    return mode == "sp2+align" and bool(ref.get("reliable", False))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="psmnet-floorplan", description=__doc__.split("\n\n")[0])
    ap.add_argument("input", type=Path, help="a tour JSONL file (CONVENTIONS 8), a ZInD tour folder or a rosbag "
                    "(folder, .mcap or .db3)")
    ap.add_argument("--out", type=Path, required=True, help="output folder (poses.jsonl, floorplan.*, summary.json)")
    ap.add_argument("--seed", type=int_in(0, 2 ** 32 - 1), default=0,
                    help="seed of the odometry drift drawn for a ZInD tour (default 0)")
    ap.add_argument("--drift-translation", type=float_in(0.0, 1.0), default=DriftModel.translation_fraction,
                    help="odometry translation sigma per metre of step (default %(default)g)")
    ap.add_argument("--drift-yaw-deg", type=float_in(0.0, 45.0), default=DriftModel.yaw_sigma_deg,
                    help="odometry yaw sigma per step, degrees (default %(default)g)")
    ap.add_argument("--floor", default=None, help="ZInD floor to map (default: the tour's first)")
    ap.add_argument("--max-pair-distance", type=float_in(0.0, 100.0, lo_open=True),
                    default=PairingConfig.max_distance_m, help="pair panoramas whose guesses lie within this "
                    "many metres (default %(default)g)")
    ap.add_argument("--same-room", action="store_true",
                    help="pair only panoramas with the same true room label (ZInD complete rooms)")
    ap.add_argument("--max-pairs", type=int_in(1), default=None, help="keep only the N nearest pairs")
    ap.add_argument("--room-layouts", choices=ROOM_LAYOUTS, default=RoomConfig.layouts,
                    help="the layouts the rooms are made of: every panorama's own single-view layout (default), or "
                         "the pair layouts, which run through doors (docs/floorplan.md)")
    ap.add_argument("--no-single-views", action="store_true",
                    help="with --room-layouts pairs: do not run a panorama in no pair against itself for its "
                         "room's layout")
    ap.add_argument("--robust", choices=("huber", "cauchy"), default=GraphConfig.robust,
                    help="robust kernel of the pair factors (default %(default)s)")
    ap.add_argument("--robust-k", type=float_in(0.0, 100.0, lo_open=True), default=GraphConfig.robust_k,
                    help="kernel width in sigmas (default %(default)g)")
    ap.add_argument("--unregistered-sigma-m", type=float_in(0.0, 1000.0),
                    default=GraphConfig.unregistered_translation_sigma_m,
                    help="translation sigma of the pairs whose translation the registration did not give: they "
                         "constrain the yaw only (default %(default)g; 0: their covariance as measured)")
    ap.add_argument("--translation-search-m", type=float_in(0.0, 20.0), default=TRANSLATION_SEARCH_M,
                    help="where a pair's registration fails, search its translation this far (metres) around the "
                         "estimate and let the graph choose among the fits (default %(default)g; 0: off; about "
                         "0.1 s more a searched pair)")
    ap.add_argument("--search-gate", type=float_in(0.0, 1e6, lo_open=True), default=CandidateConfig.gate,
                    help="a searched fit is taken within this squared Mahalanobis distance of the graph's first "
                         "solution (default %(default)g)")
    ap.add_argument("--single-view-threshold", type=float_in(0.0, 1.0, lo_open=True, hi_open=True),
                    default=SINGLE_VIEW_THRESHOLD,
                    help="floor level of the single-view layouts the rooms are made of (default %(default)g; a "
                         "room is the union of its views, so each view is cut tighter than a pair's layout)")
    ap.add_argument("--room-iou", type=float_in(0.0, 1.0, lo_open=True), default=RoomConfig.iou_threshold,
                    help="layouts overlapping by at least this IoU belong to one room (default %(default)g)")
    ap.add_argument("--pose-refinement", choices=POSE_REFINEMENTS, default="sp2+align",
                    help="the estimator's pose refinement (docs/model.md; 'none' would measure the guess again)")
    ap.add_argument("--checkpoint", type=Path, default=None, help="PSMNet checkpoint (default: the shipped one)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    ap.add_argument("--num-threads", type=int_in(1, 1024), default=None, help="torch threads (default: torch's)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    bag = ap.add_argument_group("rosbag input (docs/floorplan.md, 'Bag input')")
    bag.add_argument("--image-topic", default=None, help="panorama topic, Image or CompressedImage (default: the one)")
    bag.add_argument("--odom-topic", default=None, help="Odometry or PoseStamped topic (default: the one)")
    bag.add_argument("--keyframe-distance", type=float_in(0.0, 100.0), default=KeyframeRule.distance_m,
                     help="a keyframe after this many metres travelled (default %(default)g)")
    bag.add_argument("--keyframe-turn-deg", type=float_in(0.0, 3600.0), default=KeyframeRule.turn_deg,
                     help="... or this many degrees turned (default %(default)g)")
    bag.add_argument("--camera-height", type=float_in(0.0, 10.0, lo_open=True), default=1.6,
                     help="camera height above the floor, metres (default %(default)g)")
    return ap


def _read_input(args: argparse.Namespace, drift: DriftModel) -> Tour:
    """The tour: a rosbag through psmnet_ros.floorplan_bag (imported only then: psmnet_core runs without rosbags
    and rclpy), else a tour JSONL or a ZInD folder."""
    path = Path(args.input)
    if not ((path.is_dir() and (path / "metadata.yaml").is_file()) or path.suffix in (".mcap", ".db3")):
        return read_tour(path, drift, args.seed, args.floor)
    try:
        from psmnet_ros.floorplan_bag import BagTourOptions, read_bag_tour
    except ImportError as exc:
        raise ValueError(f"{path} is a rosbag; reading one needs rosbags ({exc})") from exc
    options = BagTourOptions(args.image_topic, args.odom_topic,
                             KeyframeRule(args.keyframe_distance, args.keyframe_turn_deg), args.camera_height)
    return read_bag_tour(path, args.out / "keyframes", options)


def _err(msg: str) -> None:
    print(f"psmnet-floorplan: {msg}", file=sys.stderr)


def _check_outputs(args: argparse.Namespace) -> None:
    cli_io.check_writable_dir("--out", args.out)
    cli_io.refuse_inputs([("--out", args.out)], [args.input] + ([args.checkpoint] if args.checkpoint else []))
    for name in OUTPUTS:
        cli_io.check_writable_file("--out", args.out / name)


def _pair_factor_rows(tour: Tour, measurements: Sequence[PairMeasurement], result: Any) -> List[Dict[str, Any]]:
    rows = []
    true = tour.true_poses
    for m, r in zip(measurements, result.pairs):
        row = {"a": tour.panos[m.a].id, "b": tour.panos[m.b].id, "weight": r.weight,
               "whitened_error": r.whitened_error, "down_weighted": r.down_weighted,
               "translation_registered": bool(m.translation_registered), "from_search": bool(m.from_search)}
        if true is not None:
            rel = pose2d.compose(pose2d.invert(true[m.a]), true[m.b])
            t_err, r_err = pose2d.pose_error(np.asarray(m.pose), rel)
            row["measurement_error_m"], row["measurement_error_deg"] = float(t_err), float(r_err)
        rows.append(row)
    return rows


def _search_radius(measure: Any, args: argparse.Namespace) -> float:
    """The search radius the estimator runs with (0 where it cannot search: --pose-refinement sp2), or the
    option's where the measure is not the estimator's."""
    est = getattr(measure, "estimator", None)
    return float(getattr(est, "translation_search_m", args.translation_search_m))


def solve(tour: Tour, measurements: Sequence[PairMeasurement], singles: Sequence[PairMeasurement],
          drift: DriftModel, graph_cfg: GraphConfig, room_cfg: RoomConfig,
          candidate_cfg: Optional[CandidateConfig] = CandidateConfig()) -> tuple:
    """The pose graph, then the rooms twice from the layouts ``room_cfg.layouts`` names: through the optimised
    poses (with "pairs", without the layouts of the pairs the robust kernel down-weighted: their pose disagrees
    with the rest, so their layout is placed wrongly too) and, as the baseline, through the guessed poses with
    every layout. Where pairs carry translation candidates (and ``candidate_cfg`` is not None), the graph is
    solved a second time with the candidates it accepts (psmnet_core.floorplan.candidates). Returns the
    result, the rooms, the baseline's rooms and the measurements of the last solution."""
    if candidate_cfg is not None:
        measurements = demote_ambiguous(measurements, candidate_cfg)[0]
    result = optimise_tour(tour.guesses, measurements, drift, graph_cfg)
    if candidate_cfg is not None and any(m.candidates for m in measurements):
        measurements, chosen = choose_candidates(tour.guesses, measurements, result.poses, drift, graph_cfg,
                                                 candidate_cfg)
        if chosen:
            result = optimise_tour(tour.guesses, measurements, drift, graph_cfg)
    h = float(np.median([p.camera_height for p in tour.panos]))
    kept = [m for m, r in zip(measurements, result.pairs) if not r.down_weighted]
    rooms = build_rooms(room_layouts(kept, singles, room_cfg), result.poses, h, room_cfg)
    rooms_guess = build_rooms(room_layouts(measurements, singles, room_cfg), tour.guesses, h, room_cfg)
    return result, rooms, rooms_guess, list(measurements)


def score(tour: Tour, result: Any, rooms: Sequence[Any], rooms_guess: Sequence[Any]) -> Dict[str, Any]:
    """Trajectory error (when true poses are known) and floor-plan IoU (when true rooms are), guess and optimised."""
    out: Dict[str, Any] = {}
    true = tour.true_poses
    if true is not None:
        out["trajectory_error"] = {"guess": fp_metrics.trajectory_error(tour.guesses, true),
                                   "optimised": fp_metrics.trajectory_error(result.poses, true)}
    if tour.rooms_true:
        plan = {}
        for name, poses, rs in (("guess", tour.guesses, rooms_guess), ("optimised", result.poses, rooms)):
            polys = [r.polygon for r in rs]
            if true is not None:  # compare in the true frame, as the trajectory error does
                polys = fp_metrics.align_polygons(polys, fp_metrics.first_pose_alignment(poses, true))
            per_room = fp_metrics.per_room_iou(polys, tour.rooms_true)
            plan[name] = {"iou": fp_metrics.floorplan_iou(polys, list(tour.rooms_true.values())),
                          "mean_room_iou": float(np.mean([v["iou"] for v in per_room.values()])),
                          "per_room_iou": per_room}
        out["floorplan"] = plan
    return out


def run(args: argparse.Namespace, measure: Optional[Measure] = None) -> int:
    t_start = time.time()
    try:
        _check_outputs(args)
    except OutputPathError as exc:
        _err(str(exc))
        return 2
    if args.no_single_views and args.room_layouts == "single_views":
        _err("--no-single-views leaves the rooms no layouts with --room-layouts single_views; add --room-layouts pairs")
        return 2
    drift = DriftModel(args.drift_translation, args.drift_yaw_deg)
    try:
        tour = _read_input(args, drift)
    except (FileNotFoundError, ValueError) as exc:
        _err(str(exc))
        return 2
    for msg in tour.skipped:
        _err(f"skipped {msg}")
    if len(tour) < 2:
        _err(f"{args.input}: {len(tour)} usable panorama(s); a tour needs at least 2")
        return 2
    pairs = select_pairs(tour, PairingConfig(args.max_pair_distance, args.same_room, args.max_pairs))
    if measure is None:
        try:
            measure = EstimatorMeasure(args.checkpoint, args.device, args.num_threads,
                                       pose_refinement=args.pose_refinement,
                                       translation_search_m=args.translation_search_m,
                                       single_view_threshold=args.single_view_threshold)
        except (FileNotFoundError, ValueError, RuntimeError) as exc:  # CheckpointError is a RuntimeError
            _err(f"cannot load the model: {exc}")
            return 2
    from tqdm import tqdm

    graph_cfg = GraphConfig(robust=args.robust, robust_k=args.robust_k,
                            unregistered_translation_sigma_m=args.unregistered_sigma_m)
    measurements: List[PairMeasurement] = []
    failed: List[str] = []
    t_pairs = time.time()
    for a, b in tqdm(pairs, desc="psmnet-floorplan", unit="pair", disable=args.no_progress, file=sys.stderr):
        try:
            m = measure(tour, a, b, relative_guess(tour, a, b))
            if not np.all(np.isfinite(m.pose)):
                raise ValueError(f"the estimated pose {m.pose} is not finite")
            pair_noise_covariance(m, graph_cfg)  # a covariance the graph cannot take fails here, not in the solver
            measurements.append(m)
        except (ValueError, OSError, RuntimeError) as exc:  # an unreadable image costs only its pairs
            failed.append(f"{tour.panos[a].id} - {tour.panos[b].id}: {exc}")
            _err(f"pair {failed[-1]}")
    singles: List[PairMeasurement] = []
    if not args.no_single_views:
        with_layout = {i for m in measurements if len(m.layout) >= 3 for i in (m.a, m.b)}
        for i in range(len(tour)):
            if i in with_layout and args.room_layouts == "pairs":
                continue
            try:
                singles.append(measure(tour, i, i, np.zeros(3)))
            except (ValueError, OSError, RuntimeError) as exc:
                failed.append(f"{tour.panos[i].id} (single view): {exc}")
                _err(f"single view {failed[-1]}")
    t_graph = time.time()
    room_cfg = RoomConfig(iou_threshold=args.room_iou, layouts=args.room_layouts)
    searched = sum(bool(m.candidates) and not m.translation_registered for m in measurements)
    failed_registrations = sum(not m.translation_registered for m in measurements)
    result, rooms, rooms_guess, measurements = solve(tour, measurements, singles, drift, graph_cfg, room_cfg,
                                                     CandidateConfig(gate=args.search_gate))
    t_write = time.time()

    factor_rows = _pair_factor_rows(tour, measurements, result)
    summary: Dict[str, Any] = {
        "input": str(args.input), "panoramas": len(tour), "skipped": tour.skipped,
        "pairs": {"selected": len(pairs), "estimated": len(measurements), "failed": failed,
                  "single_views": len(singles),
                  # the pairs whose translation the graph did not get: the registration failed and no searched
                  # fit was taken (registration_failed counts them before the search's fits)
                  "yaw_only": sum(not m.translation_registered for m in measurements),
                  "registration_failed": failed_registrations,
                  "translation_search": {"radius_m": _search_radius(measure, args), "gate": args.search_gate,
                                         "with_candidates": searched,
                                         "chosen": sum(m.from_search for m in measurements)}},
        "graph": {"robust": args.robust, "robust_k": args.robust_k,
                  "unregistered_translation_sigma_m": args.unregistered_sigma_m, "iterations": result.iterations,
                  "error_initial": result.error_initial, "error_final": result.error_final},
        "pair_factors": factor_rows,
        "rejected_pair_factors": [row for row in factor_rows if row["down_weighted"]],
        "rooms": {"optimised": len(rooms), "guess": len(rooms_guess)},
        "settings": {"seed": args.seed, "drift_translation": args.drift_translation,
                     "drift_yaw_deg": args.drift_yaw_deg, "max_pair_distance_m": args.max_pair_distance,
                     "same_room": args.same_room, "pose_refinement": args.pose_refinement,
                     "max_pairs": args.max_pairs, "room_iou": args.room_iou, "room_layouts": args.room_layouts,
                     "single_view_threshold": args.single_view_threshold,
                     "checkpoint": str(args.checkpoint) if args.checkpoint else "shipped"},
    }
    summary.update(score(tour, result, rooms, rooms_guess))
    try:
        write_poses_jsonl(args.out / "poses.jsonl", tour, result.poses)
        write_geojson(args.out / "floorplan.geojson", rooms, tour)
        write_picture(args.out / "floorplan.png", tour, rooms, result.poses, measurements, result.pairs,
                      true_rooms=list(tour.rooms_true.values()))
        summary["timing_s"] = {"read_and_pair": t_pairs - t_start, "estimates": t_graph - t_pairs,
                               "graph_and_rooms": t_write - t_graph, "total": time.time() - t_start}
        write_json(args.out / "summary.json", summary)
    except OSError as exc:
        _err(f"cannot write the outputs: {exc}")
        return 2
    te = summary.get("trajectory_error")
    if te:
        print(f"trajectory error (RMSE): guess {te['guess']['translation_rmse_m']:.3f} m "
              f"{te['guess']['rotation_rmse_deg']:.2f} deg -> optimised {te['optimised']['translation_rmse_m']:.3f} m "
              f"{te['optimised']['rotation_rmse_deg']:.2f} deg")
    if "floorplan" in summary:
        print(f"floor-plan IoU: guess {summary['floorplan']['guess']['iou']:.3f} -> optimised "
              f"{summary['floorplan']['optimised']['iou']:.3f}")
    yaw_only, chosen = summary["pairs"]["yaw_only"], summary["pairs"]["translation_search"]["chosen"]
    print(f"{len(measurements)} of {len(pairs)} pairs estimated ({yaw_only} giving their yaw only: no registered "
          f"translation; {chosen} translations from the wide search), {len(result.down_weighted)} down-weighted, "
          f"{len(rooms)} rooms; outputs in {args.out}")
    return 0 if measurements else 1


def main(argv: Optional[Sequence[str]] = None, measure: Optional[Measure] = None) -> int:
    args = build_parser().parse_args(argv)
    return run(args, measure)


if __name__ == "__main__":
    sys.exit(main())
