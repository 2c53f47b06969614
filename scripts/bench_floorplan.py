"""Floor-plan benchmark: synthetic multi-room tours with ground truth and the real ZInD sample tour.

    OMP_NUM_THREADS=1 nice -n 10 python scripts/bench_floorplan.py --synthetic 20 \
        --zind ../shared/data/zind_sample_000 --out runs/bench_floorplan_synth --num-threads 1 [--width 512]

Synthetic tour k (k = 0 .. N-1) is ``floorplan.synth_tour`` seed k with 8 + k % 9 cameras in 3 + k % 3 rooms
(drift seed k, the default DriftModel), rendered at --width x --width/2 and written once into
--out/tours/seed_KK (reused when present); the ZInD tour is read with each drift seed of --zind-seeds (default 0;
evaluation only; the first seed's row is the main table's).
Every pair within --max-pair-distance of guessed position is estimated once with the shipped PSMNet
(cached as JSON in --out), and each panorama once with the estimator's single-view model (its own layout, as
psmnet-floorplan measures it), and each tour is scored as psmnet-floorplan scores it (cli.solve, cli.score):

- odometry + single-view layouts: each panorama's own layout placed through its guessed pose, grouped and
  merged as rooms.py does;
- odometry + PSMNet pair layouts: the pair layouts placed through the guessed poses (cli.solve's baseline
  with --room-layouts pairs);
- pose graph + single-view layouts: psmnet-floorplan (pair factors, Huber, the rooms of the single views,
  the wide translation search's candidates where the registration failed: --translation-search-m);
- the same without the translation search's candidates (the graph solved once);
- the floor-plan node's path: the keyframes one by one through the incremental graph (iSAM2), the same pairs;
- pose graph + PSMNet pair layouts: psmnet-floorplan --room-layouts pairs (without the rejected pairs);
- pose graph variants from the same estimates: the Cauchy kernel; same-room pairs only;
- three controls: the single views through the true poses (the layouts' own limit), the graph without
  the truly wrong pairs (a rejection that knew the truth) and the graph with exact pair poses on the same
  pairs (what a perfect estimator would give).

A pair factor is "truly wrong" when its measurement is off the truth by more than --wrong-m metres or
--wrong-deg degrees. Prints Markdown tables and writes --out/bench_synthetic.json.

    nice -n 10 python scripts/bench_floorplan.py --tour ../shared/data/zind_sample_000 --seeds 0 1 2 \
        --out runs/bench_floorplan --num-threads 1 [--same-room] [--checkpoint P]

(--tour) is the earlier ZInD study: per drift seed the graph and room-grouping variants and the controls
of docs/floorplan.md, "Measured on the ZInD sample tour".
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from psmnet_core.atomic_io import atomic_write_text  # noqa: E402
from psmnet_core.estimate import TranslationCandidate  # noqa: E402
from psmnet_core.floorplan import cli  # noqa: E402
from psmnet_core.floorplan import metrics as fp_metrics  # noqa: E402
from psmnet_core.floorplan import synth_tour  # noqa: E402
from psmnet_core.floorplan.candidates import CandidateConfig  # noqa: E402
from psmnet_core.floorplan.incremental import IncrementalFloorplan  # noqa: E402
from psmnet_core.floorplan.graph import (GraphConfig, PairMeasurement, measurement_from_truth,  # noqa: E402
                                        optimise_tour)
from psmnet_core.floorplan.pairs import PairingConfig, select_pairs  # noqa: E402
from psmnet_core.floorplan.rooms import RoomConfig, build_rooms, room_layouts  # noqa: E402
from psmnet_core.floorplan.tour import DriftModel, Tour, read_tour_jsonl, read_zind_tour, relative_guess  # noqa: E402
from psmnet_core.geometry import pose2d  # noqa: E402
from psmnet_core.pose.pose_align import AlignConfig  # noqa: E402

WEIGHTS = Path(__file__).resolve().parents[1] / "psmnet_core" / "weights"

# (graph, room grouping IoU threshold)
VARIANTS = {
    "huber, rooms 0.3": (GraphConfig(), 0.3),
    "huber, rooms 0.5": (GraphConfig(), 0.5),
    "cauchy, rooms 0.5": (GraphConfig(robust="cauchy"), 0.5),
}
SV, ODO, GRAPH, TRUE_POSES, EXACT = ("odometry + single-view layouts", "odometry + PSMNet pair layouts",
                                     "pose graph + single-view layouts (psmnet-floorplan)",
                                     "control: true poses + single-view layouts",
                                     "control: pose graph, exact pair poses")
# variants of the graph scored from the same estimates (no network time): another kernel, fewer pairs
CAUCHY, SAME_ROOM = "pose graph (Cauchy) + single-view layouts", "pose graph, same-room pairs only + single-view layouts"
# what a rejection that knew the truth would give: the graph on the pairs that are not truly wrong
RIGHT_ONLY = "control: pose graph, truly wrong pairs left out"
# psmnet-floorplan's graph solved once, without the translation search's candidates
NO_SEARCH = "pose graph without the translation search + single-view layouts"
# the floor-plan node's path: the keyframes one by one through the incremental graph (iSAM2), each new keyframe's
# translation-search fits checked against the graph as it then stands
NODE = "the node's incremental graph + single-view layouts"
# the rooms made of the pair layouts instead (psmnet-floorplan --room-layouts pairs)
GRAPH_PAIRS = "pose graph + PSMNet pair layouts (--room-layouts pairs)"
METHODS = (SV, ODO, GRAPH, NO_SEARCH, NODE, GRAPH_PAIRS, CAUCHY, SAME_ROOM, TRUE_POSES, RIGHT_ONLY, EXACT)
GRAPHS = (GRAPH, NO_SEARCH, GRAPH_PAIRS, CAUCHY, SAME_ROOM, RIGHT_ONLY)
PAIR_ROOMS = RoomConfig(layouts="pairs")


def _to_json(ms):
    return [{"a": m.a, "b": m.b, "pose": m.pose.tolist(), "covariance": np.asarray(m.covariance).tolist(),
             "layout": np.asarray(m.layout).tolist(), "translation_registered": bool(m.translation_registered),
             "candidates": [{"pose": np.asarray(c.pose).tolist(), "covariance": np.asarray(c.covariance).tolist(),
                             "score": float(c.score)} for c in m.candidates]}
            for m in ms]


def _from_json(rows):
    return [PairMeasurement(r["a"], r["b"], np.array(r["pose"]), np.array(r["covariance"]),
                            np.array(r["layout"], np.float64).reshape(-1, 2),
                            bool(r.get("translation_registered", True)),  # single views: no translation
                            tuple(TranslationCandidate(np.array(c["pose"]), np.array(c["covariance"]), c["score"])
                                  for c in r.get("candidates", ())))
            for r in rows]


def _current(path: Path):
    """A cache's data, or None when there is none or it was written before the measurements said whether the
    registration gave the translation (it is then estimated again)."""
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    if all("translation_registered" in r for r in data.get("pairs", [])):
        return data
    print(f"{path}: an older cache (no translation_registered); estimated again", flush=True)
    return None


def _cached(path: Path, make):
    data = _current(path)
    if data is not None:
        return data
    t0 = time.time()
    data = make()
    data["seconds"] = time.time() - t0
    atomic_write_text(path, json.dumps(data))
    return data


def _plan(tour: Tour, polys: Sequence[np.ndarray], poses: np.ndarray) -> Dict[str, float]:
    """Floor-plan and mean per-room IoU of rooms built in the frame of ``poses``, compared in the true frame
    (the alignment cli.score uses)."""
    polys = fp_metrics.align_polygons(polys, fp_metrics.first_pose_alignment(poses, tour.true_poses))
    per_room = fp_metrics.per_room_iou(polys, tour.rooms_true)
    return {"iou": fp_metrics.floorplan_iou(polys, list(tour.rooms_true.values())),
            "room_iou": float(np.mean([v["iou"] for v in per_room.values()])), "rooms": len(polys)}


def _ate(poses: np.ndarray, tour: Tour) -> Dict[str, float]:
    te = fp_metrics.trajectory_error(poses, tour.true_poses)
    return {"ate_m": te["translation_rmse_m"], "ate_deg": te["rotation_rmse_deg"]}


def _graph_row(tour: Tour, ms: List[PairMeasurement], singles: List[PairMeasurement], cfg: GraphConfig,
               wrong: Sequence[bool], room_cfg: RoomConfig = RoomConfig(),
               candidate_cfg: Optional[CandidateConfig] = CandidateConfig()) -> Dict[str, Any]:
    """psmnet-floorplan's graph and rooms on these pairs: ATE, floor plan, and which factors it rejected."""
    result, rooms, _, used = cli.solve(tour, ms, singles, DriftModel(), cfg, room_cfg, candidate_cfg)
    rejected = [r.down_weighted for r in result.pairs]
    return {**_scored(tour, result, rooms), "pairs": len(ms), "rejected": int(sum(rejected)), "wrong": int(sum(wrong)),
            "rejected_wrong": int(sum(x and y for x, y in zip(rejected, wrong))),
            # the wide search's translations the graph took, and how many of those lie within 0.3 m of the truth
            "chosen": int(sum(m.from_search for m in used)),
            "chosen_right": int(sum(m.from_search and _translation_error(tour, m) <= 0.3 for m in used))}


