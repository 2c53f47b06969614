"""The psmnet_node with real rclpy and Fast DDS, in one process: pairs in, stamped outputs out.

Mechanics use a deterministic test double estimator (``GuessPlusDelta``); the integration tests at the
end use the real PSMNetEstimator (a random tiny checkpoint, and the shipped model for accuracy).
"""
from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path
from typing import Any, List

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PolygonStamped, PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402

from psmnet_core.estimate import PairEstimate  # noqa: E402
from psmnet_ros.image_conversion import rgb_to_compressed_fields, rgb_to_image_fields  # noqa: E402
from psmnet_ros.msg_types import rclpy_types  # noqa: E402
from psmnet_ros.node import PsmnetNode  # noqa: E402
from psmnet_ros.pose_conversion import covariance_3x3, make_header, make_pose_stamped  # noqa: E402
from psmnet_ros.sync import NS_PER_S, stamp_to_ns  # noqa: E402
from waiting import wait_for  # noqa: E402

TYPES = rclpy_types()
DELTA = np.array([0.05, -0.02, 0.01])
SQUARE = np.array([[2.0, 2.0], [-2.0, 2.0], [-2.0, -2.0], [2.0, -2.0]])
CAMERA_HEIGHT = 1.4
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


class GuessPlusDelta:
    """Test double: refined pose = guess + DELTA, layout = a 4 m square; records its inputs."""

    def __init__(self) -> None:
        self.calls: List[tuple] = []

    def estimate(self, anchor, secondary, guess, camera_height):
        self.calls.append((anchor.copy(), secondary.copy(), np.array(guess), camera_height))
        return PairEstimate(pose=np.asarray(guess, float) + DELTA, covariance=np.diag([0.01, 0.02, 0.003]),
                            layout=SQUARE.copy(), topdown_prob=np.zeros((4, 4)), camera_height=camera_height)


@pytest.fixture(scope="module")
def ros_context():
    # a domain of its own so parallel test runs on the machine never see each other
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=20 + os.getpid() % 150)
    executor = SingleThreadedExecutor(context=ctx)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield ctx, executor
    executor.shutdown(timeout_sec=2.0)
    rclpy.shutdown(context=ctx)
    thread.join(5.0)


