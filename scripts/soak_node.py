#!/usr/bin/env python3
"""Soak of psmnet_node: many pairs at the camera rate through two processes; memory and latency over time.

    nice -n 10 python scripts/soak_node.py [--pairs 500] [--rate 2] [--width 2048] [--estimator-ms 100]
        [--transports raw compressed] [--no-profile] [--out docs/img/soak_node.png] [--json out/soak.json]

The node runs in one process (scripts/bench_node.py serve, an estimator that answers after --estimator-ms),
a camera-side client in another publishes --pairs pairs of width x width/2 panoramas (rgb8 raw, or JPEG)
at --rate pairs per second with best-effort QoS, both under config/fastdds_large_images.xml unless
--no-profile. Every --sample-s seconds the client records the node's resident memory (VmRSS) and the
median latency (publish -> layout received) of the newest answers. The picture has one panel for memory
and one for latency, a line per transport; the summary prints the memory growth after warm-up.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Dict, List

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_node  # noqa: E402

COLOURS = {"raw": (200, 90, 30), "compressed": (40, 140, 40)}  # BGR


def _panel(img: np.ndarray, box, series: Dict[str, List[tuple]], ylabel: str, xmax: float) -> None:
    """Line plot of each (t, y) series inside box = (x0, y0, x1, y1) of img, with axes and ticks."""
    import cv2

    x0, y0, x1, y1 = box
    ys = [y for pts in series.values() for _, y in pts if np.isfinite(y)]
    if not ys:
        return
    lo, hi = 0.0, max(ys) * 1.15 or 1.0
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for k in range(6):
        v = lo + (hi - lo) * k / 5
        yy = int(y1 - (v - lo) / (hi - lo) * (y1 - y0))
        cv2.line(img, (x0, yy), (x1, yy), (225, 225, 225), 1)
        cv2.putText(img, f"{v:.0f}", (x0 - 58, yy + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for k in range(6):
        t = xmax * k / 5
        xx = int(x0 + t / xmax * (x1 - x0))
        cv2.putText(img, f"{t:.3g}", (xx - 12, y1 + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (x0, y0 - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for name, pts in series.items():
        good = [(t, y) for t, y in pts if np.isfinite(y)]
        poly = np.array([[int(x0 + t / xmax * (x1 - x0)), int(y1 - (y - lo) / (hi - lo) * (y1 - y0))]
                         for t, y in good], np.int32)
        if len(poly) > 1:
            cv2.polylines(img, [poly], False, COLOURS.get(name, (0, 0, 200)), 2, cv2.LINE_AA)


def draw(results: Dict[str, dict], path: Path, title: str) -> None:
    import cv2

    w, h = 1100, 640
    img = np.full((h, w, 3), 255, np.uint8)
    xmax = max((s[0] for r in results.values() for s in r["samples"]), default=1.0) or 1.0
    rss = {k: [(s[0], s[1]) for s in r["samples"]] for k, r in results.items()}
    lat = {k: [(s[0], s[2]) for s in r["samples"]] for k, r in results.items()}
    _panel(img, (80, 70, w - 30, 300), rss, "node resident memory (MB)", xmax)
    _panel(img, (80, 370, w - 30, 590), lat, "latency, publish -> layout received (ms, median of the newest 5)", xmax)
    cv2.putText(img, title, (80, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "seconds since the first pair", (w // 2 - 120, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1, cv2.LINE_AA)
    for i, name in enumerate(results):  # legend, right of the first panel's label
        x = w - 330 + 150 * i
        cv2.line(img, (x, 55), (x + 30, 55), COLOURS.get(name, (0, 0, 200)), 3)
        cv2.putText(img, name, (x + 38, 60), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def summary(name: str, r: dict) -> str:
    s = r["samples"]
    rss = np.array([x[1] for x in s], float)
    warm = max(1, len(rss) // 5)  # the first fifth is warm-up (allocator pools, first frames)
    d = r["diagnostics"]
    growth = rss[-1] - rss[warm] if len(rss) > warm else float("nan")
    return (f"{name:<10} answered {r['answered']}/{r['sent']}, dropped_busy {d.get('dropped_busy', '?')}, "
            f"lost {d.get('lost_total', '?')}, latency median {r['latency_ms_median']:.0f} ms "
            f"(p95 {r['latency_ms_p95']:.0f}); node RSS {rss[warm]:.0f} MB after warm-up -> {rss[-1]:.0f} MB at the end "
            f"(growth {growth:+.1f} MB, max {np.nanmax(rss):.0f} MB)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=500)
    p.add_argument("--rate", type=float, default=2.0, help="pairs per second (the camera rate)")
    p.add_argument("--width", type=int, default=2048)
    p.add_argument("--estimator-ms", type=float, default=100.0)
    p.add_argument("--transports", nargs="+", default=["raw", "compressed"], choices=("raw", "compressed"))
    p.add_argument("--no-profile", action="store_true")
    p.add_argument("--sample-s", type=float, default=5.0)
    p.add_argument("--out", default="docs/img/soak_node.png")
    p.add_argument("--json", default="")
    args = p.parse_args(argv)
    results = {}
    for k, transport in enumerate(args.transports):
        r = bench_node.run_two_processes(args.width, transport, "best_effort", args.pairs, not args.no_profile,
                                         domain=150 + (os.getpid() + k) % 40, rate=args.rate, wait=20.0,
                                         extra_client=("--sample-s", str(args.sample_s)),
                                         estimator_ms=args.estimator_ms, timeout=args.pairs / args.rate + 300)
        results[transport] = r
        print(summary(transport, r), flush=True)
    title = (f"psmnet_node soak: {args.pairs} pairs of {args.width}x{args.width // 2} at {args.rate:g} Hz, best effort, "
             f"{'default Fast DDS' if args.no_profile else 'fastdds_large_images.xml'}, estimator {args.estimator_ms:g} ms")
    draw(results, Path(args.out), title)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=1))
    print(f"picture: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