def _node_row(tour: Tour, ms: List[PairMeasurement], singles: List[PairMeasurement]) -> Dict[str, Any]:
    """The floor-plan node's path on the same estimates: every keyframe added in capture order to
    ``IncrementalFloorplan`` (the pairs that end at it, its single view), then solved to convergence."""
    pairs = {(m.a, m.b): m for m in ms}
    views = {m.a: m for m in singles}
    fp = IncrementalFloorplan(lambda t, a, b, g: views[a] if a == b else pairs[(a, b)], drift=DriftModel())
    for pano in tour.panos:
        fp.add_keyframe(pano)
    if fp.failed or set(pairs) != {(m.a, m.b) for m in fp.graph.measurements}:  # the same pairing rule as the bench's
        raise RuntimeError(f"the incremental graph paired the tour otherwise: {fp.failed[:3]}")
    result, rooms = fp.solve()
    fp.tour.rooms_true = tour.rooms_true
    return _scored(fp.tour, result, rooms)


def _scored(tour: Tour, result: Any, rooms: Sequence[Any]) -> Dict[str, Any]:
    """A solution's trajectory error and floor plan as psmnet-floorplan scores them (cli.score)."""
    s = cli.score(tour, result, rooms, [])
    return {"ate_m": s["trajectory_error"]["optimised"]["translation_rmse_m"],
            "ate_deg": s["trajectory_error"]["optimised"]["rotation_rmse_deg"],
            "iou": s["floorplan"]["optimised"]["iou"], "room_iou": s["floorplan"]["optimised"]["mean_room_iou"],
            "rooms": len(rooms)}


