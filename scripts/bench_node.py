#!/usr/bin/env python3
"""Benchmark of psmnet_node's own overhead: input publish -> output receive, minus the estimator's time.

    python scripts/bench_node.py [--pairs 30] [--transport raw|compressed|both] [--checkpoint PATH|shipped|none]

Publishes 512x1024 panorama pairs (synthetic scenes when psmnet_core.synth is available) to a node in
the same process (separate executors and threads for node and publisher, Fast DDS), one pair at a
time, and waits for all three outputs. Per pair: end-to-end = time from the first input publish to
the last output received; overhead = end-to-end - the estimator's own time (measured around its
estimate call). Reports medians and 90th percentiles over the pairs (the first two are warm-up).
--checkpoint none (default when no shipped model exists) uses an instant estimator, which isolates
conversion, synchronisation, hand-off and transport.
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import rclpy  # noqa: E402
from geometry_msgs.msg import PolygonStamped, PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402

from psmnet_core.estimate import PairEstimate  # noqa: E402
from psmnet_ros.image_conversion import rgb_to_compressed_fields, rgb_to_image_fields  # noqa: E402
from psmnet_ros.msg_types import rclpy_types  # noqa: E402
from psmnet_ros.node import PsmnetNode  # noqa: E402
from psmnet_ros.pose_conversion import make_header, make_pose_stamped  # noqa: E402
from psmnet_ros.sync import NS_PER_S, stamp_to_ns  # noqa: E402

TYPES = rclpy_types()
QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)


class Instant:
    """No model: a fixed answer, so only the node's own work is timed."""

    def estimate(self, anchor, secondary, guess, camera_height):
        return PairEstimate(pose=np.asarray(guess, float), covariance=np.eye(3) * 0.01,
                            layout=np.array([[2.0, 2.0], [-2.0, 2.0], [-2.0, -2.0], [2.0, -2.0]]),
                            topdown_prob=np.zeros((2, 2)))


class Timed:
    """Wraps an estimator and records its wall time per pair (keyed by the guess x, unique per pair)."""

    def __init__(self, inner):
        self.inner = inner
        self.ms = {}

    def estimate(self, anchor, secondary, guess, camera_height):
        t0 = time.perf_counter()
        out = self.inner.estimate(anchor, secondary, guess, camera_height)
        self.ms[round(float(guess[0]), 9)] = (time.perf_counter() - t0) * 1e3
        return out


def _panoramas(n: int):
    try:
        from psmnet_core.synth import make_pair

        pairs = [make_pair(1000 + i, width=1024) for i in range(min(n, 4))]
        return [(p.anchor_rgb, p.secondary_rgb) for p in pairs]
    except ImportError:
        rng = np.random.default_rng(0)
        return [(rng.integers(0, 256, (512, 1024, 3), dtype=np.uint8),
                 rng.integers(0, 256, (512, 1024, 3), dtype=np.uint8)) for _ in range(2)]


