"""What a hostile or broken peer sends to a live psmnet_node (real rclpy, one process).

Every case: the node survives, says what was wrong (a warning naming it), counts it under a kind in the
diagnostics, and answers the next good pair.
"""
from __future__ import annotations

import math
import resource
import struct
import threading
import time
import zlib
from typing import Any, List

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import cv2  # noqa: E402
from lifecycle_msgs.msg import Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState  # noqa: E402
from rclpy.event_handler import UnsupportedEventTypeError  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402

from psmnet_ros.node import PsmnetNode  # noqa: E402
from psmnet_ros.pose_conversion import make_header, make_pose_stamped  # noqa: E402
from psmnet_ros.sync import NS_PER_S, stamp_to_ns  # noqa: E402
from test_ros_node import TYPES, GuessPlusDelta, Rig, _pano  # noqa: E402
from waiting import wait_for  # noqa: E402


@pytest.fixture(scope="module")
def guarded_context():
    """A context whose executor records every exception a callback raises instead of dying with it
    (a plain ``spin`` thread would end at the first one, which is what ends ``psmnet_node``)."""
    import os

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=20 + (os.getpid() + 77) % 150)
    executor = SingleThreadedExecutor(context=ctx)
    errors: List[BaseException] = []
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set() and ctx.ok():
            try:
                executor.spin_once(timeout_sec=0.05)
            except Exception as exc:  # noqa: BLE001 - recorded: the test asserts there is none
                errors.append(exc)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    yield ctx, executor, errors
    stop.set()
    thread.join(5.0)
    executor.shutdown(timeout_sec=2.0)
    rclpy.shutdown(context=ctx)


@pytest.fixture
def rig_of(guarded_context):
    rigs: List[Rig] = []
    ctx, executor, errors = guarded_context
    errors.clear()

    def make(**kw: Any) -> Rig:
        rig = Rig((ctx, executor), **kw)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()
    assert not errors, f"a callback raised in the executor: {errors!r}"


class Stamps:
    def __init__(self, start_s: int) -> None:
        self.t = start_s * NS_PER_S

    def __call__(self) -> int:
        self.t += NS_PER_S
        return self.t


def _good(rig: Rig, stamps: Stamps, guess=(1.0, 0.2, 0.1)) -> int:
    s = stamps()
    assert rig.send_pair(_pano(), _pano(seed=3), np.array(guess), s), "the next good pair was not answered"
    assert stamp_to_ns(rig.layouts[-1].header.stamp) == s
    return s


def _bad(rig: Rig, stamps: Stamps, kind: str, text: str, **kw: Any) -> None:
    """Send one bad triple; it must be counted under ``kind``, warned about with ``text``, and not answered."""
    before = rig.node.stats.bad_input[kind]
    n_out = len(rig.layouts)
    s = stamps()
    assert rig.send_pair(_pano(), _pano(seed=3), np.array([1.0, 0.2, 0.1]), s, expect_output=False,
                         **{k: (v(s) if callable(v) else v) for k, v in kw.items()}), f"{kind} not counted"
    assert rig.node.stats.bad_input[kind] == before + 1, dict(rig.node.stats.bad_input)
    warned = [t for k, t in rig.node.recent_warnings if k == kind]
    assert warned and text in warned[-1], (kind, warned[-1:] or list(rig.node.recent_warnings)[-3:])
    assert len(rig.layouts) == n_out
    assert dict(rig.node.diagnostic_values())[f"bad_input/{kind}"] == str(before + 1)


def _raw(rgb_or_none, stamp: int, frame: str, **fields: Any) -> Image:
    msg = Image(height=1, width=2, encoding="rgb8", step=6, data=bytes(6))
    for k, v in fields.items():
        setattr(msg, k, v)
    msg.header = make_header(TYPES, stamp, frame)
    return msg


def _compressed(data: bytes, stamp: int, frame: str, fmt: str = "jpeg") -> CompressedImage:
    msg = CompressedImage(format=fmt, data=data)
    msg.header = make_header(TYPES, stamp, frame)
    return msg


def _png_bomb_header(width: int, height: int) -> bytes:
    """A PNG whose header says width x height (the pixels would decode to gigabytes), with a token IDAT."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(bytes(64 * 1024), 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024.0


# ---------------------------------------------------------------------------------------------------------------


def lifecycle_caller(rig: Rig):
    """Ask for transitions through the node's change_state service, as ``ros2 lifecycle set`` does.

    The transition then runs on the executor thread; calling ``trigger_*`` from the test thread instead
    destroys subscriptions under the executor's wait set (InvalidHandle), which no real caller can do."""
    client = rig.peer.create_client(ChangeState, f"{rig.ns}/psmnet/change_state")
    assert client.wait_for_service(timeout_sec=10.0)

    def call(transition_id: int = 0, label: str = "") -> bool:
        future = client.call_async(ChangeState.Request(transition=Transition(id=transition_id, label=label)))
        assert wait_for(future.done, 10.0), "change_state did not answer (the node died?)"
        return future.result().success

    return call


