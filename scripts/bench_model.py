"""Latency, size and memory of PSMNet inference for one pair, per stage.

    python scripts/bench_model.py [--checkpoint PATH] [--runs 10] [--threads 2] [--settings default paper]
    python scripts/bench_model.py --settings default large --train-steps 5   # + one training step's time

Stages: decode + resize (JPEG bytes of a 512 x 1024 panorama pair -> model-size
tensors), model (the network), post-processing (mask -> polygon). Medians over
``--runs`` timed runs after warm-up. Each setting runs in its own subprocess so
its peak resident memory (``ru_maxrss``) is its own; the CPU runs with
``--threads`` torch threads; CUDA is measured too when present.

Settings: ``default`` = PSMNetConfig() (the shipped size), ``large`` = the same
network width on 256 x 512 panoramas with a 256 x 256 top-down view, ``edges`` =
the default with the edge-orientation input channels (``edge_channels``),
``paper`` = the paper's 512 x 1024 panoramas / 512 x 512 top-down with a full ResNet-18.
``--train-steps K`` also times K training steps (forward, loss, backward, Adam;
batch ``--train-batch``, the training configs' 6) on one fixed batch of synthetic
pairs after a warm-up step, so data loading is not in it; peak memory then
includes training.
With ``--checkpoint`` the estimator is built from it as an entry point builds it, so the shipped
single-view model (or ``--single-view-checkpoint``) is blended in (``single_view_blend``) and timed as ``single_views``; two-way fusion
runs as in the estimator (on by default; ``--no-two-way`` for one way). Without ``--checkpoint`` the weights are random; post-processing is then also
timed on the ground-truth mask of a synthetic pair, which is what a trained
model's output resembles.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _pair_images():
    import numpy as np

    try:
        from psmnet_core.synth import make_pair

        p = make_pair(3, width=1024)
        return p.anchor_rgb, p.secondary_rgb, np.asarray(p.pose), float(p.camera_height), p
    except Exception:  # noqa: BLE001 - the benchmark works without the synthetic scenes
        rng = np.random.default_rng(0)
        img = lambda: rng.integers(0, 256, (512, 1024, 3), dtype=np.uint8)  # noqa: E731
        return img(), img(), np.array([1.0, 0.5, 0.3]), 1.6, None


def _config(setting: str):
    from psmnet_core.model import PSMNetConfig

    return {
        "default": PSMNetConfig(),
        "large": PSMNetConfig(equi_height=256, topdown_size=256),
        "edges": PSMNetConfig(edge_channels=True),
        "paper": PSMNetConfig.paper(),
    }[setting]


def _train_step_ms(model, cfg, steps: int, batch_size: int, device) -> float:
    """Median time of one optimiser step on a fixed batch of augmented synthetic pairs."""
    import torch

    from psmnet_core.experiments import train
    from psmnet_core.datasets import AugmentConfig, build_dataset, collate_pairs
    from psmnet_core.datasets.common import batch_to_device
    from psmnet_core.model import psmnet_loss

    ds = build_dataset({"kind": "synthetic", "base_seed": 10_000_000}, cfg.equi_height, cfg.grid,
                       augment=AugmentConfig(), seed=0)
    batch = batch_to_device(collate_pairs([ds[i] for i in range(batch_size)]), device)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    times = []
    for i in range(steps + 1):  # the first is a warm-up
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        out = train.forward(model, batch, cfg.single_view)
        psmnet_loss({k: v.float() for k, v in out.items()}, batch, cfg)["total"].backward()
        opt.step()
        if i:
            times.append((time.perf_counter() - t0) * 1e3)
    model.eval()
    return statistics.median(times)


def worker(setting: str, device: str, threads: int, runs: int, checkpoint: str | None, train_steps: int = 0,
           train_batch: int = 6, two_way: bool = False, mirror_tta: bool = True, single_view_blend: float = 0.5,
           single_view_checkpoint: str | None = None) -> dict:
    import cv2
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    from psmnet_core.checkpoint import build_model_from_checkpoint
    from psmnet_core.inference import PSMNetEstimator
    from psmnet_core.model import PSMNet, PSMNetConfig, count_parameters
    from psmnet_core.layout.postprocess import mask_to_polygon

    if checkpoint and setting == "default":
        # the estimator as shipped: with the single-view model blended in (single_view_blend) when it fits
        est = PSMNetEstimator(checkpoint, device=device, two_way=two_way, mirror_tta=mirror_tta,
                              single_view_blend=single_view_blend, single_view_checkpoint=single_view_checkpoint)
    else:
        cfg = _config(setting)
        torch.manual_seed(0)
        est = PSMNetEstimator(model=PSMNet(cfg), device=device, two_way=two_way, mirror_tta=mirror_tta)
    a, b, pose, h, synth = _pair_images()
    jpg_a = cv2.imencode(".jpg", cv2.cvtColor(a, cv2.COLOR_RGB2BGR))[1].tobytes()
    jpg_b = cv2.imencode(".jpg", cv2.cvtColor(b, cv2.COLOR_RGB2BGR))[1].tobytes()
    guess = pose + np.array([0.2, -0.2, 0.15])

    def decode(buf):
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    rss_after_import = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    times = {"decode_ms": [], "preprocess_ms": [], "line_yaw_ms": [], "model_ms": [], "single_view_ms": [],
             "align_ms": [], "postprocess_ms": [], "total_ms": []}
    for i in range(runs + 3):  # 3 warm-up runs
        t0 = time.perf_counter()
        ra, rb = decode(jpg_a), decode(jpg_b)
        dec = (time.perf_counter() - t0) * 1e3
        res = est.estimate(ra, rb, guess, h)
        if i >= 3:
            times["decode_ms"].append(dec)
            for k in ("preprocess_ms", "model_ms", "postprocess_ms"):
                times[k].append(res.timing_ms[k])
            times["line_yaw_ms"].append(res.timing_ms.get("line_yaw", 0.0))  # the yaw from wall lines
            times["single_view_ms"].append(res.timing_ms.get("single_view", 0.0))  # the blended single views
            times["align_ms"].append(res.timing_ms.get("align", 0.0))
            times["total_ms"].append(dec + res.timing_ms["total_ms"])
    out = {
        "setting": setting, "device": str(est.device), "threads": threads, "runs": runs, "two_way": two_way,
        "single_view_blend": est.single_view_blend, "mirror_tta": est.mirror_tta,
        "equi_input": f"{est.cfg.equi_height}x{est.cfg.equi_width}", "topdown": est.cfg.topdown_size,
        "params": count_parameters(est.model),
        "weights": checkpoint if checkpoint and setting == "default" else "random",
        "single_view_weights": (None if est.single_view_model is None
                                else single_view_checkpoint or "shipped"),
        **{k: round(statistics.median(v), 2) for k, v in times.items()},
        "total_ms_min": round(min(times["total_ms"]), 2),
        "rss_python_torch_mb": round(base_rss, 1), "rss_after_imports_mb": round(rss_after_import, 1),
    }
    if synth is not None:
        prob = synth.topdown_mask(est.grid).astype(np.float32)
        pp = []
        for _ in range(runs):
            t0 = time.perf_counter()
            mask_to_polygon(prob, est.grid, "mostly_manhattan", threshold=0.5, gamma_deg=10.0)
            pp.append((time.perf_counter() - t0) * 1e3)
        out["postprocess_gt_mask_ms"] = round(statistics.median(pp), 2)
    if est.device.type == "cuda":
        out["cuda_peak_mb"] = round(torch.cuda.max_memory_allocated(est.device) / 2**20, 1)
        out["gpu"] = torch.cuda.get_device_name(est.device)
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    if train_steps > 0:  # after the inference peak is read: training needs far more memory
        out["train_step_ms"] = round(_train_step_ms(est.model, est.cfg, train_steps, train_batch, est.device), 1)
        out["train_batch"] = train_batch
        out["peak_rss_train_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="trained checkpoint, run by the setting 'default' (default: random weights)")
    ap.add_argument("--single-view-checkpoint", default=None,
                    help="the single-view model blended in with --checkpoint (default: the shipped one, where it fits)")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--settings", nargs="+", default=["default", "paper"], choices=["default", "large", "edges", "paper"])
    ap.add_argument("--train-steps", type=int, default=0, help="also time this many training steps (0: none)")
    ap.add_argument("--train-batch", type=int, default=6, help="batch size of the timed training steps")
    ap.add_argument("--devices", nargs="+", default=None, help="default: cpu, plus cuda when available")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--two-way", action=argparse.BooleanOptionalAction, default=True,
                    help="the estimator with two-way fusion (default: on, as the estimator; --no-two-way: one way)")
    ap.add_argument("--no-mirror-tta", dest="mirror_tta", action="store_false", help="the estimator with mirror_tta=False")
    ap.add_argument("--single-view-blend", type=float, default=0.5, help="the estimator's single_view_blend (default 0.5)")
    ap.add_argument("--worker", nargs=2, metavar=("SETTING", "DEVICE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.single_view_checkpoint and not (args.checkpoint and "default" in args.settings):
        ap.error("--single-view-checkpoint blends into --checkpoint's model, which only the setting 'default' runs")
    if args.worker:
        print(json.dumps(worker(args.worker[0], args.worker[1], args.threads, args.runs, args.checkpoint,
                                args.train_steps, args.train_batch, args.two_way, args.mirror_tta,
                                args.single_view_blend, args.single_view_checkpoint)))
        return 0
    import torch

    devices = args.devices or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    results = []
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    for setting in args.settings:
        for device in devices:
            cmd = [sys.executable, __file__, "--worker", setting, device, "--threads", str(args.threads), "--runs", str(args.runs),
                   "--train-steps", str(args.train_steps), "--train-batch", str(args.train_batch)]
            if args.checkpoint:
                cmd += ["--checkpoint", args.checkpoint]
            if args.single_view_checkpoint:
                cmd += ["--single-view-checkpoint", args.single_view_checkpoint]
            cmd += ["--two-way" if args.two_way else "--no-two-way"]
            if not args.mirror_tta:
                cmd += ["--no-mirror-tta"]
            cmd += ["--single-view-blend", str(args.single_view_blend)]
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if proc.returncode != 0:
                print(f"[{setting} / {device}] failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
                continue
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            results.append(r)
            print(
                f"{setting:8s} {r['device']:6s} in {r['equi_input']:>9s} td {r['topdown']:4d}  params {r['params'] / 1e6:6.2f}M  "
                f"decode {r['decode_ms']:7.1f}  resize {r['preprocess_ms']:6.1f}  lines {r.get('line_yaw_ms', 0.0):5.1f}  "
                f"model {r['model_ms']:8.1f}  single views {r.get('single_view_ms', 0.0):5.1f}  "
                f"align {r.get('align_ms', 0.0):5.1f}  "
                f"post {r['postprocess_ms']:6.1f} (gt mask {r.get('postprocess_gt_mask_ms', float('nan')):5.1f})  "
                f"total {r['total_ms']:8.1f} ms (min {r['total_ms_min']:.1f})  peak RSS {r['peak_rss_mb']:.0f} MB"
                + (f"  CUDA peak {r['cuda_peak_mb']:.0f} MB" if "cuda_peak_mb" in r else "")
                + (f"  train step {r['train_step_ms']:.0f} ms (batch {r['train_batch']}, peak RSS {r['peak_rss_train_mb']:.0f} MB)"
                   if "train_step_ms" in r else ""),
                flush=True,
            )
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    return 0 if results else 1


if __name__ == "__main__":
    sys.exit(main())