def run(transport: str, estimator, pairs: int, panos, domain: int) -> dict:
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    timed = Timed(estimator)
    node = PsmnetNode(context=ctx, estimator_factory=lambda *a: timed, parameter_overrides=[
        Parameter("image_transport", value=transport), Parameter("qos_reliability", value="reliable")])
    peer = rclpy.create_node("bench_peer", context=ctx)
    compressed = transport == "compressed"
    suffix = "/compressed" if compressed else ""
    img_type = CompressedImage if compressed else Image
    pub_a = peer.create_publisher(img_type, "anchor/image" + suffix, QOS)
    pub_b = peer.create_publisher(img_type, "secondary/image" + suffix, QOS)
    pub_p = peer.create_publisher(PoseStamped, "pose_guess", QOS)
    got = {}
    lock = threading.Lock()

    def on_out(msg):
        with lock:
            entry = got.setdefault(stamp_to_ns(msg.header.stamp), [0, 0.0])
            entry[0] += 1
            entry[1] = time.perf_counter()

    for cls, topic in ((PoseWithCovarianceStamped, "psmnet/refined_pose"), (PolygonStamped, "psmnet/layout"),
                       (Marker, "psmnet/layout_marker")):
        peer.create_subscription(cls, topic, on_out, QOS)
    executors = [SingleThreadedExecutor(context=ctx), SingleThreadedExecutor(context=ctx)]
    executors[0].add_node(node)
    executors[1].add_node(peer)
    threads = [threading.Thread(target=e.spin, daemon=True) for e in executors]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not all(p.get_subscription_count() for p in (pub_a, pub_b, pub_p)):
        time.sleep(0.05)
    time.sleep(0.5)
    # messages are built before the clock starts: what a driver hands over
    e2e, est, overhead = [], [], []
    for i in range(pairs + 2):
        a_rgb, b_rgb = panos[i % len(panos)]
        stamp = (1000 + i) * NS_PER_S
        guess = (1.0 + i * 1e-3, 0.5, 0.1)
        msgs = []
        for rgb, frame in ((a_rgb, "pano_a"), (b_rgb, "pano_b")):
            m = (CompressedImage(**rgb_to_compressed_fields(rgb, "jpeg", 90)) if compressed
                 else Image(**rgb_to_image_fields(rgb, "rgb8")))
            m.header = make_header(TYPES, stamp, frame)
            msgs.append(m)
        pose = make_pose_stamped(TYPES, stamp, "pano_a", guess)
        t0 = time.perf_counter()
        pub_a.publish(msgs[0])
        pub_b.publish(msgs[1])
        pub_p.publish(pose)
        end = time.monotonic() + 60
        while time.monotonic() < end:
            with lock:
                if got.get(stamp, [0])[0] >= 3:
                    break
            time.sleep(0.0005)
        with lock:
            done = got.get(stamp, [0, 0.0])
        if done[0] < 3:
            print(f"  pair {i}: outputs missing ({done[0]}/3)", file=sys.stderr)
            continue
        if i < 2:
            continue  # warm-up
        total = (done[1] - t0) * 1e3
        model = timed.ms[round(guess[0], 9)]
        e2e.append(total)
        est.append(model)
        overhead.append(total - model)
    for e in executors:
        e.shutdown(timeout_sec=2)
    node._release_all()
    node.destroy_node()
    peer.destroy_node()
    rclpy.shutdown(context=ctx)

    def stats(v):
        return (float(np.median(v)), float(np.percentile(v, 90))) if v else (float("nan"), float("nan"))

    return {"n": len(e2e), "e2e": stats(e2e), "estimator": stats(est), "overhead": stats(overhead)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=30, help="timed pairs per transport (>= 20)")
    p.add_argument("--transport", choices=("raw", "compressed", "both"), default="both")
    p.add_argument("--checkpoint", default=None, help="PATH, 'shipped' or 'none' (default: shipped if present)")
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    from psmnet_core.inference import DEFAULT_CHECKPOINT, PSMNetEstimator

    choice = args.checkpoint or ("shipped" if DEFAULT_CHECKPOINT.is_file() else "none")
    if choice == "none":
        estimator, label = Instant(), "instant estimator (no model)"
    else:
        estimator = PSMNetEstimator(None if choice == "shipped" else choice, device=args.device)
        label = f"PSMNetEstimator({estimator.checkpoint_path}, {args.device})"
    panos = _panoramas(args.pairs)
    print(f"psmnet_node overhead at {panos[0][0].shape[1]}x{panos[0][0].shape[0]}, {args.pairs} pairs, {label}")
    transports = ["raw", "compressed"] if args.transport == "both" else [args.transport]
    for k, transport in enumerate(transports):
        r = run(transport, estimator, args.pairs, panos, domain=180 + (os.getpid() + k) % 40)
        print(f"  {transport:<10} n={r['n']:3d}  end-to-end median {r['e2e'][0]:7.1f} ms (p90 {r['e2e'][1]:7.1f})  "
              f"estimator {r['estimator'][0]:7.1f} ms  node overhead median {r['overhead'][0]:6.1f} ms "
              f"(p90 {r['overhead'][1]:6.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