class Rig:
    """A PsmnetNode under a namespace of its own, a publisher node and output recorders."""

    count = 0

    def __init__(self, ros_context, estimator=None, factory=None, compressed=False, node_cls=PsmnetNode,
                 **params: Any) -> None:
        ctx, self.executor = ros_context
        Rig.count += 1
        self.ns = f"/rig{Rig.count}"
        self.estimator = estimator if estimator is not None else GuessPlusDelta()
        overrides = {"qos_reliability": "reliable", "camera_height": CAMERA_HEIGHT, "warn_throttle": 0.0,
                     "image_transport": "compressed" if compressed else "raw", "diagnostics_period": 0.2,
                     "min_image_rows": 8}  # the test panoramas are small
        overrides.update(params)
        self.node = node_cls(
            namespace=self.ns, context=ctx,
            estimator_factory=factory or (lambda checkpoint, device, options: self.estimator),
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        self.peer = rclpy.create_node(f"peer{Rig.count}", namespace=self.ns, context=ctx)
        suffix = "/compressed" if compressed else ""
        img_type = CompressedImage if compressed else Image
        self.compressed = compressed
        self.pub_a = self.peer.create_publisher(img_type, "anchor/image" + suffix, RELIABLE)
        self.pub_b = self.peer.create_publisher(img_type, "secondary/image" + suffix, RELIABLE)
        self.pub_p = self.peer.create_publisher(PoseStamped, "pose_guess", RELIABLE)
        self.poses: List[Any] = []
        self.layouts: List[Any] = []
        self.markers: List[Any] = []
        self.diagnostics: List[Any] = []
        self.peer.create_subscription(PoseWithCovarianceStamped, "psmnet/refined_pose", self.poses.append, RELIABLE)
        self.peer.create_subscription(PolygonStamped, "psmnet/layout", self.layouts.append, RELIABLE)
        self.peer.create_subscription(Marker, "psmnet/layout_marker", self.markers.append, RELIABLE)
        self.peer.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, RELIABLE)
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)
        assert wait_for(lambda: all(p.get_subscription_count() > 0 for p in (self.pub_a, self.pub_b, self.pub_p))
                        and self.node.get_publishers_info_by_topic(f"{self.ns}/psmnet/layout")
                        and self.peer.count_publishers(f"{self.ns}/psmnet/layout") > 0), "discovery timed out"

    def _on_diag(self, msg) -> None:
        if any(s.name.startswith(f"{self.node.get_name()}:") and s.hardware_id for s in msg.status):
            self.diagnostics.append(msg)

    def image(self, rgb: np.ndarray, stamp_ns: int, frame: str, encoding: str = "rgb8", **kw):
        if self.compressed:
            msg = CompressedImage(**rgb_to_compressed_fields(rgb, "jpeg", 95))
        else:
            msg = Image(**rgb_to_image_fields(rgb, encoding, **kw))
        msg.header = make_header(TYPES, stamp_ns, frame)
        return msg

    def publish(self, anchor, secondary, pose) -> None:
        self.pub_a.publish(anchor)
        self.pub_b.publish(secondary)
        self.pub_p.publish(pose)

    def send_pair(self, anchor_rgb, secondary_rgb, guess, stamp_ns, expect_output=True, frame="pano_a",
                  pose_frame=None, anchor_msg=None, secondary_msg=None, pose_msg=None, timeout=10.0) -> bool:
        """Publish one triple and wait until it was answered (or counted as bad)."""
        before_out, before_bad = len(self.layouts), self._bad_total()
        a = anchor_msg or self.image(anchor_rgb, stamp_ns, frame)
        b = secondary_msg or self.image(secondary_rgb, stamp_ns, "pano_b")
        p = pose_msg or make_pose_stamped(TYPES, stamp_ns, pose_frame or frame, guess)
        self.publish(a, b, p)
        if expect_output:
            return wait_for(lambda: len(self.layouts) > before_out and len(self.poses) > before_out
                            and len(self.markers) > before_out, timeout)
        return wait_for(lambda: self._bad_total() > before_bad, timeout)

    def _bad_total(self) -> int:
        return sum(self.node.stats.bad_input.values())

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.executor.remove_node(self.peer)
        self.node._release_all()
        self.node.destroy_node()
        self.peer.destroy_node()


def _pano(h=16, seed=0):
    """A smooth random panorama (smooth so that JPEG keeps it close)."""
    import cv2

    small = np.random.default_rng(seed).integers(0, 256, (4, 8, 3), dtype=np.uint8)
    return cv2.resize(small, (2 * h, h), interpolation=cv2.INTER_LINEAR)


def _check_outputs(rig: Rig, stamps: List[int], guesses: List[np.ndarray]) -> None:
    assert [stamp_to_ns(m.header.stamp) for m in rig.poses] == stamps
    assert [stamp_to_ns(m.header.stamp) for m in rig.layouts] == stamps
    assert [stamp_to_ns(m.header.stamp) for m in rig.markers] == stamps
    for pose_msg, layout, marker, guess in zip(rig.poses, rig.layouts, rig.markers, guesses):
        assert pose_msg.header.frame_id == layout.header.frame_id == marker.header.frame_id == "pano_a"
        p = pose_msg.pose.pose
        yaw = 2.0 * math.atan2(p.orientation.z, p.orientation.w)
        np.testing.assert_allclose([p.position.x, p.position.y, yaw], guess + DELTA, atol=1e-6)
        np.testing.assert_allclose(covariance_3x3(pose_msg.pose.covariance), np.diag([0.01, 0.02, 0.003]))
        assert pose_msg.pose.covariance[14] == pytest.approx(1e6)  # z variance: unused axis
        pts = np.array([[q.x, q.y, q.z] for q in layout.polygon.points])
        np.testing.assert_allclose(pts[:, :2], SQUARE, atol=1e-6)
        np.testing.assert_allclose(pts[:, 2], -CAMERA_HEIGHT, atol=1e-6)
        assert marker.type == Marker.LINE_STRIP and len(marker.points) == 5 and marker.color.a > 0


