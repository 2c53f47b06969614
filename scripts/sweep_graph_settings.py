"""The pose graph's settings swept over the floor-plan benchmark's cached estimates (no network run).

    python scripts/sweep_graph_settings.py --bench runs/bench_floorplan_now --tours 20-39 \
        --floor-m 0,0.05 --floor-deg 1 --robust-k 1.345,2,3,5,8 [--unregistered-sigma-m 0,1,3,10,100]
        [--search-gate 0,4,9,16,25] [--translation-search-m 0] [--zind ../shared/data/zind_sample_000]
        [--zind-seeds 0 1 2 3 4] [--zind-bench DIR] [--search-registered --ambiguous-margin off,0.05]

Reads the pair estimates and single views that ``scripts/bench_floorplan.py --out BENCH`` cached for the
synthetic tours (seeds as given; the tours must be under BENCH/tours) and, with ``--zind``, for the ZInD tour,
and prints for each setting (Huber's k, the floor added to the pair covariances, the translation sigma of
the pairs whose registration failed, the gate of the translation search's candidates) the mean trajectory error
after the graph, its ratio to the odometry's, and the mean floor-plan IoU, as psmnet-floorplan scores them.
Measured in docs/floorplan.md ("The graph's settings").
"""
from __future__ import annotations

import argparse
import itertools
import sys
from typing import List, Optional
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_floorplan as bf  # noqa: E402
from psmnet_core.floorplan import cli  # noqa: E402
from psmnet_core.floorplan.candidates import CandidateConfig  # noqa: E402
from psmnet_core.floorplan.graph import GraphConfig  # noqa: E402
from psmnet_core.floorplan.tour import DriftModel, read_zind_tour  # noqa: E402


def _floats(text: str) -> list:
    return [float(x) for x in text.split(",")]


def cached(cache: Path, make_tour, single_view_threshold: float = cli.SINGLE_VIEW_THRESHOLD):
    """The tour ``make_tour()`` and the pair estimates and single views (at ``single_view_threshold``)
    bench_floorplan.py cached for it (its own reader, no network); checked before the tour is made, so a
    missing cache renders nothing."""
    if not cache.with_name(cache.name + "_psmnet.json").is_file():
        raise SystemExit(f"{cache}_psmnet.json: no cached estimates; run scripts/bench_floorplan.py first")
    tour = make_tour()
    ms, sv, _ = bf.measure_tour(tour, cache, None, None, SimpleNamespace(single_view_threshold=single_view_threshold))
    return tour, ms, sv


