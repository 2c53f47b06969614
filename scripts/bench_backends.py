"""Benchmark the estimator's two backends, eager PyTorch and ONNX Runtime, on this machine.

    python scripts/bench_backends.py [--rounds 3] [--iters 5] [--sizes 128,256] [--no-int8] [--accuracy-pairs 30]

Each configuration (backend x threads x batch x model size) runs in its own process, so its peak
memory (max RSS) is its own; the configurations are interleaved round by round, so that a busy
machine slows them alike. Per configuration the table gives the median over rounds of the per-pair
time of each stage the estimator reports (resize, network, boundary registration, polygon) and end
to end, for 512 x 1024 panoramas with a noisy pose guess, the default ``sp2+align``. Size 128 is the
shipped model; other sizes are the same small model at that input height (randomly initialised:
the timing does not depend on the weights) and a top-down view of the same size. Timings are only
comparable on a quiet machine: with another process busy, two torch threads can be slowed many times
over (OpenMP threads wait for each other), so run it alone.

Besides the float32 graphs, ``onnxruntime int8`` runs the same graphs quantised (``psmnet-export
--quantize int8``); its speed-up columns compare it, round by round, with PyTorch and with the
float32 graphs. ``--accuracy-pairs N`` then runs the three backends (one thread) on N synthetic pairs
of seeds ACCURACY_SEED.. (256 x 512, the paper's pose noise) and prints each one's pose error and
layout IoU against the ground truth, and how far the int8 graphs' poses and layouts are from the
float32 graphs'. ``--rounds 0`` skips the timing.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

REPO = Path(__file__).resolve().parents[1]
STAGES = ("preprocess_ms", "model_ms", "align", "postprocess_ms", "total_ms")
ACCURACY_SEED = 4_000_000  # synthetic pairs of the accuracy comparison (away from training and test seeds)


def _checkpoint_for(size: int, folder: Path) -> str:
    """The shipped checkpoint at 128, else the same configuration at another size (random weights)."""
    from psmnet_core.checkpoint import load_checkpoint, save_checkpoint
    from psmnet_core.inference import DEFAULT_CHECKPOINT
    from psmnet_core.model import PSMNet, PSMNetConfig

    ckpt = load_checkpoint(DEFAULT_CHECKPOINT)
    cfg = PSMNetConfig.from_dict(ckpt.config)
    if cfg.equi_height == size:
        return str(DEFAULT_CHECKPOINT)
    path = folder / f"psmnet_{size}.pt"
    if not path.exists():
        import torch

        torch.manual_seed(0)
        cfg = PSMNetConfig.from_dict({**cfg.to_dict(), "equi_height": size, "topdown_size": size})
        save_checkpoint(path, cfg.to_dict(), PSMNet(cfg).state_dict(), {"steps": 0, "data": "benchmark only"})
    return str(path)


def make_pairs(path: Path, n: int = 4) -> None:
    """The benchmark's 512 x 1024 pairs, rendered once in the parent (the renderer's memory is not the estimator's)."""
    from psmnet_core.synth import make_pair

    arrays = {}
    for k in range(n):
        p = make_pair(500 + k, width=1024)
        arrays[f"a{k}"], arrays[f"b{k}"] = p.anchor_rgb, p.secondary_rgb
        arrays[f"g{k}"] = np.asarray(p.pose) + np.array([0.3, -0.2, 0.25])
        arrays[f"h{k}"] = np.array(p.camera_height)
    np.savez(path, **arrays)


def worker(backend: str, threads: int, batch: int, checkpoint: str, onnx_dir: str, iters: int) -> Dict[str, Any]:
    import torch

    from psmnet_core.inference import PSMNetEstimator

    torch.set_num_threads(threads)
    est = PSMNetEstimator(checkpoint, num_threads=threads, backend=backend,
                          onnx_dir=onnx_dir if backend == "onnxruntime" else None)
    data = np.load(Path(onnx_dir).parent / "pairs.npz")
    pairs = [(data[f"a{k}"], data[f"b{k}"], data[f"g{k}"], float(data[f"h{k}"])) for k in range(batch)]
    for _ in range(3):  # warm-up: first-run allocations, oneDNN kernel choice, ORT graph optimisation
        est.estimate_batch(pairs)
    rows: List[Dict[str, float]] = []
    for _ in range(iters):
        t0 = time.perf_counter()
        res = est.estimate_batch(pairs)
        wall = (time.perf_counter() - t0) * 1e3 / batch
        row = {k: float(np.mean([r.timing_ms.get(k, 0.0) for r in res])) for k in STAGES}
        row["wall_ms"] = wall
        rows.append(row)
    out = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    out["peak_rss_mb"] = _peak_rss_mb()
    return out