@pytest.mark.parametrize("compressed", [False, True], ids=["raw", "compressed"])
def test_pairs_are_answered_with_input_stamps(ros_context, compressed):
    rig = Rig(ros_context, compressed=compressed)
    try:
        stamps, guesses = [], []
        for i in range(3):
            stamp = (100 + i) * NS_PER_S + 123
            guess = np.array([1.0 + i, 0.5, 0.2 * i])
            a, b = _pano(seed=i), _pano(seed=10 + i)
            assert rig.send_pair(a, b, guess, stamp), f"pair {i} not answered"
            stamps.append(stamp)
            guesses.append(guess)
            got_a, got_b, got_guess, h = rig.estimator.calls[-1]
            tol = 12 if compressed else 0  # JPEG is lossy
            assert np.abs(got_a.astype(int) - a).mean() <= tol and np.abs(got_b.astype(int) - b).mean() <= tol
            np.testing.assert_allclose(got_guess, guess, atol=1e-9)
            assert h == CAMERA_HEIGHT
        time.sleep(0.2)  # nothing extra arrives
        _check_outputs(rig, stamps, guesses)
        assert wait_for(lambda: rig.diagnostics, 5.0), "no /diagnostics received"
        values = {kv.key: kv.value for kv in rig.diagnostics[-1].status[0].values}
        for key in ("input_rate_hz/anchor", "output_rate_hz", "latency_ms_p50", "latency_ms_p95",
                    "dropped_busy", "bad_input_total", "device", "model"):
            assert key in values, key
        assert values["outputs"] == "3" and values["device"] == "cpu"
    finally:
        rig.close()


def test_bad_inputs_are_skipped_counted_and_warned(ros_context):
    rig = Rig(ros_context)
    good_stamps: List[int] = []
    guess = np.array([1.0, 0.2, 0.1])
    t = [200 * NS_PER_S]

    def next_stamp():
        t[0] += NS_PER_S
        return t[0]

    def good():
        s = next_stamp()
        assert rig.send_pair(_pano(), _pano(seed=3), guess, s), "good pair not answered"
        good_stamps.append(s)

    try:
        good()
        # valid but unusual layouts: padded rows and big-endian 16-bit data are converted, not refused
        s = next_stamp()
        assert rig.send_pair(None, None, guess, s,
                             anchor_msg=rig.image(_pano(), s, "pano_a", "bgr16", row_padding=10, bigendian=True),
                             secondary_msg=rig.image(_pano(seed=3), s, "pano_b", "rgb8", row_padding=3))
        good_stamps.append(s)
        np.testing.assert_array_equal(rig.estimator.calls[-1][0], _pano())
        np.testing.assert_array_equal(rig.estimator.calls[-1][1], _pano(seed=3))
        bad_cases = []
        s = next_stamp()
        unknown = rig.image(_pano(), s, "pano_a")
        unknown.encoding = "yuv422_yuy2"
        bad_cases.append(("unknown_encoding", dict(anchor_msg=unknown)))
        s2 = next_stamp()
        bad_cases.append(("size_mismatch", dict(secondary_msg=rig.image(_pano(h=8), s2, "pano_b"))))
        s3 = next_stamp()
        square = np.zeros((16, 16, 3), np.uint8)
        bad_cases.append(("not_2to1", dict(anchor_msg=rig.image(square, s3, "pano_a"),
                                           secondary_msg=rig.image(square, s3, "pano_b"))))
        s4 = next_stamp()
        bad_cases.append(("nan_pose", dict(pose_msg=make_pose_stamped(TYPES, s4, "pano_a", (float("nan"), 0, 0)))))
        s5 = next_stamp()
        tilted = make_pose_stamped(TYPES, s5, "pano_a", (0.0, 0.0, 0.0))
        tilted.pose.orientation.x, tilted.pose.orientation.w = math.sin(0.25), math.cos(0.25)
        bad_cases.append(("non_planar_pose", dict(pose_msg=tilted)))
        s6 = next_stamp()
        bad_cases.append(("frame_mismatch", dict(pose_frame="some_other_frame")))
        stamps = [s, s2, s3, s4, s5, s6]
        for (kind, kw), stamp in zip(bad_cases, stamps):
            assert rig.send_pair(_pano(), _pano(seed=3), guess, stamp, expect_output=False, **kw), kind
            good()
        time.sleep(0.2)
        assert [stamp_to_ns(m.header.stamp) for m in rig.layouts] == good_stamps
        counts = dict(rig.node.stats.bad_input)
        assert counts == {kind: 1 for kind, _ in bad_cases}
        warned = {kind for kind, _ in rig.node.recent_warnings}
        assert {kind for kind, _ in bad_cases} <= warned
        texts = " ".join(text for _, text in rig.node.recent_warnings)
        assert "yuv422_yuy2" in texts and "some_other_frame" in texts
        values = dict(rig.node.diagnostic_values())
        assert values["bad_input/nan_pose"] == "1" and values["bad_input_total"] == str(len(bad_cases))
    finally:
        rig.close()