def _margins(text: str) -> List[Optional[float]]:
    return [None if x == "off" else float(x) for x in text.split(",")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bench", type=Path, required=True)
    ap.add_argument("--tours", default="0-19", help="synthetic tour seeds, FIRST-LAST")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--floor-m", type=_floats, default=[0.05])
    ap.add_argument("--floor-deg", type=_floats, default=[1.0])
    ap.add_argument("--robust-k", type=_floats, default=[1.345])
    ap.add_argument("--unregistered-sigma-m", type=_floats, default=[GraphConfig().unregistered_translation_sigma_m],
                    help="translation sigmas of the pairs without a registered translation (0: as measured)")
    ap.add_argument("--search-gate", type=_floats, default=[CandidateConfig().gate],
                    help="gates of the translation search's candidates (0: the graph without them)")
    ap.add_argument("--candidate-floor-m", type=_floats, default=[CandidateConfig().covariance_floor_m],
                    help="sigmas added to a taken candidate's translation covariance")
    ap.add_argument("--candidate-min-score", type=_floats, default=[CandidateConfig().min_score],
                    help="least registration score of a taken candidate")
    ap.add_argument("--ambiguous-margin", type=_margins, default=[CandidateConfig().ambiguous_margin],
                    help="CandidateConfig.ambiguous_margin values, 'off' for None (needs --search-registered caches)")
    ap.add_argument("--ambiguous-distance-m", type=_floats, default=[CandidateConfig().ambiguous_distance_m])
    bf.add_cache_options(ap)
    ap.add_argument("--zind", type=Path, default=None)
    ap.add_argument("--zind-seeds", type=int, nargs="+", default=[0],
                    help="drift seeds of the ZInD tour (their means are printed)")
    ap.add_argument("--zind-bench", type=Path, default=None,
                    help="the folder of the ZInD tour's cached estimates (default: --bench; bench_floorplan.py's "
                    "--out of a run with --zind)")
    args = ap.parse_args()
    if any(m is not None for m in args.ambiguous_margin) and not args.search_registered:
        ap.error("--ambiguous-margin needs the caches of a --search-registered benchmark (give --search-registered): "
                 "without them no registered pair has candidates and the margin does nothing")
    tag = bf.cache_tag(translation_search_m=args.translation_search_m, spread_weight=args.spread_weight,
                       boundary_snap=args.boundary_snap, search_registered=args.search_registered)
    lo, hi = (int(x) for x in args.tours.split("-"))
    tours = []
    for k in range(lo, hi + 1):
        name = f"seed_{k:02d}"
        tours.append(cached(args.bench / f"{name}_{args.width}_{tag}",
                            lambda: bf.synthetic_tour(k, args.bench / "tours" / name, args.width),
                            args.single_view_threshold))
    zinds = []
    for seed in (args.zind_seeds if args.zind else []):
        zinds.append(cached((args.zind_bench or args.bench) / f"zind_seed{seed}_{tag}",
                            lambda: read_zind_tour(args.zind, DriftModel(), seed), args.single_view_threshold))
    zind_odo = [bf._ate(t.guesses, t)["ate_m"] for t, _, _ in zinds]
    odo = np.mean([bf._ate(t.guesses, t)["ate_m"] for t, _, _ in tours])
    print(f"| floor (m / deg) | Huber k | unregistered sigma (m) | search gate / candidate floor (m) / min score "
          f"| ambiguous margin / distance (m) | synthetic ATE (m) | ratio | plan IoU | searched taken (within 0.3 m) |"
          + (f" ZInD ATE (m), mean of {len(zinds)} | ratio | ZInD plan | ZInD taken (within 0.3 m) |" if zinds else ""))
    print("|---|---|---|---|---|---|---|---|---|" + ("---|---|---|---|" if zinds else ""))
    # the margin "off" once, not once per distance
    ambiguity = [(None, CandidateConfig().ambiguous_distance_m)] if None in args.ambiguous_margin else []
    ambiguity += [(m, d) for m in args.ambiguous_margin if m is not None for d in args.ambiguous_distance_m]
    for fm, fd, k, us, gate, cf, cs, (am, ad) in itertools.product(
            args.floor_m, args.floor_deg, args.robust_k, args.unregistered_sigma_m, args.search_gate,
            args.candidate_floor_m, args.candidate_min_score, ambiguity):
        cfg = GraphConfig(robust_k=k, pair_sigma_floor_m=fm, pair_sigma_floor_deg=fd,
                          unregistered_translation_sigma_m=us)
        ccfg = (CandidateConfig(gate=gate, covariance_floor_m=cf, min_score=cs, ambiguous_margin=am,
                                ambiguous_distance_m=ad) if gate > 0 else None)
        rows = [bf._graph_row(t, ms, sv, cfg, [False] * len(ms), candidate_cfg=ccfg) for t, ms, sv in tours]
        ate, iou = np.mean([r["ate_m"] for r in rows]), np.mean([r["iou"] for r in rows])
        taken = f"{sum(r['chosen'] for r in rows)} ({sum(r['chosen_right'] for r in rows)})"
        amb = "off" if am is None else f"{am:g} / {ad:g}"
        line = (f"| {fm:g} / {fd:g} | {k:g} | {us:g} | {gate:g} / {cf:g} / {cs:g} | {amb} | {ate:.3f} | {ate / odo:.2f} "
                f"| {iou:.3f} | {taken} |")
        if zinds:
            zs = [bf._graph_row(t, ms, sv, cfg, [False] * len(ms), candidate_cfg=ccfg) for t, ms, sv in zinds]
            line += (f" {np.mean([z['ate_m'] for z in zs]):.3f} | "
                     f"{np.mean([z['ate_m'] for z in zs]) / np.mean(zind_odo):.2f} | "
                     f"{np.mean([z['iou'] for z in zs]):.3f} | {sum(z['chosen'] for z in zs)} "
                     f"({sum(z['chosen_right'] for z in zs)}) |")
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
