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

Two processes, as a robot runs it (the node in one, a camera-side client in another):

    python scripts/bench_node.py serve --transport raw --reliability best_effort --domain 42
    python scripts/bench_node.py client --width 2048 --transport raw --reliability best_effort --pairs 5 --domain 42
    python scripts/bench_node.py matrix [--pairs 5] [--widths 1024 2048]

``serve`` runs psmnet_node with the instant estimator; ``client`` publishes pairs of width x width/2 panoramas
(rgb8, or JPEG with --transport compressed) at --rate pairs per second with the given reliability, then prints
one JSON line: pairs answered, latencies, and the node's last /diagnostics figures (received, lost, ...).
``matrix`` runs both for every width, reliability, transport and Fast DDS profile (the default one, and
config/fastdds_large_images.xml loaded in both processes with FASTRTPS_DEFAULT_PROFILES_FILE) and prints
a Markdown table.
"""
from __future__ import annotations

import argparse
import array
import json
import os
import signal
import subprocess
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
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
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


ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "config" / "fastdds_large_images.xml"


def _rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` in MB (Linux), NaN when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def serve(args) -> int:
    """psmnet_node with the instant estimator, until SIGTERM/SIGINT or --seconds."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=args.domain)
    estimator = Instant() if args.estimator_ms <= 0 else Sleepy(args.estimator_ms / 1000.0)
    node = PsmnetNode(context=ctx, estimator_factory=lambda *a: estimator, parameter_overrides=[
        Parameter("image_transport", value=args.transport), Parameter("qos_reliability", value=args.reliability),
        Parameter("diagnostics_period", value=0.5), Parameter("warn_throttle", value=2.0)])
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    end = time.monotonic() + args.seconds
    print("ready", flush=True)
    try:
        while not stop.is_set() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    node._release_all()
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    return 0