def _peak_rss_mb() -> float:
    """This process's peak resident memory: VmHWM, which starts anew at exec (ru_maxrss keeps the parent's)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def accuracy(checkpoint: str, onnx_dirs: Dict[str, str], n: int) -> None:
    """Pose error and layout IoU of each backend on n synthetic pairs, and int8 against float32."""
    import torch

    from psmnet_core.layout import metrics
    from psmnet_core.geometry import pose2d
    from psmnet_core.inference import PSMNetEstimator
    from psmnet_core.synth import make_pair
    from psmnet_core.synth.export import pose_guess

    torch.set_num_threads(1)
    ests = {"torch": PSMNetEstimator(checkpoint, num_threads=1)}
    for name, folder in onnx_dirs.items():
        ests[name] = PSMNetEstimator(checkpoint, num_threads=1, backend="onnxruntime", onnx_dir=folder)
    rows: Dict[str, List[tuple]] = {k: [] for k in ests}
    diff: List[tuple] = []
    for k in range(n):
        seed = ACCURACY_SEED + k
        pair = make_pair(seed, width=512)
        guess = pose_guess(seed, pair.pose)
        got = {}
        for name, est in ests.items():
            got[name] = est.estimate(pair.anchor_rgb, pair.secondary_rgb, guess, pair.camera_height)
            t, r = pose2d.pose_error(got[name].pose, pair.pose)
            rows[name].append((float(t), float(r), metrics.iou_2d(got[name].layout, pair.joint_layout)))
        if "onnxruntime" in got and "onnxruntime int8" in got:
            a, b = got["onnxruntime"], got["onnxruntime int8"]
            t, r = pose2d.pose_error(b.pose, a.pose)
            diff.append((float(t), float(r), metrics.iou_2d(a.layout, b.layout)))
    print(f"\n{n} synthetic pairs (seeds {ACCURACY_SEED}..{ACCURACY_SEED + n - 1}, 256 x 512, paper noise, sp2+align):\n")
    print("| backend | pose error t (m), median | rot (deg), median | layout 2D IoU, mean | median |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        a = np.array(r)
        print(f"| {name} | {np.median(a[:, 0]):.3f} | {np.median(a[:, 1]):.2f} | {100 * a[:, 2].mean():.1f} % "
              f"| {100 * np.median(a[:, 2]):.1f} % |")
    if diff:
        d = np.array(diff)
        print(f"\nint8 against float32 ORT: pose difference median {np.median(d[:, 0]):.4f} m "
              f"(max {d[:, 0].max():.3f}), {np.median(d[:, 1]):.3f} deg (max {d[:, 1].max():.2f}); layout IoU between "
              f"them mean {100 * d[:, 2].mean():.1f} %, min {100 * d[:, 2].min():.1f} %; pairs whose pose moved more "
              f"than 5 cm or 1 deg: {int(((d[:, 0] > 0.05) | (d[:, 1] > 1.0)).sum())}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--iters", type=int, default=5, help="timed runs per configuration and round")
    ap.add_argument("--sizes", default="128,256", help="input heights of the model (128: the shipped model)")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--batches", default="1,4")
    ap.add_argument("--no-int8", dest="int8", action="store_false", help="leave out the int8 graphs")
    ap.add_argument("--accuracy-pairs", type=int, default=0, help="then compare the backends' accuracy on N pairs")
    ap.add_argument("--worker", nargs=6, metavar=("BACKEND", "THREADS", "BATCH", "CKPT", "ONNX", "ITERS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        b, t, n, ck, ox, it = args.worker
        print(json.dumps(worker(b, int(t), int(n), ck, ox, int(it))))
        return 0

    sys.path.insert(0, str(REPO))
    from psmnet_core.onnx_export import export_onnx

    tmp = Path(tempfile.mkdtemp(prefix="bench_backends."))
    make_pairs(tmp / "pairs.npz", max(int(b) for b in args.batches.split(",")))
    configs = []
    folders: Dict[int, Dict[str, str]] = {}
    for size in (int(s) for s in args.sizes.split(",")):
        ck = _checkpoint_for(size, tmp)
        ox = tmp / f"onnx_{size}"
        export_onnx(ck, ox)
        folders[size] = {"torch": str(ox), "onnxruntime": str(ox)}
        if args.int8:
            export_onnx(ck, tmp / f"onnx_{size}_int8", quantize="int8")
            folders[size]["onnxruntime int8"] = str(tmp / f"onnx_{size}_int8")
        for threads in (int(t) for t in args.threads.split(",")):
            for batch in (int(b) for b in args.batches.split(",")):
                for backend, ox in folders[size].items():
                    configs.append((size, threads, batch, backend, ck, ox))
    results: Dict[tuple, List[Dict[str, float]]] = {c[:4]: [] for c in configs}
    for r in range(args.rounds):
        for size, threads, batch, backend, ck, ox in configs:
            env = dict(os.environ, OMP_NUM_THREADS=str(threads))
            proc = subprocess.run([sys.executable, __file__, "--worker", backend.split()[0], str(threads), str(batch), ck,
                                   ox, str(args.iters)], capture_output=True, text=True, env=env, cwd=REPO)
            if proc.returncode:
                print(proc.stderr[-2000:], file=sys.stderr)
                return 1
            results[(size, threads, batch, backend)].append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr)

    def speed_up(key: tuple, rows: List[Dict[str, float]], base: str) -> str:
        ref = results[(*key[:3], base)]
        ratios = [t["wall_ms"] / o["wall_ms"] for t, o in zip(ref, rows)]  # same round, side by side
        return f"{np.median(ratios):.2f}x"

    if args.rounds > 0:
        print("| input | threads | batch | backend | resize ms | network ms | registration ms | polygon ms | "
              "end to end ms/pair | peak RSS MB | speed-up over torch end to end | over ORT float32 |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for key, rows in results.items():
        if not rows:
            continue
        size, threads, batch, backend = key
        med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
        over_torch = speed_up(key, rows, "torch") if backend != "torch" else ""
        over_fp32 = speed_up(key, rows, "onnxruntime") if backend == "onnxruntime int8" else ""
        print(f"| {size} x {2 * size} | {threads} | {batch} | {backend} | {med['preprocess_ms']:.1f} | "
              f"{med['model_ms']:.1f} | {med['align']:.1f} | {med['postprocess_ms']:.1f} | {med['wall_ms']:.1f} | "
              f"{med['peak_rss_mb']:.0f} | {over_torch} | {over_fp32} |")
    if args.accuracy_pairs > 0:
        size = min(folders)
        accuracy(_checkpoint_for(size, tmp), {k: v for k, v in folders[size].items() if k != "torch"},
                 args.accuracy_pairs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
