"""Speed of the synthetic pair generator on one core: median seconds per pair (two panoramas + ground truth).

    python scripts/bench_synth.py [--runs 7]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402

from psmnet_core.synth import make_pair, sample_pair_geometry  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--runs", type=int, default=7)
    args = p.parse_args()
    cv2.setNumThreads(1)
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    make_pair(0, 256)  # warm-up (imports, caches)
    t = []
    for s in range(args.runs * 4):
        t0 = time.perf_counter()
        sample_pair_geometry(1000 + s)
        t.append(time.perf_counter() - t0)
    print(f"ground truth only      : median {statistics.median(t) * 1000:7.1f} ms/pair over {len(t)} seeds")
    for width in (512, 1024):
        t, c = [], []
        for s in range(args.runs):
            t0, c0 = time.perf_counter(), time.process_time()
            make_pair(1000 + s, width)
            t.append(time.perf_counter() - t0)
            c.append(time.process_time() - c0)
        print(f"{width // 2:4d}x{width:<4d} pair (render): median {statistics.median(t) * 1000:7.1f} ms/pair wall, "
              f"{statistics.median(c) * 1000:7.1f} ms CPU (wall min {min(t) * 1000:.1f}, max {max(t) * 1000:.1f}) "
              f"over {args.runs} seeds, one core")


if __name__ == "__main__":
    main()
