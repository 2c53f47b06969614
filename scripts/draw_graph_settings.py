"""Floor plans of cached tours side by side under two graph settings (no network run).

    python scripts/draw_graph_settings.py --bench runs/bench_floorplan_yawonly --tours 3 13 \
        --zind ../shared/data/zind_sample_000 --left unregistered_translation_sigma_m=0 --translation-search-m 0 \
        --single-view-threshold 0.6 --out docs/img/yaw_only_pairs.png
    python scripts/draw_graph_settings.py --bench runs/bench_floorplan_search --tours 4 5 --left "" \
        --left-without-search --single-view-threshold 0.6 --out docs/img/translation_search.png
    python scripts/draw_graph_settings.py --bench runs/bench_floorplan_search --tours 21 --zind ../shared/data/zind_sample_000 \
        --left "" --left-single-view-threshold 0.6 --out docs/img/single_view_threshold.png

Reads the pair estimates and single views that ``scripts/bench_floorplan.py --out BENCH`` cached (as
``sweep_graph_settings.py`` does), solves each tour with ``GraphConfig(**LEFT)`` and with ``GraphConfig()``
(the default; with ``--left-without-search`` the left column is solved once, without the translation search's
candidates), and writes one row per tour: the left setting's floor plan beside the default's, each drawn
by psmnet-floorplan's own picture (``floorplan.output.draw_floorplan``: rooms, true rooms in grey, the
guessed path orange, the optimised one blue, the true one black, pair edges by their final weight), with
the trajectory error and the floor-plan IoU written above it.
"""
from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_floorplan as bf  # noqa: E402
import sweep_graph_settings as sg  # noqa: E402
from psmnet_core.floorplan import cli  # noqa: E402
from psmnet_core.floorplan.candidates import CandidateConfig  # noqa: E402
from psmnet_core.floorplan.graph import GraphConfig  # noqa: E402
from psmnet_core.floorplan.output import draw_floorplan  # noqa: E402
from psmnet_core.floorplan.rooms import RoomConfig  # noqa: E402
from psmnet_core.floorplan.tour import DriftModel, read_zind_tour  # noqa: E402
from psmnet_core.viz import write_png  # noqa: E402


def panel(name: str, tour, ms, sv, cfg: GraphConfig, label: str, size: int,
          candidate_cfg: Optional[CandidateConfig] = CandidateConfig()) -> np.ndarray:
    result, rooms, _, used = cli.solve(tour, ms, sv, DriftModel(), cfg, RoomConfig(), candidate_cfg)
    s = cli.score(tour, result, rooms, [])
    img = draw_floorplan(tour, rooms, result.poses, used, result.pairs, size=size, true_rooms=list(tour.rooms_true.values()))
    te = s["trajectory_error"]
    text = (f"{name}, {label}: ATE {te['guess']['translation_rmse_m']:.2f} -> {te['optimised']['translation_rmse_m']:.2f} m, "
            f"plan IoU {s['floorplan']['optimised']['iou']:.3f}")
    head = np.full((36, img.shape[1], 3), 255, np.uint8)
    cv2.putText(head, text, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([head, img])


def _setting(text: str) -> dict:
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        k, _, v = item.partition("=")
        out[k.strip()] = ast.literal_eval(v.strip())
    return out


def _fit(img: np.ndarray, h: int, w: int) -> np.ndarray:
    out = np.full((h, w, 3), 255, np.uint8)
    out[: img.shape[0], : img.shape[1]] = img
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bench", type=Path, required=True)
    ap.add_argument("--tours", type=int, nargs="*", default=[], help="synthetic tour seeds")
    ap.add_argument("--zind", type=Path, default=None, help="also the ZInD tour (drift seed 0)")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--left", default="unregistered_translation_sigma_m=0",
                    help="GraphConfig fields of the left column, FIELD=VALUE,... (the right one is the default)")
    ap.add_argument("--left-without-search", action="store_true",
                    help="the left column without the translation search's candidates (the graph solved once)")
    bf.add_cache_options(ap)
    ap.add_argument("--left-single-view-threshold", type=float, default=None,
                    help="the left column's rooms from the single views cached at this floor level instead")
    ap.add_argument("--size", type=int, default=700)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    try:
        left = GraphConfig(**_setting(args.left))
    except (TypeError, ValueError, SyntaxError) as exc:
        raise SystemExit(f"--left {args.left!r}: {exc}")
    tag = bf.cache_tag(translation_search_m=args.translation_search_m, spread_weight=args.spread_weight,
                       boundary_snap=args.boundary_snap)
    # (name, cache, the tour's maker) of each tour drawn
    wanted = [(f"synthetic tour {k}", args.bench / f"seed_{k:02d}_{args.width}_{tag}",
               lambda k=k: bf.synthetic_tour(k, args.bench / "tours" / f"seed_{k:02d}", args.width)) for k in args.tours]
    if args.zind:
        wanted.append(("ZInD", args.bench / f"zind_seed0_{tag}", lambda: read_zind_tour(args.zind, DriftModel(), 0)))
    if not wanted:
        raise SystemExit("nothing to draw: give --tours and/or --zind")
    tours = [(name, *sg.cached(cache, make, args.single_view_threshold)) for name, cache, make in wanted]
    left_sv = [None] * len(tours)
    if args.left_single_view_threshold is not None:
        left_sv = [bf.measure_tour(t[1], cache, None, None,
                                   SimpleNamespace(single_view_threshold=args.left_single_view_threshold))[1]
                   for t, (_, cache, _) in zip(tours, wanted)]
    rows = []
    for (name, tour, ms, sv), sv_left in zip(tours, left_sv):
        label = args.left + (" without the search" if args.left_without_search else "")
        if args.left_single_view_threshold is not None:
            label += f" single views at {args.left_single_view_threshold:g}"
        a = panel(name, tour, ms, sv if sv_left is None else sv_left, left, label.strip(", ") or "default", args.size,
                  None if args.left_without_search else CandidateConfig())
        b = panel(name, tour, ms, sv, GraphConfig(), "default", args.size)
        h = max(a.shape[0], b.shape[0])
        rows.append(np.hstack([_fit(a, h, a.shape[1]), np.full((h, 8, 3), 200, np.uint8), _fit(b, h, b.shape[1])]))
    w = max(r.shape[1] for r in rows)
    write_png(args.out, np.vstack([_fit(r, r.shape[0], w) for r in rows]))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