def _translation_error(tour: Tour, m: PairMeasurement) -> float:
    rel = pose2d.compose(pose2d.invert(tour.true_poses[m.a]), tour.true_poses[m.b])
    return float(np.hypot(*(np.asarray(m.pose)[:2] - rel[:2])))


def score_tour(name: str, tour: Tour, ms: List[PairMeasurement], sv: List[PairMeasurement], wrong_m: float,
               wrong_deg: float) -> Dict[str, Any]:
    """Every method of METHODS on one tour."""
    room_cfg = RoomConfig()
    h = float(np.median([p.camera_height for p in tour.panos]))
    true = tour.true_poses
    errors = []
    for m in ms:
        rel = pose2d.compose(pose2d.invert(true[m.a]), true[m.b])
        t_err, r_err = pose2d.pose_error(np.asarray(m.pose), rel)
        errors.append((float(t_err), float(r_err)))
    wrong = [t > wrong_m or r > wrong_deg for t, r in errors]
    same = [tour.panos[m.a].room_true == tour.panos[m.b].room_true for m in ms]
    exact = [measurement_from_truth(true, m.a, m.b) for m in ms]
    guess_ate = _ate(tour.guesses, tour)
    # every panorama's single view (sv) is what psmnet-floorplan measures; with pair rooms it uses those of the
    # panoramas no pair gives a layout (rooms.room_layouts)
    odo = build_rooms(room_layouts(ms, sv, PAIR_ROOMS), tour.guesses, h, room_cfg)  # cli.solve's pair baseline
    methods = {
        SV: {**guess_ate, **_plan(tour, [r.polygon for r in build_rooms(sv, tour.guesses, h, room_cfg)], tour.guesses)},
        ODO: {**guess_ate, **_plan(tour, [r.polygon for r in odo], tour.guesses)},
        GRAPH: _graph_row(tour, ms, sv, GraphConfig(), wrong),
        NO_SEARCH: _graph_row(tour, ms, sv, GraphConfig(), wrong, candidate_cfg=None),
        NODE: _node_row(tour, ms, sv),
        GRAPH_PAIRS: _graph_row(tour, ms, sv, GraphConfig(), wrong, PAIR_ROOMS),
        CAUCHY: _graph_row(tour, ms, sv, GraphConfig(robust="cauchy"), wrong),
        SAME_ROOM: _graph_row(tour, [m for m, k in zip(ms, same) if k], sv, GraphConfig(),
                              [w for w, k in zip(wrong, same) if k]),
        RIGHT_ONLY: _graph_row(tour, [m for m, w in zip(ms, wrong) if not w], sv, GraphConfig(),
                               [False] * (len(ms) - sum(wrong))),
        TRUE_POSES: {"ate_m": 0.0, "ate_deg": 0.0,
                     **_plan(tour, [r.polygon for r in build_rooms(sv, true, h, room_cfg)], true)},
        EXACT: _ate(optimise_tour(tour.guesses, exact, DriftModel(), GraphConfig()).poses, tour),
    }
    cross = [e for e, k in zip(errors, same) if not k]
    return {"tour": name, "panoramas": len(tour), "rooms_true": len(tour.rooms_true), "pairs": len(ms),
            "same_room_pairs": int(sum(same)), "single_views": len(sv),
            "median_pair_error": [float(np.median([e[i] for e in errors])) for i in (0, 1)] if errors else None,
            "median_cross_room_pair_error": [float(np.median([e[i] for e in cross])) for i in (0, 1)] if cross else None,
            "methods": methods}


