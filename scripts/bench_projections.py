#!/usr/bin/env python3
"""Time the E2P / CP2 projections on this CPU: grid building and sampling a panorama into the top-down view.

    python scripts/bench_projections.py [--height 512] [--size 512] [--runs 20] [--threads 2]

Prints the median (and min / max) of ``--runs`` timed runs after ``--warmup`` untimed ones.
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, List, Optional

import torch

from psmnet_core.geometry import TopDownGrid
from psmnet_core.geometry import projections as PR


def _time(fn: Callable[[], object], runs: int, warmup: int) -> List[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--height", type=int, default=512, help="panorama height H (width 2H)")
    ap.add_argument("--channels", type=int, default=3)
    ap.add_argument("--size", type=int, default=512, help="top-down view size S")
    ap.add_argument("--fov", type=float, default=160.0)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    if args.runs < 1 or args.warmup < 0:
        ap.error("--runs must be >= 1 and --warmup >= 0")

    torch.set_num_threads(args.threads)
    grid = TopDownGrid(args.size, args.fov)
    gen = torch.Generator().manual_seed(0)
    pano = torch.rand(1, args.channels, args.height, 2 * args.height, generator=gen)
    pose = torch.tensor([[0.7, -0.4, 0.5]])
    e2p_cached = PR.e2p_grid(grid)

    def build_e2p():
        # the grid is cached in use; clear the caches so every run builds it from scratch
        PR._e2p_grid.cache_clear()
        PR._floor_points.cache_clear()
        return PR.e2p_grid(grid)

    cases = [
        ("E2P grid build (uncached)", build_e2p),
        ("E2P grid (cached lookup)", lambda: PR.e2p_grid(grid)),
        ("CP2 grid build (1 pose)", lambda: PR.cp2_grid(pose, grid)),
        ("sample_equirect (grid given)", lambda: PR.sample_equirect(pano, e2p_cached)),
        ("e2p() total", lambda: PR.e2p(pano, grid)),
        ("cp2() total", lambda: PR.cp2(pano, pose, grid)),
    ]
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, panorama {args.channels}x{args.height}x"
          f"{2 * args.height} -> top-down {args.size}x{args.size} (FoV {args.fov:g} deg), "
          f"median of {args.runs} runs after {args.warmup} warm-up")
    print(f"{'operation':32s} {'median ms':>10s} {'min ms':>9s} {'max ms':>9s}")
    with torch.no_grad():
        for name, fn in cases:
            t = _time(fn, args.runs, args.warmup)
            print(f"{name:32s} {statistics.median(t):10.3f} {min(t):9.3f} {max(t):9.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