class Sleepy(Instant):
    """The instant answer after a fixed time: a model of known speed for the soak."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def estimate(self, *args):
        time.sleep(self.seconds)
        return super().estimate(*args)


def _client_panoramas(width: int, count: int = 4):
    """Smooth random panoramas with some texture (JPEG sizes like a camera's, not like noise)."""
    import cv2

    rng = np.random.default_rng(width)
    out = []
    for _ in range(count):
        small = rng.integers(0, 256, (16, 32, 3), dtype=np.uint8)
        img = cv2.resize(small, (width, width // 2), interpolation=cv2.INTER_CUBIC)
        img = np.clip(img.astype(np.int16) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)
        out.append(img)
    return out


def client(args) -> dict:
    """Publish --pairs pairs at --rate, collect answers and the node's diagnostics; returns the summary."""
    import cv2

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=args.domain)
    peer = rclpy.create_node("camera_client", context=ctx)
    rel = ReliabilityPolicy.RELIABLE if args.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    qos_in = QoSProfile(depth=5, reliability=rel)
    compressed = args.transport == "compressed"
    suffix = "/compressed" if compressed else ""
    img_type = CompressedImage if compressed else Image
    pub_a = peer.create_publisher(img_type, "anchor/image" + suffix, qos_in)
    pub_b = peer.create_publisher(img_type, "secondary/image" + suffix, qos_in)
    pub_p = peer.create_publisher(PoseStamped, "pose_guess", qos_in)
    sent_at, answered, diag = {}, {}, {}
    lock = threading.Lock()

    def on_layout(msg):
        with lock:
            answered[stamp_to_ns(msg.header.stamp)] = time.perf_counter()

    def on_diag(msg):
        for status in msg.status:
            if status.name.startswith("psmnet:"):
                with lock:
                    diag.clear()
                    diag.update({kv.key: kv.value for kv in status.values})

    peer.create_subscription(PolygonStamped, "psmnet/layout", on_layout, QOS)
    peer.create_subscription(DiagnosticArray, "/diagnostics", on_diag, QoSProfile(depth=10))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(peer)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not (all(p.get_subscription_count() for p in (pub_a, pub_b, pub_p))
                                               and peer.count_publishers("psmnet/layout") > 0):
        time.sleep(0.05)
    time.sleep(0.5)
    panos = _client_panoramas(args.width)
    encoded = [cv2.imencode(".jpg", p[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])[1].reshape(-1) for p in panos]
    # messages built once, as a driver's buffers are: rclpy copies a numpy array element by element
    # (0.5 s for a 6 MB image), an array.array in one go
    if compressed:
        prebuilt = [CompressedImage(format="jpeg", data=array.array("B", e.tobytes())) for e in encoded]
    else:
        prebuilt = [Image(height=p.shape[0], width=p.shape[1], encoding="rgb8", step=3 * p.shape[1],
                          data=array.array("B", p.tobytes())) for p in panos]
    samples = []  # (seconds since start, node RSS MB, latency ms of the newest answer)
    t_start = time.perf_counter()
    last_sample = -1e9
    for i in range(args.pairs):
        target = t_start + i / args.rate
        while time.perf_counter() < target:
            time.sleep(0.001)
        stamp = time.time_ns()
        msgs = []
        for k, frame in ((i % len(panos), "pano_a"), ((i + 1) % len(panos), "pano_b")):
            m = prebuilt[k]  # serialised at publish: reusing it with a new header is safe
            m.header = make_header(TYPES, stamp, frame)
            msgs.append(m)
        with lock:
            sent_at[stamp] = time.perf_counter()
        pub_a.publish(msgs[0])
        pub_b.publish(msgs[1])
        pub_p.publish(make_pose_stamped(TYPES, stamp, "pano_a", (1.0, 0.5, 0.1)))
        if args.node_pid and time.perf_counter() - last_sample >= args.sample_s:
            last_sample = time.perf_counter()
            with lock:
                lat = [(answered[s] - sent_at[s]) * 1e3 for s in answered if s in sent_at]
                recent = sorted(answered)[-5:]
                lat_recent = [(answered[s] - sent_at[s]) * 1e3 for s in recent]
            samples.append((last_sample - t_start, _rss_mb(args.node_pid),
                            float(np.median(lat_recent)) if lat_recent else float("nan"), len(lat)))
    end = time.monotonic() + args.wait
    while time.monotonic() < end:
        with lock:
            if len(answered) >= len(sent_at):
                break
        time.sleep(0.05)
    time.sleep(0.7)  # one more /diagnostics period (0.5 s) after the last answer
    with lock:
        lat = [(answered[s] - sent_at[s]) * 1e3 for s in answered if s in sent_at]
        result = {"width": args.width, "transport": args.transport, "reliability": args.reliability,
                  "profile": os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", ""), "sent": len(sent_at),
                  "answered": len([s for s in answered if s in sent_at]),
                  "image_bytes": int(np.mean([e.size for e in encoded]) if compressed else panos[0].nbytes),
                  "latency_ms_median": float(np.median(lat)) if lat else None,
                  "latency_ms_p95": float(np.percentile(lat, 95)) if lat else None,
                  "diagnostics": dict(diag), "samples": samples}
    executor.shutdown(timeout_sec=2)
    thread.join(timeout=5.0)  # the spin thread ends with the executor; a live one aborts the exit
    peer.destroy_node()
    rclpy.shutdown(context=ctx)
    return result


def run_two_processes(width: int, transport: str, reliability: str, pairs: int, profile: bool, domain: int,
                      rate: float = 2.0, wait: float = 10.0, extra_client: tuple = (), estimator_ms: float = 0.0,
                      timeout: float = 600.0) -> dict:
    """Start ``serve`` and ``client`` as two processes (both with or both without the profile); the summary."""
    env = dict(os.environ)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    if profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    script = str(Path(__file__).resolve())
    common = ["--transport", transport, "--reliability", reliability, "--domain", str(domain)]
    node = subprocess.Popen([sys.executable, script, "serve", *common, "--estimator-ms", str(estimator_ms)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    proc = None
    try:  # the client starts at once: it waits for the node's subscriptions itself
        proc = subprocess.run([sys.executable, script, "client", *common, "--width", str(width), "--pairs", str(pairs),
                               "--rate", str(rate), "--wait", str(wait), "--node-pid", str(node.pid),
                               *extra_client], env=env, capture_output=True, text=True, timeout=timeout)
    finally:
        node.send_signal(signal.SIGTERM)
        try:
            _, node_err = node.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            node.kill()
            _, node_err = node.communicate()
    if proc is None or proc.returncode != 0:
        raise RuntimeError(f"client failed: {proc.stderr[-2000:] if proc else ''}\nnode: {node_err[-2000:]}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["node_warnings"] = [line for line in node_err.splitlines() if "WARN" in line][-20:]
    return result


def matrix(args) -> int:
    rows = []
    print("| size | transport (bytes an image) | QoS (both sides) | Fast DDS profile | pairs answered | "
          "received anchor / secondary | lost (reported) | latency median ms |")
    print("|---|---|---|---|---|---|---|---|")
    for width in args.widths:
        for transport in ("raw", "compressed"):
            for reliability in ("best_effort", "reliable"):
                for profile in (False, True):
                    r = run_two_processes(width, transport, reliability, args.pairs, profile,
                                          domain=120 + (os.getpid() + len(rows)) % 60, rate=args.rate)
                    d = r["diagnostics"]
                    lat = r["latency_ms_median"]
                    size = r.get("image_bytes", 0)
                    row = (f"| {width}x{width // 2} | {transport} ({size / 1e6:.2f} MB) | {reliability} | "
                           f"{'fastdds_large_images.xml' if profile else 'default'} | {r['answered']} of {r['sent']} | "
                           f"{d.get('received/anchor', '?')} / {d.get('received/secondary', '?')} | "
                           f"{d.get('lost_total', '?')} | {'-' if lat is None else f'{lat:.0f}'} |")
                    rows.append(row)
                    print(row, flush=True)
    return 0


def _sub_main(argv) -> int:
    p = argparse.ArgumentParser(description="two-process runs of psmnet_node")
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("serve", "client"):
        q = sub.add_parser(name)
        q.add_argument("--transport", choices=("raw", "compressed"), default="raw")
        q.add_argument("--reliability", choices=("best_effort", "reliable"), default="best_effort")
        q.add_argument("--domain", type=int, default=42)
        if name == "serve":
            q.add_argument("--seconds", type=float, default=3600.0)
            q.add_argument("--estimator-ms", type=float, default=0.0, help="0 = instant")
        else:
            q.add_argument("--width", type=int, default=2048)
            q.add_argument("--pairs", type=int, default=5)
            q.add_argument("--rate", type=float, default=2.0, help="pairs per second")
            q.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the last answers")
            q.add_argument("--node-pid", type=int, default=0, help="sample this process's RSS while publishing")
            q.add_argument("--sample-s", type=float, default=5.0)
    m = sub.add_parser("matrix")
    m.add_argument("--pairs", type=int, default=5)
    m.add_argument("--rate", type=float, default=2.0)
    m.add_argument("--widths", type=int, nargs="+", default=[1024, 2048])
    args = p.parse_args(argv)
    if args.cmd == "serve":
        return serve(args)
    if args.cmd == "client":
        print(json.dumps(client(args)), flush=True)
        # the summary is out; leave without the interpreter's teardown, where the DDS library's own threads
        # have been seen to abort the process ("terminate called without an active exception", exit 134)
        sys.stderr.flush()
        os._exit(0)
    return matrix(args)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("serve", "client", "matrix"):
        return _sub_main(argv)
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
