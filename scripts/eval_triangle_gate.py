"""Would rejecting pair factors by their triangles help the floor-plan graph? (measured, not built)

    python scripts/eval_triangle_gate.py --bench runs/bench_floorplan_blend [--tours 20]

Reads the synthetic tours and cached pair estimates of a ``scripts/bench_floorplan.py --synthetic`` run
(no network time) and, for each setting (tau_t m, tau_deg, share, least triangles), leaves out every pair
factor for which more than ``share`` of the triangles it closes with two other measured pairs do not
compose to its own measurement within tau_t / tau_deg (pairs in fewer triangles are kept), then solves the
graph as psmnet-floorplan does. Prints the mean ATE and floor-plan IoU over the tours against the graph
on all pairs (docs/floorplan.md, "Benchmark: synthetic tours").
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import List, Sequence, Tuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_floorplan as bench  # noqa: E402
from psmnet_core.floorplan.graph import GraphConfig, PairMeasurement  # noqa: E402
from psmnet_core.geometry import pose2d  # noqa: E402

SETTINGS = [(0.3, 5.0, 0.5, 2), (0.5, 5.0, 0.5, 2), (0.3, 5.0, 0.34, 2), (0.5, 8.0, 0.5, 1), (0.2, 3.0, 0.5, 2),
            (0.4, 5.0, 0.66, 2)]


def triangle_votes(ms: Sequence[PairMeasurement], tau_t: float, tau_deg: float) -> Tuple[np.ndarray, np.ndarray]:
    """Per pair: the triangles it closes that do not compose within the tolerances, and all it closes."""
    edge = {}
    for k, m in enumerate(ms):
        p = np.asarray(m.pose, float)
        edge[(m.a, m.b)], edge[(m.b, m.a)] = (k, p), (k, pose2d.invert(p))
    nodes = sorted({m.a for m in ms} | {m.b for m in ms})
    bad, total = np.zeros(len(ms)), np.zeros(len(ms))
    for i, j, l in itertools.combinations(nodes, 3):
        if (i, j) in edge and (j, l) in edge and (i, l) in edge:
            (kij, tij), (kjl, tjl), (kil, til) = edge[(i, j)], edge[(j, l)], edge[(i, l)]
            et, er = pose2d.pose_error(pose2d.compose(tij, tjl), til)
            for k in (kij, kjl, kil):
                total[k] += 1
                bad[k] += et > tau_t or er > tau_deg
    return bad, total


def gate(ms: Sequence[PairMeasurement], tau_t: float, tau_deg: float, share: float, least: int) -> List[PairMeasurement]:
    bad, total = triangle_votes(ms, tau_t, tau_deg)
    return [m for m, b, t in zip(ms, bad, total) if not (t >= least and b / t > share)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench", type=Path, required=True, help="--out folder of bench_floorplan.py --synthetic")
    ap.add_argument("--tours", type=int, default=20)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--tag", default="6_sp2+align", help="the cache files' tag (max pair distance, refinement)")
    args = ap.parse_args(argv)
    data = []
    for k in range(args.tours):
        name = f"seed_{k:02d}"
        cache = args.bench / f"{name}_{args.width}_{args.tag}"
        if not cache.with_name(cache.name + "_psmnet.json").is_file():
            raise SystemExit(f"{cache}_psmnet.json: no cached estimates; run scripts/bench_floorplan.py --synthetic first")
        tour = bench.synthetic_tour(k, args.bench / "tours" / name, args.width)
        ms, sv, _ = bench.measure_tour(tour, cache, None, None, SimpleNamespace(single_view_threshold=0.6))  # its bench's
        data.append((name, tour, ms, sv))

    def row(t, ms, sv):
        return bench._graph_row(t, ms, sv, GraphConfig(), [False] * len(ms))

    base = [row(t, ms, sv) for _, t, ms, sv in data]
    odo = [bench.score_tour(n, t, ms, sv, 0.5, 10.0)["methods"][bench.SV] for n, t, ms, sv in data]
    print(f"odometry ATE {np.mean([r['ate_m'] for r in odo]):.3f} m, odometry + single views plan "
          f"{np.mean([r['iou'] for r in odo]):.3f}; graph on all pairs: ATE {np.mean([r['ate_m'] for r in base]):.3f} m, "
          f"plan {np.mean([r['iou'] for r in base]):.3f}")
    for s in SETTINGS:
        kept = [(t, gate(ms, *s), sv, len(ms)) for _, t, ms, sv in data]
        rows = [row(t, k, sv) for t, k, sv, _ in kept]
        dropped = sum(n - len(k) for _, k, _, n in kept)
        print(f"tau {s[0]:g} m / {s[1]:g} deg, share {s[2]:g}, least {s[3]}: ATE {np.mean([r['ate_m'] for r in rows]):.3f} m, "
              f"plan {np.mean([r['iou'] for r in rows]):.3f}, {dropped} pairs left out", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
