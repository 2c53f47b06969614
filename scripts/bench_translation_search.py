"""What the estimator's wide translation search costs: a tour's pairs timed with it on and off.

    OMP_NUM_THREADS=2 python scripts/bench_translation_search.py ../shared/data/zind_sample_000 --pairs 40 \
        [--radius-m 2.5] [--rounds 3] [--num-threads 2]

The first --pairs pairs psmnet-floorplan would estimate on the tour (a tour JSONL or a ZInD folder, drift seed 0)
go through two estimators built alike but for ``translation_search_m`` (0 and --radius-m), alternating pair by
pair and round by round so that both see the same load. Prints the median milliseconds of a pair with each,
over the pairs the search ran on (the registration failed and the yaw came from the wall lines) and over all,
and how many candidates the search found. The images are decoded once, before timing.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from psmnet_core.floorplan.cli import TRANSLATION_SEARCH_M  # noqa: E402
from psmnet_core.floorplan.pairs import PairingConfig, select_pairs  # noqa: E402
from psmnet_core.floorplan.tour import DriftModel, read_tour, relative_guess  # noqa: E402
from psmnet_core.image_decode import read_image_file  # noqa: E402
from psmnet_core.inference import PSMNetEstimator  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tour", type=Path)
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--radius-m", type=float, default=TRANSLATION_SEARCH_M)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--num-threads", type=int, default=2)
    args = ap.parse_args()
    tour = read_tour(args.tour, DriftModel(), 0)
    pairs = select_pairs(tour, PairingConfig())[: args.pairs]
    images = {i: read_image_file(tour.panos[i].image, what="panorama") for p in pairs for i in p}
    ests = {r: PSMNetEstimator(num_threads=args.num_threads, translation_search_m=r) for r in (0.0, args.radius_m)}
    times = {r: [[] for _ in pairs] for r in ests}
    searched, found = [False] * len(pairs), [0] * len(pairs)
    for rnd in range(args.rounds):
        for k, (a, b) in enumerate(pairs):
            order = (0.0, args.radius_m) if (rnd + k) % 2 == 0 else (args.radius_m, 0.0)
            for r in order:
                t0 = time.perf_counter()
                est = ests[r].estimate(images[a], images[b], relative_guess(tour, a, b), tour.panos[a].camera_height)
                times[r][k].append((time.perf_counter() - t0) * 1e3)
                if r > 0:
                    searched[k] = "translation_search" in est.timing_ms and est.timing_ms["translation_search"] > 0
                    found[k] = len(est.translation_candidates)
        print(f"round {rnd + 1} of {args.rounds} done", flush=True)
    med = {r: np.array([np.median(t) for t in times[r]]) for r in times}
    s = np.array(searched)
    print(f"{len(pairs)} pairs of {args.tour}; the search ran on {int(s.sum())}, finding {sum(found)} candidates "
          f"({sum(f > 0 for f in found)} pairs with any)")
    print("| pairs | without the search (ms) | with it (ms) | ratio |")
    print("|---|---|---|---|")
    for label, sel in (("searched", s), ("all", np.ones_like(s))):
        if sel.any():
            a, b = float(np.median(med[0.0][sel])), float(np.median(med[args.radius_m][sel]))
            print(f"| {label} ({int(sel.sum())}) | {a:.0f} | {b:.0f} | {b / a:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