def test_corrupt_compressed_image_is_skipped(ros_context):
    rig = Rig(ros_context, compressed=True)
    try:
        guess = np.array([0.5, 0.0, 0.0])
        assert rig.send_pair(_pano(), _pano(seed=1), guess, 300 * NS_PER_S)
        bad = CompressedImage(format="jpeg", data=b"\xff\xd8\xff\xe0 truncated")
        bad.header = make_header(TYPES, 301 * NS_PER_S, "pano_a")
        assert rig.send_pair(_pano(), _pano(seed=1), guess, 301 * NS_PER_S, expect_output=False, anchor_msg=bad)
        assert rig.send_pair(_pano(), _pano(seed=1), guess, 302 * NS_PER_S)
        assert dict(rig.node.stats.bad_input) == {"corrupt_compressed": 1}
        assert [m.header.stamp.sec for m in rig.layouts] == [300, 302]
    finally:
        rig.close()


def test_estimator_failure_does_not_stop_the_node(ros_context):
    class FailsOnce(GuessPlusDelta):
        def estimate(self, anchor, secondary, guess, camera_height):
            if not self.calls:
                self.calls.append(None)
                raise RuntimeError("out of memory (simulated)")
            return super().estimate(anchor, secondary, guess, camera_height)

    rig = Rig(ros_context, estimator=FailsOnce())
    try:
        assert not rig.send_pair(_pano(), _pano(), np.zeros(3), 400 * NS_PER_S, timeout=1.5)
        assert rig.node.stats.estimator_errors == 1
        assert any("out of memory" in text for _, text in rig.node.recent_warnings)
        assert rig.send_pair(_pano(), _pano(), np.zeros(3), 401 * NS_PER_S)
    finally:
        rig.close()


def test_busy_estimator_drops_older_pending_pairs(ros_context):
    gate = threading.Event()
    started = threading.Event()

    class Slow(GuessPlusDelta):
        def estimate(self, *args):
            started.set()
            gate.wait(10.0)
            return super().estimate(*args)

    rig = Rig(ros_context, estimator=Slow())
    try:
        stamps = [(500 + i) * NS_PER_S for i in range(4)]
        for k, s in enumerate(stamps):
            rig.publish(rig.image(_pano(), s, "pano_a"), rig.image(_pano(), s, "pano_b"),
                        make_pose_stamped(TYPES, s, "pano_a", (0, 0, 0)))
            if k == 0:  # the estimator is busy with the first pair before the others arrive
                assert started.wait(10.0)
        assert wait_for(lambda: rig.node.stats.pairs == 4)
        gate.set()
        # the first runs, the second and third are replaced by the fourth: 2 answered, 2 dropped
        assert wait_for(lambda: len(rig.layouts) == 2)
        time.sleep(0.3)
        assert [stamp_to_ns(m.header.stamp) for m in rig.layouts] == [stamps[0], stamps[3]]
        assert rig.node._worker.dropped == 2
        assert dict(rig.node.diagnostic_values())["dropped_busy"] == "2"
    finally:
        gate.set()
        rig.close()