def measure_tour(tour: Tour, cache: Path, pairs, psmnet, args) -> tuple:
    """PSMNet's pair measurements and every panorama's single view, each cached."""
    if psmnet is None:  # a reader of the cache only (sweep_graph_settings.py): never estimate
        def psmnet():
            raise SystemExit(f"{cache}: no current cached estimates; run scripts/bench_floorplan.py for them first")

    def pairs_only():
        est = psmnet()
        return {"pairs": _to_json([est(tour, a, b, relative_guess(tour, a, b)) for a, b in pairs])}

    d = _cached(cache.with_name(cache.name + "_psmnet.json"), pairs_only)
    # the floor plan's own single views (EstimatorMeasure with a == b: the estimator's single-view model)
    th = getattr(args, "single_view_threshold", None) or cli.SINGLE_VIEW_THRESHOLD
    # the estimator's mask threshold before the floor plan had its own (0.6): the older caches' name
    name = "_single_view_estimator.json" if th == 0.6 else f"_single_view_t{th:g}_estimator.json"
    sv = _cached(cache.with_name(cache.name + name),
                 lambda: {"layouts": _to_json([psmnet()(tour, i, i, np.zeros(3)) for i in range(len(tour))])})
    return _from_json(d["pairs"]), _from_json(sv["layouts"]), d["seconds"] + sv["seconds"]


def synthetic_tour(k: int, folder: Path, width: int) -> Tour:
    cameras, rooms = 8 + k % 9, 3 + k % 3
    if (folder / synth_tour.TOUR_FILE).is_file():
        return read_tour_jsonl(folder / synth_tour.TOUR_FILE)
    synth_tour.make_tour(k, cameras, rooms, width, out=folder)
    return read_tour_jsonl(folder / synth_tour.TOUR_FILE)


def cache_tag(max_pair_distance: float = PairingConfig.max_distance_m, pose_refinement: str = "sp2+align",
              translation_search_m: float = 0.0, spread_weight: Optional[float] = None,
              boundary_snap: bool = False, search_registered: bool = False) -> str:
    """The part of a cached tour's file names that says how its pairs were chosen and estimated (the readers of
    the cache, sweep_graph_settings.py and draw_graph_settings.py, name it the same way)."""
    tag = f"{max_pair_distance:g}_{pose_refinement}"
    if translation_search_m > 0:  # the same estimates plus the search's candidates
        tag += f"_search{translation_search_m:g}"
        if search_registered:  # ... and around the registered pairs too (their candidates: own fit first)
            tag += "_reg"
    spread = AlignConfig().spread_weight if spread_weight is None else spread_weight
    if spread > 0 and pose_refinement == "sp2+align":  # the same poses, the covariances with the boundary spread
        tag += f"_spread{spread:g}s{AlignConfig().spread_covariance_scale:g}"
    if boundary_snap and pose_refinement == "sp2+align":  # the boundaries on the images' edges (pose.boundary_snap)
        tag += f"_snap{AlignConfig().snap_radius_deg:g}b{AlignConfig().snap_band[0]:g}"
    return tag


def add_cache_options(ap: argparse.ArgumentParser) -> None:
    """How the pairs and single views are estimated, which the cache's names carry: the benchmark's options,
    and those its cache's readers (sweep_graph_settings.py, draw_graph_settings.py) name its files by."""
    ap.add_argument("--spread-weight", type=float, default=None,
                    help="the registration's AlignConfig.spread_weight (default: its default; 0: the covariance "
                    "without the boundary spread)")
    ap.add_argument("--boundary-snap", action="store_true",
                    help="the estimator's boundary_snap on (pose.boundary_snap: the registered boundaries on the "
                    "images' edges; off by default, as in the estimator)")
    ap.add_argument("--translation-search-m", type=float, default=cli.TRANSLATION_SEARCH_M,
                    help="the estimator's wide translation search (psmnet-floorplan's option; 0: off, the "
                    "estimates without candidates)")
    ap.add_argument("--single-view-threshold", type=float, default=cli.SINGLE_VIEW_THRESHOLD,
                    help="floor level of the single views (psmnet-floorplan's option)")
    ap.add_argument("--search-registered", action="store_true",
                    help="the estimator's translation search around the registered pairs too (their candidates, "
                    "own fit first, for CandidateConfig.ambiguous_margin; the estimates are otherwise the same)")


