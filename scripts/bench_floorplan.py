"""Floor plans of a ZInD tour over several drift seeds: guess-only baseline against the pose graph.

    nice -n 10 python scripts/bench_floorplan.py --tour ../shared/data/zind_sample_000 --seeds 0 1 2 \
        --out runs/bench_floorplan --num-threads 1 [--same-room] [--checkpoint P]

Per seed the tour's guesses are drawn (psmnet_core.floorplan.tour.drift_poses), the pairs estimated once
with the shipped model (cached as JSON in --out, so variants of the graph and the rooms cost no network
time), and every variant is solved and scored as psmnet-floorplan does (cli.solve, cli.score). Prints a
Markdown table and writes --out/bench_<pose refinement>.json.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from psmnet_core.atomic_io import atomic_write_text  # noqa: E402
from psmnet_core.floorplan import cli  # noqa: E402
from psmnet_core.floorplan.graph import (GraphConfig, PairMeasurement, measurement_from_truth,  # noqa: E402
                                        optimise_tour)
from psmnet_core.geometry import pose2d  # noqa: E402
from psmnet_core.floorplan.pairs import PairingConfig, select_pairs  # noqa: E402
from psmnet_core.floorplan import metrics as fp_metrics  # noqa: E402
from psmnet_core.floorplan.rooms import RoomConfig, build_rooms  # noqa: E402
from psmnet_core.floorplan.tour import DriftModel, read_zind_tour, relative_guess  # noqa: E402

# (graph, room grouping IoU threshold)
VARIANTS = {
    "huber, rooms 0.3": (GraphConfig(), 0.3),
    "huber, rooms 0.5": (GraphConfig(), 0.5),
    "cauchy, rooms 0.5": (GraphConfig(robust="cauchy"), 0.5),
}


def _to_json(ms):
    return [{"a": m.a, "b": m.b, "pose": m.pose.tolist(), "covariance": np.asarray(m.covariance).tolist(),
             "layout": np.asarray(m.layout).tolist()} for m in ms]


def _from_json(rows):
    return [PairMeasurement(r["a"], r["b"], np.array(r["pose"]), np.array(r["covariance"]),
                            np.array(r["layout"], np.float64).reshape(-1, 2)) for r in rows]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tour", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--same-room", action="store_true")
    ap.add_argument("--max-pair-distance", type=float, default=PairingConfig.max_distance_m)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--pose-refinement", choices=("sp2", "sp2+align"), default="sp2+align")
    ap.add_argument("--num-threads", type=int, default=1)
    args = ap.parse_args()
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
        if cache.is_file():
            data = json.loads(cache.read_text())
        else:
            measure = measure or cli.EstimatorMeasure(args.checkpoint, "cpu", args.num_threads,
                                                          pose_refinement=args.pose_refinement)
            ms = [measure(tour, a, b, relative_guess(tour, a, b)) for a, b in pairs]
            seen = {i for m in ms if len(m.layout) >= 3 for i in (m.a, m.b)}
            singles = [measure(tour, i, i, np.zeros(3)) for i in range(len(tour)) if i not in seen]
            data = {"pairs": _to_json(ms), "singles": _to_json(singles), "seconds": time.time() - t0}
            atomic_write_text(cache, json.dumps(data))
        ms, singles = _from_json(data["pairs"]), _from_json(data["singles"])
        for name, (gcfg, room_iou) in VARIANTS.items():
            result, rooms, rooms_guess = cli.solve(tour, ms, singles, drift, gcfg, RoomConfig(iou_threshold=room_iou))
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
            control.append(PairMeasurement(m.a, m.b, noisy, m.covariance, m.layout))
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


if __name__ == "__main__":
    sys.exit(main())