def test_qos_incompatibility_is_named_in_a_warning(ros_context):
    rig = Rig(ros_context)  # inputs subscribed reliable (test setting)
    try:
        ctx = ros_context[0]
        other = rclpy.create_node("qos_peer", namespace=rig.ns, context=ctx)
        rig.executor.add_node(other)
        # a best-effort publisher never reaches a reliable subscription
        other.create_publisher(Image, "anchor/image", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        # a transient-local subscriber never matches the node's volatile publisher
        other.create_subscription(PolygonStamped, "psmnet/layout", lambda m: None,
                                  QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        ok = wait_for(lambda: {"subscription", "publisher"} <= {
            text.split(" ")[0] for kind, text in rig.node.recent_warnings if kind == "qos_incompatible"}, 10.0)
        texts = [text for kind, text in rig.node.recent_warnings if kind == "qos_incompatible"]
        assert ok, f"QoS incompatibility not reported: {texts}"
        assert any(f"{rig.ns}/anchor/image" in t and "RELIABILITY" in t for t in texts), texts
        assert any(f"{rig.ns}/psmnet/layout" in t and "DURABILITY" in t for t in texts), texts
        assert rig.node.stats.qos_incompatible >= 2
        rig.executor.remove_node(other)
        other.destroy_node()
    finally:
        rig.close()


def test_parameters_are_validated(ros_context):
    rig = Rig(ros_context)
    try:
        node = rig.node
        res = node.set_parameters([Parameter("marker_color", value=[1.0, 0.0, 0.0, 0.0])])[0]
        assert not res.successful and "alpha" in res.reason
        res = node.set_parameters([Parameter("marker_color", value=[1.0, 2.0, 0.0, 1.0])])[0]
        assert not res.successful and "[0, 1]" in res.reason
        assert not node.set_parameters([Parameter("sync_slop", value=-1.0)])[0].successful  # range
        assert not node.set_parameters([Parameter("image_transport", value="compressed")])[0].successful  # read-only
        assert not node.set_parameters([Parameter("sync_queue_size", value=0)])[0].successful
        assert node.set_parameters([Parameter("sync_slop", value=0.2)])[0].successful
        assert node._sync.slop == pytest.approx(0.2)
        assert node.set_parameters([Parameter("sync_queue_size", value=3)])[0].successful
        assert node._sync.queue_size == 3
        descriptor = node.describe_parameter("camera_height")
        assert descriptor.floating_point_range and descriptor.description
        assert node.describe_parameter("checkpoint").read_only
        with pytest.raises(ValueError, match="pose_refinement"):
            PsmnetNode(namespace="/bad", context=ros_context[0], estimator_factory=lambda *a: GuessPlusDelta(),
                       parameter_overrides=[Parameter("pose_refinement", value="magic")])
        with pytest.raises(ValueError, match="image_transport"):
            PsmnetNode(namespace="/bad", context=ros_context[0], estimator_factory=lambda *a: GuessPlusDelta(),
                       parameter_overrides=[Parameter("image_transport", value="theora")])
    finally:
        rig.close()


def test_two_way_parameter_reaches_the_estimator(ros_context):
    made = []
    node = PsmnetNode(namespace="/tw", context=ros_context[0],
                      parameter_overrides=[Parameter("autostart", value=False), Parameter("two_way", value=False)],
                      estimator_factory=lambda c, d, o: made.append(o) or GuessPlusDelta())
    try:
        node.trigger_configure()
        assert made == [{"two_way": False}]  # the options that differ from the estimator's defaults
        assert node.describe_parameter("two_way").read_only
    finally:
        node.destroy_node()


def test_lifecycle_transitions(ros_context):
    ctx = ros_context[0]
    made = []
    node = PsmnetNode(namespace="/lc", context=ctx, parameter_overrides=[Parameter("autostart", value=False),
                                                                         Parameter("pose_refinement", value="sp2")],
                      estimator_factory=lambda c, d, o: made.append((c, d, o)) or GuessPlusDelta())
    try:
        assert node._estimator is None and not node._subs and not made
        node.trigger_configure()
        assert made == [(None, "cpu", {"pose_refinement": "sp2"})]
        assert node._estimator is not None and not node._subs
        node.trigger_activate()
        assert len(node._subs) == 3 and node._active
        node.trigger_deactivate()
        assert not node._subs and not node._active
        node.trigger_cleanup()
        assert node._estimator is None and node._worker is None and not node._pubs
    finally:
        node._release_all()
        node.destroy_node()


def test_failed_model_load_leaves_the_node_unconfigured(ros_context):
    def missing(checkpoint, device, options):
        raise FileNotFoundError("no such checkpoint: /nowhere/model.pt")

    node = PsmnetNode(namespace="/fail", context=ros_context[0], estimator_factory=missing)
    try:
        assert "no such checkpoint" in (node.configure_error or "")
        assert not node._subs and node._estimator is None
    finally:
        node.destroy_node()


def test_params_file_matches_the_node(ros_context, tmp_path):
    """config/psmnet_params.yaml loads through rclpy's --params-file and names every parameter."""
    import yaml

    path = Path(__file__).resolve().parents[1] / "config" / "psmnet_params.yaml"
    values = yaml.safe_load(path.read_text())["/**/psmnet"]["ros__parameters"]
    from psmnet_ros.node import PARAMETERS

    assert set(values) == set(PARAMETERS)
    changed = dict(values, camera_height=1.23, sync_slop=0.07)
    custom = tmp_path / "params.yaml"
    custom.write_text(yaml.safe_dump({"/**/psmnet": {"ros__parameters": changed}}))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_context[0].get_domain_id(),
               args=["psmnet_node", "--ros-args", "--params-file", str(custom)])
    try:
        node = PsmnetNode(context=ctx, namespace="/params", estimator_factory=lambda *a: GuessPlusDelta())
        assert node.get_parameter("camera_height").value == 1.23
        assert node._sync.slop == pytest.approx(0.07)
        node._release_all()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


# ---------------------------------------------------------------------------------------------
# integration with the real PSMNetEstimator

EXAMPLE_BAG = Path(__file__).resolve().parents[1] / "msg_examples" / "example_bag"
IOU_MIN_MEAN = 0.5  # shipped model on the example bag: mean IoU of the joint layout with the truth
# and the refined poses must be closer to the truth than the guesses on average (error t + yaw / 40 deg)


def _example_pairs():
    """(anchor JPEG, secondary JPEG, guess, anchor stamp, truth) of each pair of the example bag."""
    import json

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    truth = json.loads((EXAMPLE_BAG / "ground_truth.json").read_text())
    by_topic = {}
    with AnyReader([EXAMPLE_BAG], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic.endswith("/compressed"):
                by_topic.setdefault(conn.topic, []).append(bytes(reader.deserialize(raw, conn.msgtype).data))
    return [(a, b, np.array([p["pose_guess"][k] for k in ("x", "y", "yaw")]), p["stamp_ns"], p)
            for a, b, p in zip(by_topic["/anchor/image/compressed"], by_topic["/secondary/image/compressed"],
                               truth["pairs"])], truth


def _pair_messages(rig: Rig, anchor_jpeg: bytes, secondary_jpeg: bytes, stamp: int):
    if rig.compressed:
        a = CompressedImage(format="jpeg", data=anchor_jpeg)
        b = CompressedImage(format="jpeg", data=secondary_jpeg)
        a.header, b.header = make_header(TYPES, stamp, "pano_a"), make_header(TYPES, stamp, "pano_b")
        return a, b
    import cv2

    rgb_a = cv2.imdecode(np.frombuffer(anchor_jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    rgb_b = cv2.imdecode(np.frombuffer(secondary_jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    return rig.image(np.ascontiguousarray(rgb_a), stamp, "pano_a"), rig.image(np.ascontiguousarray(rgb_b), stamp,
                                                                              "pano_b")


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch = pytest.importorskip("torch")
    from psmnet_core.checkpoint import save_checkpoint
    from psmnet_core.model import PSMNet, PSMNetConfig

    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny()
    path = tmp_path_factory.mktemp("ckpt") / "tiny_random.pt"
    save_checkpoint(path, cfg.to_dict(), PSMNet(cfg).state_dict(), {"note": "randomly initialised, for tests"})
    return path


@pytest.mark.parametrize("compressed", [False, True], ids=["raw", "compressed"])
def test_real_estimator_with_a_random_tiny_checkpoint(ros_context, tiny_checkpoint, compressed):
    from psmnet_ros.estimator_factory import default_estimator_factory

    rig = Rig(ros_context, factory=default_estimator_factory, compressed=compressed, checkpoint=str(tiny_checkpoint))
    try:
        assert rig.node.configure_error is None
        assert type(rig.node._estimator).__name__ == "PSMNetEstimator"
        assert rig.node._estimator.checkpoint_path is not None
        if EXAMPLE_BAG.is_dir():  # the publisher plays (the first two) example pairs, 512x1024
            pairs = [(a, b, guess, stamp) for a, b, guess, stamp, _ in _example_pairs()[0][:2]]
        else:
            import cv2

            pairs = [(cv2.imencode(".jpg", _pano(h=32, seed=i))[1].tobytes(),
                      cv2.imencode(".jpg", _pano(h=32, seed=50 + i))[1].tobytes(),
                      np.array([1.0, 0.3 * i, 0.1]), (600 + i) * NS_PER_S + 5) for i in range(2)]
        stamps = []
        for i, (a_jpeg, b_jpeg, guess, stamp) in enumerate(pairs):
            a, b = _pair_messages(rig, a_jpeg, b_jpeg, stamp)
            assert rig.send_pair(None, None, guess, stamp, anchor_msg=a, secondary_msg=b, timeout=30.0), \
                f"pair {i} not answered"
            stamps.append(stamp)
        assert [stamp_to_ns(m.header.stamp) for m in rig.poses] == stamps
        assert [stamp_to_ns(m.header.stamp) for m in rig.layouts] == stamps
        for m in rig.poses:
            cov = np.asarray(m.pose.covariance).reshape(6, 6)
            assert np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0) and cov[2, 2] == pytest.approx(1e6)
            assert m.header.frame_id == "pano_a" and math.isfinite(m.pose.pose.position.x)
        for layout, marker in zip(rig.layouts, rig.markers):
            assert all(p.z == pytest.approx(-CAMERA_HEIGHT) for p in layout.polygon.points)
            # an untrained model may find no layout: the marker then deletes the outline
            assert (marker.action == Marker.DELETE) == (len(layout.polygon.points) == 0)
        assert rig.node.stats.estimator_errors == 0
    finally:
        rig.close()


@pytest.mark.parametrize("compressed", [False, True], ids=["raw", "compressed"])
def test_shipped_model_on_the_example_pairs(ros_context, compressed):
    from psmnet_core.inference import DEFAULT_CHECKPOINT
    from psmnet_core.layout.metrics import iou_2d, pose_errors

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"shipped model {DEFAULT_CHECKPOINT} not trained yet")
    if not EXAMPLE_BAG.is_dir():
        pytest.skip("example bag not built (python msg_examples/make_example_bag.py)")
    from psmnet_ros.estimator_factory import default_estimator_factory

    pairs, truth = _example_pairs()
    rig = Rig(ros_context, factory=default_estimator_factory, compressed=compressed,
              camera_height=float(truth["camera_height"]))
    try:
        for a_jpeg, b_jpeg, guess, stamp, _ in pairs:
            a, b = _pair_messages(rig, a_jpeg, b_jpeg, stamp)
            assert rig.send_pair(None, None, guess, stamp, anchor_msg=a, secondary_msg=b, timeout=60.0)
        assert [stamp_to_ns(m.header.stamp) for m in rig.layouts] == [p[3] for p in pairs]
        ious, err_guess, err_refined = [], [], []
        for (_, _, guess, _, gt), layout, pose_msg in zip(pairs, rig.layouts, rig.poses):
            ious.append(iou_2d(polygon_of(layout), np.asarray(gt["joint_layout"])))
            p = pose_msg.pose.pose
            refined = np.array([p.position.x, p.position.y, 2.0 * math.atan2(p.orientation.z, p.orientation.w)])
            true = np.array([gt["pose_true"][k] for k in ("x", "y", "yaw")])
            t_g, r_g = pose_errors(guess, true)
            t_r, r_r = pose_errors(refined, true)
            err_guess.append(t_g + r_g / 40.0)  # pose error in metres, 40 degrees weighing as 1 m (the paper's
            err_refined.append(t_r + r_r / 40.0)  # noise range is 1 m and 40 degrees)
        assert np.mean(ious) >= IOU_MIN_MEAN, f"IoU per pair {np.round(ious, 3)}"
        assert np.mean(err_refined) < np.mean(err_guess), \
            f"refined poses no closer to the truth than the guesses: {np.round(err_refined, 3)} vs {np.round(err_guess, 3)}"
    finally:
        rig.close()


def test_onnx_backend_parameter_gives_the_torch_results_on_the_example_pairs(ros_context, shipped_onnx):
    """backend: onnxruntime through the node equals the torch estimator on the same decoded pairs."""
    import cv2

    from psmnet_core.inference import PSMNetEstimator
    from psmnet_core.layout.metrics import iou_2d
    from psmnet_ros.estimator_factory import default_estimator_factory

    if not EXAMPLE_BAG.is_dir():
        pytest.skip("example bag not built (python msg_examples/make_example_bag.py)")
    pairs, truth = _example_pairs()
    h = float(truth["camera_height"])
    rig = Rig(ros_context, factory=default_estimator_factory, compressed=True, camera_height=h,
              backend="onnxruntime", onnx_dir=str(shipped_onnx))
    torch_est = PSMNetEstimator()
    try:
        assert rig.node.configure_error is None and rig.node._estimator.backend == "onnxruntime"
        for a_jpeg, b_jpeg, guess, stamp, _ in pairs:
            a, b = _pair_messages(rig, a_jpeg, b_jpeg, stamp)
            assert rig.send_pair(None, None, guess, stamp, anchor_msg=a, secondary_msg=b, timeout=60.0)
        for (a_jpeg, b_jpeg, guess, _, _), layout, pose_msg in zip(pairs, rig.layouts, rig.poses):
            rgb = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1].copy() for j in (a_jpeg, b_jpeg)]
            ref = torch_est.estimate(rgb[0], rgb[1], guess, h)
            p = pose_msg.pose.pose
            got = np.array([p.position.x, p.position.y, 2.0 * math.atan2(p.orientation.z, p.orientation.w)])
            assert np.abs(got - ref.pose).max() < 1e-4
            assert iou_2d(polygon_of(layout), ref.layout) >= 0.999
    finally:
        rig.close()


def polygon_of(msg) -> np.ndarray:
    return np.array([[p.x, p.y] for p in msg.polygon.points], dtype=np.float64).reshape(-1, 2)


def test_sim_time_jump_backwards_resets_the_synchroniser(ros_context):
    from rosgraph_msgs.msg import Clock

    rig = Rig(ros_context, use_sim_time=True, max_future_stamp_s=0.0)  # the looped stamps lead the clock
    try:
        clock_pub = rig.peer.create_publisher(Clock, "/clock", RELIABLE)
        assert wait_for(lambda: clock_pub.get_subscription_count() > 0)

        def set_clock(sec):
            clock_pub.publish(Clock(clock=make_header(TYPES, sec * NS_PER_S, "").stamp))
            assert wait_for(lambda: rig.node.get_clock().now().nanoseconds == sec * NS_PER_S), "sim time not used"

        set_clock(100)
        stamp = 100 * NS_PER_S
        rig.pub_a.publish(rig.image(_pano(), stamp, "pano_a"))
        assert wait_for(lambda: rig.node._sync.queue_lengths()[0] == 1)
        set_clock(50)  # the bag looped
        rig.pub_b.publish(rig.image(_pano(), stamp, "pano_b"))
        rig.pub_p.publish(make_pose_stamped(TYPES, stamp, "pano_a", (1.0, 0.0, 0.0)))
        assert wait_for(lambda: rig.node.stats.sync_resets == 1)
        assert wait_for(lambda: rig.node._sync.queue_lengths() == [0, 1, 1])  # the old anchor is gone
        assert not rig.layouts and any(kind == "clock_jump" for kind, _ in rig.node.recent_warnings)
        assert rig.send_pair(_pano(), _pano(), np.array([1.0, 0.0, 0.0]), 51 * NS_PER_S)
    finally:
        rig.close()



_MAIN_WITH_FAKE_NODE = """
import sys, rclpy
import psmnet_ros.node as n

def fake_node():
    if sys.argv[1] == "shutdown-first":
        rclpy.shutdown()  # what a SIGINT does while the node is still activating
    raise RuntimeError("Could not publish transition: publisher's context is invalid")

n.PsmnetNode = fake_node
print("rc", n.main([]))
"""


@pytest.mark.parametrize("case", ["shutdown-first", "context-valid"])
def test_an_error_after_shutdown_is_a_normal_stop_and_other_errors_propagate(case):
    """A signal racing the node's activation (or the executor's wait set) makes rclpy raise a plain error
    on an invalid context: main must stop cleanly (rc 0) then, and propagate the same error otherwise."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", _MAIN_WITH_FAKE_NODE, case], capture_output=True, text=True, timeout=60)
    if case == "shutdown-first":
        assert proc.returncode == 0 and "rc 0" in proc.stdout, proc.stderr
    else:
        assert proc.returncode != 0 and "context is invalid" in proc.stderr