def test_invalid_lifecycle_requests_are_refused_and_the_node_stays_up(rig_of, guarded_context):
    rig = rig_of()
    call = lifecycle_caller(rig)

    stamps = Stamps(1000)
    _good(rig, stamps)
    assert not call(Transition.TRANSITION_ACTIVATE)  # activate while active
    assert not call(99)  # an unknown transition id
    assert not call(label="explode")  # an unknown label
    assert not call(Transition.TRANSITION_CONFIGURE)  # configure while active
    assert rig.node.stats.lifecycle_refused == 4
    texts = [t for k, t in rig.node.recent_warnings if k == "lifecycle_refused"]
    assert any("id 3" in t and "'active'" in t and "deactivate" in t for t in texts), texts
    assert not guarded_context[2], guarded_context[2]
    _good(rig, stamps)
    # valid requests still work
    assert call(Transition.TRANSITION_DEACTIVATE) and not rig.node._active
    assert call(label="activate") and rig.node._active
    _good(rig, stamps)


def test_compressed_bombs_and_odd_formats(rig_of):
    rig = rig_of(compressed=True)
    stamps = Stamps(2000)
    _good(rig, stamps)
    rss = _rss_mb()
    bomb = _png_bomb_header(32768, 16384)
    _bad(rig, stamps, "too_large", "32768x16384", anchor_msg=lambda s: _compressed(bomb, s, "pano_a", "png"))
    assert _rss_mb() - rss < 200.0, "the bomb was decoded"
    _good(rig, stamps)
    # random bytes, an empty message, a truncated JPEG
    rng = np.random.default_rng(0)
    _bad(rig, stamps, "unsupported_format", "not a JPEG, PNG or BMP",
         secondary_msg=lambda s: _compressed(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes(), s, "pano_b"))
    _bad(rig, stamps, "corrupt_compressed", "no data", anchor_msg=lambda s: _compressed(b"", s, "pano_a"))
    jpeg = cv2.imencode(".jpg", _pano())[1].tobytes()
    _bad(rig, stamps, "corrupt_compressed", "could not be decoded",
         anchor_msg=lambda s: _compressed(jpeg[: len(jpeg) // 2], s, "pano_a"))
    _good(rig, stamps)
    # valid compressed images in another format than announced, and BMP: answered
    for ext, fmt in ((".png", "jpeg"), (".bmp", "bmp"), (".bmp", "")):
        s = stamps()
        a = _compressed(cv2.imencode(ext, _pano()[:, :, ::-1])[1].tobytes(), s, "pano_a", fmt)
        b = _compressed(cv2.imencode(ext, _pano(seed=3)[:, :, ::-1])[1].tobytes(), s, "pano_b", fmt)
        assert rig.send_pair(None, None, np.array([1.0, 0.2, 0.1]), s, anchor_msg=a, secondary_msg=b), (ext, fmt)
        np.testing.assert_array_equal(rig.estimator.calls[-1][0], _pano())  # lossless formats: exact
    # the size limit is a parameter, applied from the header, changeable at run time
    assert rig.node.set_parameters([Parameter("max_image_pixels", value=100)])[0].successful
    _bad(rig, stamps, "too_large", "above the limit of 100")
    assert rig.node.set_parameters([Parameter("max_image_pixels", value=10**6)])[0].successful
    _good(rig, stamps)


def test_raw_images_of_hostile_sizes(rig_of):
    rig = rig_of(min_image_rows=8)
    stamps = Stamps(3000)
    _good(rig, stamps)
    rss = _rss_mb()
    # 8192 x 16384 claimed by the header: refused before the data is even looked at
    _bad(rig, stamps, "too_large", "16384x8192",
         anchor_msg=lambda s: _raw(None, s, "pano_a", height=8192, width=16384, step=16384 * 3, data=bytes(64)))
    assert _rss_mb() - rss < 200.0
    _bad(rig, stamps, "too_small", "2x1", anchor_msg=lambda s: _raw(None, s, "pano_a"),
         secondary_msg=lambda s: _raw(None, s, "pano_b"))
    _bad(rig, stamps, "empty_image", "0x0",
         anchor_msg=lambda s: _raw(None, s, "pano_a", height=0, width=0, step=0, data=b""))
    truncated = rig.image(_pano(), 0, "pano_a")
    _bad(rig, stamps, "short_data", "expected step",
         anchor_msg=lambda s: _raw(None, s, "pano_a", height=16, width=32, step=96, data=bytes(truncated.data[:700])))
    _bad(rig, stamps, "bad_step", "smaller than width",
         anchor_msg=lambda s: _raw(None, s, "pano_a", height=16, width=32, step=10, data=bytes(16 * 96)))
    _good(rig, stamps)
    assert rig.node.set_parameters([Parameter("min_image_rows", value=64)])[0].successful
    _bad(rig, stamps, "too_small", "at least 64 rows")
    assert rig.node.set_parameters([Parameter("min_image_rows", value=8)])[0].successful
    _good(rig, stamps)


def _pose(s: int, x=1.0, y=0.2, q=(0.0, 0.0, 0.0, 1.0)):
    msg = make_pose_stamped(TYPES, s, "pano_a", (0.0, 0.0, 0.0))
    msg.pose.position.x, msg.pose.position.y = float(x), float(y)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg


def test_hostile_pose_guesses(rig_of):
    rig = rig_of()
    stamps = Stamps(4000)
    _good(rig, stamps)
    _bad(rig, stamps, "pose_out_of_range", "max_pose_translation_m = 100", pose_msg=lambda s: _pose(s, x=1e30))
    _bad(rig, stamps, "pose_out_of_range", "1e+300", pose_msg=lambda s: _pose(s, x=1e300, y=1e300))
    _bad(rig, stamps, "nan_pose", "non-finite", pose_msg=lambda s: _pose(s, y=float("nan")))
    _bad(rig, stamps, "nan_pose", "non-finite", pose_msg=lambda s: _pose(s, x=float("inf")))
    _bad(rig, stamps, "nan_pose", "non-finite", pose_msg=lambda s: _pose(s, q=(0, 0, float("-inf"), 1)))
    _bad(rig, stamps, "bad_quaternion", "no valid rotation", pose_msg=lambda s: _pose(s, q=(0, 0, 0, 0)))
    _good(rig, stamps)
    assert rig.node.stats.estimator_errors == 0
    # a non-normalised quaternion is a rotation all the same: yaw 0.5 rad, scaled by 3
    s = stamps()
    q = (0.0, 0.0, 3 * math.sin(0.25), 3 * math.cos(0.25))
    assert rig.send_pair(_pano(), _pano(), None, s, pose_msg=_pose(s, q=q))
    np.testing.assert_allclose(rig.estimator.calls[-1][2], [1.0, 0.2, 0.5], atol=1e-9)
    # the range is a parameter
    assert rig.node.set_parameters([Parameter("max_pose_translation_m", value=0.5)])[0].successful
    _bad(rig, stamps, "pose_out_of_range", "0.5 m")
    _good(rig, stamps, guess=(0.3, 0.1, 0.0))


def test_stamps_far_ahead_backwards_and_duplicated(rig_of):
    rig = rig_of()
    now_s = rig.node.get_clock().now().nanoseconds // NS_PER_S
    stamps = Stamps(now_s - 3600)  # an hour in the past: what a replayed bag sends, accepted
    _good(rig, stamps)
    # ten anchors stamped in 2038, sent once: refused and counted, and good pairs still match afterwards
    for i in range(10):
        rig.pub_a.publish(rig.image(_pano(), (2_145_000_000 + i) * NS_PER_S, "pano_a"))
        time.sleep(0.05)  # one at a time, so none is overwritten in the subscription's history
    assert wait_for(lambda: rig.node.stats.bad_input["future_stamp"] == 10)
    assert any("ahead of the node clock" in t for k, t in rig.node.recent_warnings if k == "future_stamp")
    for _ in range(3):
        _good(rig, stamps)
    # backwards in time (each pair older than the last): still answered
    back = [stamps.t - k * NS_PER_S for k in range(1, 4)]
    for s in back:
        assert rig.send_pair(_pano(), _pano(), np.array([1.0, 0.0, 0.0]), s)
    assert [stamp_to_ns(m.header.stamp) for m in rig.layouts[-3:]] == back
    # a duplicated anchor stamp: the earlier one is dropped, counted, and the pair answered with the newer
    s = stamps()
    rig.pub_a.publish(rig.image(_pano(seed=7), s, "pano_a"))
    assert wait_for(lambda: rig.node._sync.queue_lengths()[0] == 1)
    assert rig.send_pair(_pano(), _pano(), np.array([1.0, 0.0, 0.0]), s)
    assert rig.node.stats.bad_input["duplicate_stamp"] == 1
    np.testing.assert_array_equal(rig.estimator.calls[-1][0], _pano())
    # a stamp no clock makes (nanosec >= 1e9, which outputs would carry as another stamp): refused, counted
    bad = rig.image(_pano(), stamps(), "pano_a")
    bad.header.stamp.nanosec = 2_000_000_000
    rig.pub_a.publish(bad)
    assert wait_for(lambda: rig.node.stats.bad_input["bad_stamp"] == 1)
    assert any("not a valid time" in t for k, t in rig.node.recent_warnings if k == "bad_stamp")
    _good(rig, stamps)
    # the future limit is a parameter; 0 turns it off
    assert rig.node.set_parameters([Parameter("max_future_stamp_s", value=0.0)])[0].successful
    far = (now_s + 10**6) * NS_PER_S
    assert rig.send_pair(_pano(), _pano(), np.array([1.0, 0.0, 0.0]), far)


def test_invalid_parameter_values_at_run_time_are_refused(rig_of):
    rig = rig_of()
    node = rig.node
    stamps = Stamps(5000)
    _good(rig, stamps)
    for name, value in (("max_image_pixels", 0), ("max_image_pixels", -5), ("min_image_rows", 0),
                        ("max_pose_translation_m", -1.0), ("max_pose_translation_m", float("nan")),
                        ("max_future_stamp_s", -5.0), ("partner_timeout_s", 0.0), ("camera_height", float("nan")),
                        ("camera_height", float("inf")), ("camera_height", 0.0), ("sync_slop", 0.0),
                        ("sync_queue_size", 0), ("marker_width", float("nan")), ("warn_throttle", -1.0),
                        ("marker_color", [0.5, 0.5]), ("max_tilt_deg", 1e9)):
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful, (name, value)
        assert result.reason, (name, value)
    # a value of the wrong type is refused too
    assert not node.set_parameters([Parameter("camera_height", value="tall")])[0].successful
    assert node.get_parameter("camera_height").value == pytest.approx(1.4)
    assert node.get_parameter("max_image_pixels").value > 0
    _good(rig, stamps)


def test_lifecycle_transitions_while_a_pair_is_in_flight(rig_of):
    gate, started = threading.Event(), threading.Event()

    class Slow(GuessPlusDelta):
        def estimate(self, *args):
            started.set()
            gate.wait(10.0)
            return super().estimate(*args)

    rig = rig_of(estimator=Slow())
    node = rig.node
    call = lifecycle_caller(rig)
    stamps = Stamps(6000)
    try:
        # deactivate while the estimator runs: the result is discarded (counted), not published
        s = stamps()
        rig.publish(rig.image(_pano(), s, "pano_a"), rig.image(_pano(), s, "pano_b"),
                    make_pose_stamped(TYPES, s, "pano_a", (1, 0, 0)))
        assert started.wait(10.0)
        assert call(label="deactivate")
        gate.set()
        assert wait_for(lambda: node.stats.discarded_inactive == 1)
        assert not rig.layouts
        assert call(label="activate")
        assert wait_for(lambda: all(p.get_subscription_count() > 0 for p in (rig.pub_a, rig.pub_b, rig.pub_p)))
        _good(rig, stamps)
        # deactivate + cleanup while the estimator runs, then configure + activate again
        gate.clear()
        started.clear()
        s = stamps()
        rig.publish(rig.image(_pano(), s, "pano_a"), rig.image(_pano(), s, "pano_b"),
                    make_pose_stamped(TYPES, s, "pano_a", (1, 0, 0)))
        assert started.wait(10.0)
        threading.Timer(0.3, gate.set).start()
        assert call(label="deactivate")
        assert call(label="cleanup")
        assert node._worker is None and not node._pubs
        n = len(rig.layouts)
        assert call(label="configure")
        assert call(label="activate")
        assert wait_for(lambda: all(p.get_subscription_count() > 0 for p in (rig.pub_a, rig.pub_b, rig.pub_p))
                        and rig.peer.count_publishers(f"{rig.ns}/psmnet/layout") > 0)
        time.sleep(0.5)  # the new publishers are matched by the recorder
        assert len(rig.layouts) == n  # the in-flight pair was never published
        _good(rig, stamps)
    finally:
        gate.set()


def test_a_flood_of_pairs_is_bounded_and_counted(rig_of):
    class Busy(GuessPlusDelta):
        def estimate(self, *args):
            time.sleep(0.1)  # a model much slower than the flood, even on a loaded machine
            return super().estimate(*args)

    rig = rig_of(estimator=Busy())
    node = rig.node
    stamps = Stamps(7000)
    _good(rig, stamps)
    rss = []
    last = 0
    for _ in range(2):
        sent = [stamps() for _ in range(50)]
        msgs = [(rig.image(_pano(h=32), s, "pano_a"), rig.image(_pano(h=32), s, "pano_b"),
                 make_pose_stamped(TYPES, s, "pano_a", (1, 0, 0))) for s in sent]
        for triple in msgs:
            rig.publish(*triple)
        last = sent[-1]
        assert wait_for(lambda: rig.layouts and stamp_to_ns(rig.layouts[-1].header.stamp) == last, 30.0), \
            "the newest pair of the flood was not answered"
        assert wait_for(lambda: not node._worker.busy, 10.0)
        rss.append(_rss_mb())
    values = dict(node.diagnostic_values())
    # every matched pair is answered or dropped by the latest-only hand-off, and the drops are counted
    assert int(values["outputs"]) + int(values["dropped_busy"]) == int(values["pairs_matched"])
    assert int(values["dropped_busy"]) > 0
    # latency bounded: the hand-off keeps at most one pair waiting (generous bound, timings are noisy)
    assert float(values["latency_ms_p95"]) < 5000.0
    assert rss[1] - rss[0] < 50.0, f"memory grew from {rss[0]:.0f} to {rss[1]:.0f} MB over the second flood"
    _good(rig, stamps)


def test_a_missing_partner_stream_is_warned_about(rig_of):
    rig = rig_of(partner_timeout_s=0.6)
    stamps = Stamps(8000)
    _good(rig, stamps)
    end = time.monotonic() + 2.0
    while time.monotonic() < end:  # anchor images keep coming, the secondary camera is silent
        s = stamps()
        rig.pub_a.publish(rig.image(_pano(), s, "pano_a"))
        rig.pub_p.publish(make_pose_stamped(TYPES, s, "pano_a", (1, 0, 0)))
        time.sleep(0.1)
    assert wait_for(lambda: any(k == "partner_missing" for k, _ in rig.node.recent_warnings), 5.0)
    text = [t for k, t in rig.node.recent_warnings if k == "partner_missing"][-1]
    assert "nothing from secondary" in text and "anchor" in text, text
    assert dict(rig.node.diagnostic_values())["waiting_for"] == "secondary"
    assert rig.node.stats.partner_missing_episodes >= 1
    assert rig.node.message_lost_supported is not None
    _good(rig, stamps)


def test_lost_messages_are_counted_and_warned_with_the_fix(rig_of):
    """The RMW's message-lost event (here called as Fast DDS calls it; tests/test_ros_dds_large_images.py
    makes real losses) is counted per input and warned about with the cause and the fix."""
    from types import SimpleNamespace

    rig = rig_of()
    assert rig.node.message_lost_supported is True  # Fast DDS reports losses
    rig.node._lost_cb("secondary", "secondary/image")(SimpleNamespace(total_count=3, total_count_change=3))
    values = dict(rig.node.diagnostic_values())
    assert values["lost/secondary"] == "3" and values["lost/anchor"] == "0" and values["lost_total"] == "3"
    assert values["message_lost_supported"] == "yes"
    text = [t for k, t in rig.node.recent_warnings if k == "message_lost/secondary"][-1]
    assert f"{rig.ns}/secondary/image" in text and "3 message(s) lost" in text
    assert "best-effort" in text and "fastdds_large_images.xml" in text and "compressed" in text
    from psmnet_ros.diagnostics import WARN, level_of

    assert level_of(rig.node.stats, True) == (WARN, "3 input messages lost in transport")
    _good(rig, Stamps(9000))


class _NoLostEvents(PsmnetNode):
    """A node on an RMW without the message-lost event (as rclpy reports it: UnsupportedEventTypeError)."""

    def create_subscription(self, *args, event_callbacks=None, **kw):
        if event_callbacks is not None and event_callbacks.message_lost is not None:
            raise UnsupportedEventTypeError("message lost events are not supported (simulated RMW)")
        return super().create_subscription(*args, event_callbacks=event_callbacks, **kw)


def test_an_rmw_without_lost_message_events_is_named(rig_of):
    rig = rig_of(node_cls=_NoLostEvents)
    assert rig.node.message_lost_supported is False
    assert dict(rig.node.diagnostic_values())["message_lost_supported"] == "no"
    assert any("does not report lost messages" in t for k, t in rig.node.recent_warnings)
    _good(rig, Stamps(9100))