def _mean(rows: List[Dict[str, Any]], method: str, key: str) -> float:
    return float(np.mean([r["methods"][method][key] for r in rows]))


def print_tables(rows: List[Dict[str, Any]], zind: Optional[Dict[str, Any]], args,
                 more_zind: Sequence[Dict[str, Any]] = ()) -> str:
    """The main table (synthetic means and the first ZInD drift seed) and one row per tour; ``more_zind``: the
    ZInD tour under further drift seeds, a row each and their mean ratio."""
    lines = []
    sets = ([(f"synthetic, mean of {len(rows)}", rows)] if rows else []) + ([("ZInD sample tour", [zind])] if zind else [])
    lines.append("| tours | method | ATE RMSE (m / deg) | pair factors rejected | of those truly wrong | "
                 "mean room IoU | floor-plan IoU | rooms (true) |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for label, rs in sets:
        for m in METHODS:
            ate = "(true)" if m == TRUE_POSES else f"{_mean(rs, m, 'ate_m'):.3f} / {_mean(rs, m, 'ate_deg'):.2f}"
            rej_s = wr_s = ""
            if m in GRAPHS:
                n, rej, rw, wrong = (sum(r["methods"][m][k] for r in rs) for k in ("pairs", "rejected", "rejected_wrong",
                                                                                  "wrong"))
                rej_s = f"{rej} of {n} ({100 * rej / max(n, 1):.1f} %)"
                wr_s = f"{rw} of {rej} (all pairs: {wrong} of {n} wrong)"
                chosen = sum(r["methods"][m].get("chosen", 0) for r in rs)
                if chosen:
                    right = sum(r["methods"][m].get("chosen_right", 0) for r in rs)
                    wr_s += f"; {chosen} searched translations taken, {right} within 0.3 m"
            plan = ["", "", ""]
            if "iou" in rs[0]["methods"][m]:
                plan = [f"{_mean(rs, m, 'room_iou'):.3f}", f"{_mean(rs, m, 'iou'):.3f}",
                        f"{_mean(rs, m, 'rooms'):.1f} ({np.mean([r['rooms_true'] for r in rs]):.1f})"]
            lines.append(f"| {label} | {m} | {ate} | {rej_s} | {wr_s} | " + " | ".join(plan) + " |")
    lines.append("")
    lines.append("| tour | panoramas / rooms | pairs (same room) | ATE odometry -> graph (m) | ratio | floor-plan IoU "
                 "single view / odometry / graph | graph - single view (points) |")
    lines.append("|---|---|---|---|---|---|---|")
    for r in rows + ([zind] if zind else []) + list(more_zind):
        mm = r["methods"]
        a0, a1 = mm[ODO]["ate_m"], mm[GRAPH]["ate_m"]
        i0, i1, i2 = (mm[k]["iou"] for k in (SV, ODO, GRAPH))
        lines.append(f"| {r['tour']} | {r['panoramas']} / {r['rooms_true']} | {r['pairs']} ({r['same_room_pairs']}) | "
                     f"{a0:.3f} -> {a1:.3f} | {a1 / max(a0, 1e-9):.2f} | {i0:.3f} / {i1:.3f} / {i2:.3f} | "
                     f"{100 * (i2 - i0):+.1f} |")
    ratios = [r["methods"][GRAPH]["ate_m"] / max(r["methods"][ODO]["ate_m"], 1e-9) for r in rows]
    gains = [100 * (r["methods"][GRAPH]["iou"] - r["methods"][SV]["iou"]) for r in rows]
    lines.append("")
    if rows:
        lines.append(f"Synthetic: ATE graph / odometry: mean of the tours {_mean(rows, GRAPH, 'ate_m'):.3f} / "
                     f"{_mean(rows, ODO, 'ate_m'):.3f} m = {_mean(rows, GRAPH, 'ate_m') / _mean(rows, ODO, 'ate_m'):.2f}; "
                     f"per tour median {np.median(ratios):.2f} (target <= 0.33: met in {sum(x <= 1 / 3 for x in ratios)} of "
                     f"{len(rows)}). Floor-plan IoU graph - odometry+single-view: mean {np.mean(gains):+.1f} points "
                     f"(target >= +10: met in {sum(g >= 10 for g in gains)} of {len(rows)}).")
    zs = ([zind] if zind else []) + list(more_zind)
    if len(zs) > 1:
        zr = [r["methods"][GRAPH]["ate_m"] / max(r["methods"][ODO]["ate_m"], 1e-9) for r in zs]
        zg = [100 * (r["methods"][GRAPH]["iou"] - r["methods"][SV]["iou"]) for r in zs]
        lines.append(f"ZInD over {len(zs)} drift seeds: ATE {_mean(zs, ODO, 'ate_m'):.3f} -> {_mean(zs, GRAPH, 'ate_m'):.3f} m "
                     f"(ratio of the means {_mean(zs, GRAPH, 'ate_m') / _mean(zs, ODO, 'ate_m'):.2f}; per seed "
                     f"{', '.join(f'{x:.2f}' for x in zr)}); floor-plan IoU graph - odometry+single-view: mean "
                     f"{np.mean(zg):+.1f} points (per seed {', '.join(f'{x:+.1f}' for x in zg)}).")
    text = "\n".join(lines)
    print(text)
    return text


def _align_config(args) -> Optional[AlignConfig]:
    """The registration's options: the default, or with --spread-weight set."""
    return None if args.spread_weight is None else AlignConfig(spread_weight=args.spread_weight)


def synthetic_main(args) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    state: Dict[str, Any] = {}

    def psmnet():
        if "psmnet" not in state:
            state["psmnet"] = cli.EstimatorMeasure(args.checkpoint, "cpu", args.num_threads,
                                                   pose_refinement=args.pose_refinement,
                                                   translation_search_m=args.translation_search_m,
                                                   single_view_threshold=args.single_view_threshold,
                                                   align_config=_align_config(args), boundary_snap=args.boundary_snap,
                                                   search_registered=args.search_registered)
        return state["psmnet"]


    pairing = PairingConfig(args.max_pair_distance)
    tag = cache_tag(args.max_pair_distance, args.pose_refinement, args.translation_search_m, args.spread_weight,
                    args.boundary_snap, args.search_registered)
    rows = []
    t_start = time.time()
    for k in range(args.synthetic_from, args.synthetic):
        t0 = time.time()
        name = f"seed_{k:02d}"
        tour = synthetic_tour(k, args.out / "tours" / name, args.width)
        t_render = time.time() - t0
        ms, sv, secs = measure_tour(tour, args.out / f"{name}_{args.width}_{tag}", select_pairs(tour, pairing),
                                             psmnet, args)
        row = score_tour(name, tour, ms, sv, args.wrong_m, args.wrong_deg)
        row.update({"render_seconds": t_render, "estimate_seconds": secs})
        rows.append(row)
        g = row["methods"]
        print(f"{name}: {len(tour)} panoramas, {len(tour.rooms_true)} rooms, {len(ms)} pairs ({secs:.0f} s): ATE "
              f"{g[ODO]['ate_m']:.3f} -> {g[GRAPH]['ate_m']:.3f} m, floor-plan IoU sv "
              f"{g[SV]['iou']:.3f} / odo {g[ODO]['iou']:.3f} / graph {g[GRAPH]['iou']:.3f}",
              flush=True)
        if args.budget_s and time.time() - t_start > args.budget_s:
            print(f"stopping after {len(rows)} tours: --budget-s {args.budget_s:g} s spent", flush=True)
            break
    zinds = []
    for seed in (args.zind_seeds if args.zind else []):
        tour = read_zind_tour(args.zind, DriftModel(), seed)
        ms, sv, secs = measure_tour(tour, args.out / f"zind_seed{seed}_{tag}", select_pairs(tour, pairing),
                                    psmnet, args)
        zinds.append(score_tour(f"ZInD sample (drift seed {seed})", tour, ms, sv, args.wrong_m, args.wrong_deg))
        zinds[-1]["estimate_seconds"] = secs
    zind = zinds[0] if zinds else None  # the first drift seed is the main tables' ZInD row
    text = print_tables(rows, zind, args, zinds[1:])
    meta = {"command": " ".join(sys.argv), "width": args.width, "max_pair_distance_m": args.max_pair_distance,
            "pose_refinement": args.pose_refinement, "wrong_m": args.wrong_m, "wrong_deg": args.wrong_deg,
            "spread_weight": AlignConfig().spread_weight if args.spread_weight is None else args.spread_weight,
            "boundary_snap": args.boundary_snap, "search_registered": args.search_registered,
            "synthetic_tours": [args.synthetic_from, args.synthetic],
            "load_average": os.getloadavg(), "seconds": time.time() - t_start}
    atomic_write_text(args.out / "bench_synthetic.json",
                      json.dumps({"meta": meta, "synthetic": rows, "zind": zind, "zind_other_seeds": zinds[1:],
                                  "table": text}, indent=1) + "\n")
    return 0


def zind_study(args) -> int:
    """The earlier ZInD study (--tour): graph and room-grouping variants and controls per drift seed."""
    args.out.mkdir(parents=True, exist_ok=True)
    drift = DriftModel()
    measure = None
    rows = []
    for seed in args.seeds:
        tour = read_zind_tour(args.tour, drift, seed)
        pairs = select_pairs(tour, PairingConfig(args.max_pair_distance, args.same_room))
        pairing = f"{'room' if args.same_room else 'any'}_{args.max_pair_distance:g}"
        cache = args.out / f"measurements_seed{seed}_{pairing}_{args.pose_refinement}.json"
        t0 = time.time()
        data = _current(cache)
        if data is None:
            measure = measure or cli.EstimatorMeasure(args.checkpoint, "cpu", args.num_threads,
                                                          pose_refinement=args.pose_refinement)
            ms = [measure(tour, a, b, relative_guess(tour, a, b)) for a, b in pairs]
            seen = {i for m in ms if len(m.layout) >= 3 for i in (m.a, m.b)}
            singles = [measure(tour, i, i, np.zeros(3)) for i in range(len(tour)) if i not in seen]
            data = {"pairs": _to_json(ms), "singles": _to_json(singles), "seconds": time.time() - t0}
            atomic_write_text(cache, json.dumps(data))
        ms, singles = _from_json(data["pairs"]), _from_json(data["singles"])
        for name, (gcfg, room_iou) in VARIANTS.items():
            # the earlier study's rooms are the pair layouts' (and its single views only the unpaired panoramas')
            result, rooms, rooms_guess, _ = cli.solve(tour, ms, singles, drift, gcfg,
                                                      RoomConfig(iou_threshold=room_iou, layouts="pairs"),
                                                      candidate_cfg=None)
            s = cli.score(tour, result, rooms, rooms_guess)
            te, fp = s["trajectory_error"], s["floorplan"]
            rows.append({"seed": seed, "variant": name, "pairs": len(ms), "down_weighted": len(result.down_weighted),
                         "estimate_seconds": data["seconds"],
                         "ate_guess_m": te["guess"]["translation_rmse_m"],
                         "ate_guess_deg": te["guess"]["rotation_rmse_deg"],
                         "ate_opt_m": te["optimised"]["translation_rmse_m"],
                         "ate_opt_deg": te["optimised"]["rotation_rmse_deg"],
                         "iou_guess": fp["guess"]["iou"], "iou_opt": fp["optimised"]["iou"],
                         "room_iou_guess": fp["guess"]["mean_room_iou"],
                         "room_iou_opt": fp["optimised"]["mean_room_iou"],
                         "rooms_guess": len(rooms_guess), "rooms_opt": len(rooms)})
        # the pair estimates against their own guesses: does the estimator move a guess towards the truth?
        rels = [pose2d.compose(pose2d.invert(tour.true_poses[m.a]), tour.true_poses[m.b]) for m in ms]
        e_meas = [pose2d.pose_error(m.pose, r) for m, r in zip(ms, rels)]
        e_guess = [pose2d.pose_error(relative_guess(tour, m.a, m.b), r) for m, r in zip(ms, rels)]
        print(f"seed {seed}: pair poses, median error: guess {np.median([e[0] for e in e_guess]):.3f} m / "
              f"{np.median([e[1] for e in e_guess]):.2f} deg -> estimate {np.median([e[0] for e in e_meas]):.3f} m / "
              f"{np.median([e[1] for e in e_meas]):.2f} deg")
        # control: the same pairs and covariances, measured by the truth plus noise drawn from the covariance
        # (what the graph gives when the estimator's uncertainty is honest and its errors independent)
        rng = np.random.default_rng(1000 + seed)
        control = []
        for m in ms:
            rel = pose2d.compose(pose2d.invert(tour.true_poses[m.a]), tour.true_poses[m.b])
            noisy = pose2d.add_delta(rel, rng.multivariate_normal(np.zeros(3), np.asarray(m.covariance)))
            control.append(PairMeasurement(m.a, m.b, noisy, m.covariance, m.layout, m.translation_registered))
        result = optimise_tour(tour.guesses, control, drift, GraphConfig())
        ctl = fp_metrics.trajectory_error(result.poses, tour.true_poses)
        print(f"seed {seed}: control (truth + claimed-covariance noise): ATE {ctl['translation_rmse_m']:.3f} m / "
              f"{ctl['rotation_rmse_deg']:.2f} deg, {len(result.down_weighted)} down-weighted")
        # what a perfect estimator would give: exact pair poses on these pairs, and on every pair within the distance
        for what, prs in (("these pairs", [(m.a, m.b) for m in ms]),
                          ("all pairs within the distance", select_pairs(tour, PairingConfig(args.max_pair_distance)))):
            exact = [measurement_from_truth(tour.true_poses, a, b) for a, b in prs]
            ex = fp_metrics.trajectory_error(optimise_tour(tour.guesses, exact, drift, GraphConfig()).poses,
                                             tour.true_poses)
            print(f"seed {seed}: exact pair poses on {what} ({len(prs)}): ATE {ex['translation_rmse_m']:.3f} m / "
                  f"{ex['rotation_rmse_deg']:.2f} deg")
        # the layouts' own limit: the same rooms placed through the true poses
        h = float(np.median([p.camera_height for p in tour.panos]))
        polys = [r.polygon for r in build_rooms(ms + singles, tour.true_poses, h, RoomConfig(iou_threshold=0.5))]
        per_room = fp_metrics.per_room_iou(polys, tour.rooms_true)
        print(f"seed {seed}: rooms 0.5 through the true poses: {len(polys)} rooms, floor-plan IoU "
              f"{fp_metrics.floorplan_iou(polys, list(tour.rooms_true.values())):.3f}, mean room IoU "
              f"{np.mean([v['iou'] for v in per_room.values()]):.3f}")
    print("| seed | graph | pairs | down-weighted | ATE guess (m / deg) | ATE optimised (m / deg) | floor-plan IoU "
          "guess -> optimised | mean room IoU guess -> optimised | rooms guess / optimised |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']} | {r['variant']} | {r['pairs']} | {r['down_weighted']} | {r['ate_guess_m']:.3f} / "
              f"{r['ate_guess_deg']:.2f} | {r['ate_opt_m']:.3f} / {r['ate_opt_deg']:.2f} | {r['iou_guess']:.3f} -> "
              f"{r['iou_opt']:.3f} | {r['room_iou_guess']:.3f} -> {r['room_iou_opt']:.3f} | "
              f"{r['rooms_guess']} / {r['rooms_opt']} |")
    atomic_write_text(args.out / f"bench_{args.pose_refinement}.json", json.dumps(rows, indent=2) + "\n")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--synthetic", type=int, default=0,
                    help="benchmark synthetic tours up to seed N-1 (seeds --synthetic-from .. N-1)")
    ap.add_argument("--synthetic-from", type=int, default=0,
                    help="start at this tour seed (seeds K .. N-1; the sweep's choosing tours 20-39: 20 with N 40)")
    ap.add_argument("--zind", type=Path, default=None, help="with --synthetic: also this ZInD tour (evaluation only)")
    ap.add_argument("--zind-seeds", type=int, nargs="+", default=[0],
                    help="with --zind: the drift seeds of its guesses (the first is the main table's row)")
    ap.add_argument("--width", type=int, default=512, help="synthetic panorama width (height = width / 2)")
    ap.add_argument("--wrong-m", type=float, default=0.5, help="a pair measurement off by more is truly wrong")
    ap.add_argument("--wrong-deg", type=float, default=10.0, help="a pair measurement off by more is truly wrong")
    ap.add_argument("--budget-s", type=float, default=0.0, help="stop starting synthetic tours after this many s")
    ap.add_argument("--tour", type=Path, default=None, help="the earlier ZInD study: this ZInD tour over --seeds")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--same-room", action="store_true")
    ap.add_argument("--max-pair-distance", type=float, default=PairingConfig.max_distance_m)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--pose-refinement", choices=("sp2", "sp2+align"), default="sp2+align")
    ap.add_argument("--num-threads", type=int, default=1)
    add_cache_options(ap)
    args = ap.parse_args()
    if args.synthetic and not 0 <= args.synthetic_from < args.synthetic:
        ap.error(f"--synthetic-from {args.synthetic_from}: give a seed from 0 to --synthetic - 1 = {args.synthetic - 1}")
    if args.synthetic > 0 or args.zind is not None:
        return synthetic_main(args)
    if args.tour is None:
        ap.error("give --synthetic N (with --zind DIR) or --tour DIR")
    return zind_study(args)


if __name__ == "__main__":
    sys.exit(main())
