"""The floor-plan node and its incremental core: the keyframe rule, odometry at a stamp, iSAM2 against the batch
solver, the occupancy grid, and psmnet_floorplan_node with real rclpy answering a played synthetic tour.

The node's estimator is the test double of tests/test_floorplan_bag.py (each panorama's index is its colour; the
answer is the true relative pose and the anchor's true room), so what is tested is the node's data path.
"""
from __future__ import annotations

import json
import math
import os
import threading
import time
from typing import Any, List

import numpy as np
import pytest

from psmnet_core.floorplan.graph import GraphConfig, measurement_from_truth, optimise_tour
from psmnet_core.floorplan.incremental import (IncrementalGraph, KeyframeRule, KeyframeSelector, occupancy_grid,
                                               pose_at)
from psmnet_core.floorplan.pairs import PairingConfig, select_pairs
from psmnet_core.floorplan.tour import DriftModel, Tour, TourPano, drift_poses
from psmnet_core.geometry import pose2d
from waiting import wait_for
from test_floorplan_bag import (NS, ROOMS, RULE, STEP_NS, T0, TruthEstimator, expected_keyframes, odometry,
                                pano_rgb, room_ious, tour_truth)

try:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray, PoseStamped
    from nav_msgs.msg import OccupancyGrid, Odometry
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CompressedImage, Image
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import MarkerArray

    HAVE_ROS = True
except ImportError:  # the core tests below run without ROS
    HAVE_ROS = False
needs_ros = pytest.mark.skipif(not HAVE_ROS, reason="rclpy and the ROS message packages are not installed")


# ------------------------------------------------------------------------------------------------ keyframe rule


def test_keyframe_rule_counts_distance_and_turn_since_the_last_keyframe():
    sel = KeyframeSelector(KeyframeRule(distance_m=1.0, turn_deg=30.0))
    offers = [([0.0, 0.0, 0.0], True),  # the first panorama is a keyframe
              ([0.6, 0.0, 0.0], False), ([1.1, 0.0, 0.0], True),  # 1.1 m travelled
              ([1.1, 0.0, math.radians(20)], False), ([1.1, 0.0, math.radians(35)], True),  # 35 deg turned
              ([1.5, 0.0, math.radians(35)], False), ([1.1, 0.0, math.radians(35)], False),  # out and back: 0.8 m
              ([1.5, 0.0, math.radians(35)], True)]  # and out again: 1.2 m travelled, 0.4 m from the keyframe
    got = []
    for pose, _ in offers:
        k = sel.offer(pose)
        got.append(k)
        if k:
            sel.accept()
    assert got == [want for _, want in offers]
    # a keyframe that is offered but not accepted (its image was unusable) passes to the next panorama
    sel = KeyframeSelector(KeyframeRule(1.0, 30.0))
    assert sel.offer([0, 0, 0])
    sel.accept()
    assert sel.offer([1.2, 0, 0])  # not accepted
    assert sel.offer([1.2, 0, 0]) and sel.keyframes == 1
    # yaw is wrapped: -179 deg to 179 deg is a turn of 2 degrees
    sel = KeyframeSelector(KeyframeRule(1.0, 30.0))
    sel.offer([0, 0, math.radians(-179)])
    sel.accept()
    assert not sel.offer([0, 0, math.radians(179)])
    with pytest.raises(ValueError, match="distance_m"):
        KeyframeRule(-1.0, 30.0)


def test_pose_at_interpolates_between_close_samples_only():
    stamps = [0, 100, 200]
    poses = [np.array([0.0, 0.0, 3.0]), np.array([1.0, 2.0, -3.0]), np.array([2.0, 2.0, 0.0])]
    mid = pose_at(stamps, poses, 50, 60)
    np.testing.assert_allclose(mid[:2], [0.5, 1.0])
    assert abs(pose2d.wrap_angle(mid[2] - math.pi)) < 1e-12  # 3 and -3 rad: the short way, through pi
    assert pose_at(stamps, poses, 50, 40) is None  # both samples 50 ns away, the gap allows 40
    np.testing.assert_allclose(pose_at(stamps, poses, 230, 50), poses[2])  # past the end: the nearest
    np.testing.assert_allclose(pose_at(stamps, poses, 100, 0), poses[1])
    assert pose_at([], [], 5, 10) is None


# ------------------------------------------------------------------------------------------------ iSAM2


def _loop(n: int = 12, seed: int = 3):
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    true = np.stack([3 * np.cos(t), 2 * np.sin(t), pose2d.wrap_angle(t + 0.3)], -1)
    drift = DriftModel(0.1, 3.0)
    guess = drift_poses(true, drift, seed)
    tour = Tour([TourPano(f"p{k}", None, guess[k], 1.5, true[k]) for k in range(n)], "loop")
    rng = np.random.default_rng(seed)
    ms = []
    for a, b in select_pairs(tour, PairingConfig(4.5)):
        m = measurement_from_truth(true, a, b, 0.05, 0.02)
        m.pose = m.pose + rng.normal(0.0, 0.01, 3)  # inconsistent measurements: the optimum is not the truth
        ms.append(m)
    return true, guess, drift, ms


def _incremental(guess, ms, drift, cfg) -> IncrementalGraph:
    g = IncrementalGraph(drift, cfg)
    for k in range(len(guess)):
        g.add_keyframe(guess[k], [m for m in ms if m.b == k])
    return g


def test_isam2_equals_the_batch_solution_within_1e6():
    true, guess, drift, ms = _loop()
    cfg = GraphConfig()
    batch = optimise_tour(guess, ms, drift, cfg)
    g = _incremental(guess, ms, drift, cfg)
    assert np.abs(g.poses - batch.poses).max() > 1e-4  # one iSAM2 step per keyframe is not yet the optimum
    g.refine()
    inc = g.result()
    d = inc.poses - batch.poses
    d[:, 2] = pose2d.wrap_angle(d[:, 2])
    assert np.abs(d).max() < 1e-6, np.abs(d).max()
    by_pair = {(r.a, r.b): r for r in batch.pairs}
    for r in inc.pairs:  # the same factors: residuals and weights agree
        assert r.whitened_error == pytest.approx(by_pair[(r.a, r.b)].whitened_error, abs=1e-5)
        assert r.weight == pytest.approx(by_pair[(r.a, r.b)].weight, abs=1e-6)
    assert inc.error_final == pytest.approx(batch.error_final, rel=1e-9)
    assert inc.error_initial == pytest.approx(batch.error_initial, rel=1e-12)


def test_isam2_down_weights_the_pair_the_batch_down_weights():
    true, guess, drift, ms = _loop()
    ms[3].pose = ms[3].pose + np.array([1.5, 0.0, 0.0])
    cfg = GraphConfig()
    batch = optimise_tour(guess, ms, drift, cfg)
    g = _incremental(guess, ms, drift, cfg)
    g.refine()
    inc = g.result()
    assert {(r.a, r.b) for r in inc.down_weighted} == {(r.a, r.b) for r in batch.down_weighted} == {(ms[3].a, ms[3].b)}
    # Levenberg-Marquardt stops on its relative-error tolerance (1e-5) here; iSAM2 goes on to a lower error
    assert inc.error_final <= batch.error_final + 1e-9
    assert np.abs(inc.poses - batch.poses).max() < 1e-3


def test_isam2_refuses_a_pair_that_does_not_end_at_the_new_keyframe():
    _, guess, drift, ms = _loop()
    g = IncrementalGraph(drift)
    g.add_keyframe(guess[0])
    with pytest.raises(ValueError, match="must join an earlier keyframe to the new keyframe 1"):
        g.add_keyframe(guess[1], [measurement_from_truth(guess, 0, 2)])
    assert len(g) == 1


# ------------------------------------------------------------------------------------------------ grid


def test_occupancy_grid_cells_resolution_and_origin():
    grid = occupancy_grid([ROOMS["R0"], ROOMS["R1"]], resolution=0.1, margin_m=0.5, wall_cells=1)
    assert grid.resolution == 0.1
    np.testing.assert_allclose(grid.origin, [-0.5, -0.5], atol=1e-9)
    h, w = grid.cells.shape
    assert (w, h) == (90, 40)  # 8 m + 2 x 0.5 m by 3 m + 2 x 0.5 m

    def cell(x, y):
        return grid.cells[int((y - grid.origin[1]) / grid.resolution), int((x - grid.origin[0]) / grid.resolution)]

    assert cell(2.0, 1.5) == 0 and cell(6.0, 1.5) == 0  # floor
    assert cell(-0.3, 1.5) == -1 and cell(8.3, 2.0) == -1  # outside: unknown
    # the outlines are walls, in a cell beside the boundary (a boundary on a cell edge has one either side)
    for (x, y), (nx, ny) in (((0.0, 1.5), (1, 0)), ((4.0, 1.5), (1, 0)), ((6.0, 3.0), (0, 1)), ((8.0, 2.0), (1, 0))):
        assert 100 in (cell(x - 0.05 * nx, y - 0.05 * ny), cell(x + 0.05 * nx, y + 0.05 * ny)), (x, y)
    assert cell(0.25, 1.5) == 0 and cell(7.75, 1.5) == 0  # one cell wide
    assert set(np.unique(grid.cells)) == {-1, 0, 100}
    assert occupancy_grid([]) is None


# ------------------------------------------------------------------------------------------------ the node

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE) if HAVE_ROS else None


@pytest.fixture(scope="module")
def ros_context():
    from rclpy.executors import SingleThreadedExecutor

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=180 + os.getpid() % 50)  # a domain apart from the other ROS tests
    executor = SingleThreadedExecutor(context=ctx)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield ctx, executor
    executor.shutdown(timeout_sec=2.0)
    rclpy.shutdown(context=ctx)
    thread.join(5.0)


class Rig:
    """A FloorplanNode under a namespace of its own, a peer that plays the tour, and output recorders."""

    count = 0

    def __init__(self, ros_context, estimator, compressed: bool = False, pose_stamped: bool = False,
                 **params: Any) -> None:
        from psmnet_ros.floorplan_node import FloorplanNode
        from psmnet_ros.msg_types import rclpy_types

        ctx, self.executor = ros_context
        Rig.count += 1
        self.ns = f"/fprig{Rig.count}"
        self.types = rclpy_types()
        overrides = {"qos_reliability": "reliable", "warn_throttle": 0.0, "diagnostics_period": 0.2,
                     "keyframe_distance": RULE.distance_m, "keyframe_turn_deg": RULE.turn_deg, "camera_height": 1.4,
                     "grid_resolution": 0.1, "grid_margin": 0.5, "grid_wall_cells": 1,
                     "image_transport": "compressed" if compressed else "raw",
                     "odom_type": "pose_stamped" if pose_stamped else "odometry"}
        self.compressed, self.pose_stamped = compressed, pose_stamped
        overrides.update(params)
        self.estimator = estimator
        self.node = FloorplanNode(namespace=self.ns, context=ctx,
                                  estimator_factory=lambda checkpoint, device, options: estimator,
                                  parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        self.peer = rclpy.create_node(f"fppeer{Rig.count}", namespace=self.ns, context=ctx)
        self.pub_img = self.peer.create_publisher(CompressedImage if compressed else Image,
                                                  "panorama/image" + ("/compressed" if compressed else ""), RELIABLE)
        self.pub_odom = self.peer.create_publisher(PoseStamped if pose_stamped else Odometry, "odom", RELIABLE)
        self.markers: List[Any] = []
        self.grids: List[Any] = []
        self.poses: List[Any] = []
        self.diagnostics: List[Any] = []
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        base = f"{self.ns}/psmnet_floorplan"
        self.peer.create_subscription(MarkerArray, f"{base}/floorplan", self.markers.append, latched)
        self.peer.create_subscription(OccupancyGrid, f"{base}/floorplan_grid", self.grids.append, latched)
        self.peer.create_subscription(PoseArray, f"{base}/keyframe_poses", self.poses.append, latched)
        self.peer.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, RELIABLE)
        self.client = self.peer.create_client(Trigger, f"{base}/write_geojson")
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)
        assert wait_for(lambda: self.pub_img.get_subscription_count() > 0 and self.pub_odom.get_subscription_count() > 0
                        and self.peer.count_publishers(f"{base}/keyframe_poses") > 0
                        and self.client.service_is_ready()), "discovery timed out"

    def _on_diag(self, msg) -> None:
        if any(s.name.startswith(f"{self.node.get_name()}:") for s in msg.status):
            self.diagnostics.append(msg)

    def odom_msg(self, stamp: int, pose) -> Any:
        from psmnet_ros.pose_conversion import make_header, make_pose, make_pose_stamped

        if self.pose_stamped:
            return make_pose_stamped(self.types, stamp, "odom", pose)
        msg = Odometry(header=make_header(self.types, stamp, "odom"), child_frame_id="pano")
        msg.pose.pose = make_pose(self.types, pose)
        return msg

    def image_msg(self, stamp: int, rgb: np.ndarray, **fields) -> Any:
        from psmnet_ros.image_conversion import rgb_to_compressed_fields, rgb_to_image_fields
        from psmnet_ros.pose_conversion import make_header

        if self.compressed:
            msg = CompressedImage(**{**rgb_to_compressed_fields(rgb, "jpeg", 95), **fields})
        else:
            msg = Image(**{**rgb_to_image_fields(rgb), **fields})
        msg.header = make_header(self.types, stamp, "pano")
        return msg

    def send(self, pub, msg, name: str) -> None:
        """Publish and wait until the node has received it (so no queue overflows)."""
        before = self.node.stats.received[name]
        pub.publish(msg)
        assert wait_for(lambda: self.node.stats.received[name] > before, 5.0), f"{name} message not received"

    def call(self, timeout: float = 5.0):
        future = self.client.call_async(Trigger.Request())
        assert wait_for(future.done, timeout), "write_geojson did not answer"
        return future.result()

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.executor.remove_node(self.peer)
        self.node._release_all()
        self.node.destroy_node()
        self.peer.destroy_node()


def _xyyaw(p) -> List[float]:
    return [p.position.x, p.position.y, 2.0 * math.atan2(p.orientation.z, p.orientation.w)]


@needs_ros
@pytest.mark.parametrize("compressed,pose_stamped", [(False, False), (True, True)],
                         ids=["raw-odometry", "jpeg-posestamped"])
def test_node_maps_a_played_tour(ros_context, tmp_path, compressed, pose_stamped):
    true = tour_truth()
    odom = odometry(true)
    keys = expected_keyframes(odom)
    est = TruthEstimator(true)
    rig = Rig(ros_context, est, compressed, pose_stamped, geojson_path=str(tmp_path / "plan.geojson"))
    try:
        assert rig.call().success is False  # no room yet: a clear refusal, not an empty file
        assert not (tmp_path / "plan.geojson").exists()
        for i, pose in enumerate(odom):
            stamp = T0 + i * STEP_NS
            # the panorama first, half the time: it waits for the odometry of its stamp
            order = [("odometry", rig.pub_odom, rig.odom_msg(stamp, pose)),
                     ("panorama", rig.pub_img, rig.image_msg(stamp, pano_rgb(i)))]
            for name, pub, msg in (order[::-1] if i % 2 else order):
                rig.send(pub, msg, name)
        assert wait_for(lambda: rig.node.keyframe_count == len(keys) and rig.node.wait_idle(0.1), 20.0)
        assert wait_for(lambda: rig.poses and len(rig.poses[-1].poses) == len(keys), 10.0)
        node = rig.node
        assert sum(node.stats.bad_input.values()) == 0

        # the keyframes are the rule's, and the graph brings them back from the drifting odometry
        pa = rig.poses[-1]
        assert pa.header.frame_id == "map"
        assert pa.header.stamp.sec * NS + pa.header.stamp.nanosec == T0 + keys[-1] * STEP_NS
        poses = np.array([_xyyaw(p) for p in pa.poses])
        assert pose2d.pose_error(odom[keys], true[keys])[0].max() > 0.15
        trans, rot = pose2d.pose_error(poses, true[keys])
        assert trans.max() < 0.02 and rot.max() < 0.5
        # ... and equal what the batch solver makes of the same keyframes and pairs (iSAM2 refined)
        fp = node.floorplan
        batch = optimise_tour(odom[keys], fp.graph.measurements, DriftModel(), GraphConfig())
        assert np.abs(poses - batch.poses).max() < 1e-6
        assert len(fp.graph.measurements) == len(select_pairs(fp.tour, PairingConfig()))
        assert all(c[3] == 1.4 for c in est.calls)

        # one closed LINE_STRIP per room; each true room matched with IoU > 0.95
        markers = rig.markers[-1].markers
        assert markers[0].action == 3  # DELETEALL first: merged rooms do not linger
        rooms = [m for m in markers[1:]]
        assert len(rooms) == 3 and all(m.type == 4 and m.header.frame_id == "map" for m in rooms)
        polys = []
        for m in rooms:
            pts = np.array([[p.x, p.y] for p in m.points])
            np.testing.assert_allclose(pts[0], pts[-1])  # closed
            polys.append(pts[:-1])
        ious = room_ious(polys, poses[0], true[keys[0]])
        assert min(ious.values()) > 0.95, ious

        # the occupancy grid, read back: resolution, origin, floor, walls, unknown
        assert rig.grids
        g = rig.grids[-1]
        assert g.header.frame_id == "map"
        assert g.info.resolution == pytest.approx(0.1, abs=1e-6)
        ox, oy = g.info.origin.position.x, g.info.origin.position.y
        lo = np.concatenate(polys).min(0)
        for o, m in ((ox, lo[0]), (oy, lo[1])):
            assert abs(o / 0.1 - round(o / 0.1)) < 1e-6  # a multiple of the resolution
            assert m - 0.5 - 0.1 - 1e-9 <= o <= m - 0.5 + 1e-9  # the margin below the rooms
        cells = np.array(g.data, np.int8).reshape(g.info.height, g.info.width)

        def cell(x, y):
            return cells[int((y - oy) / 0.1), int((x - ox) / 0.1)]

        for centre in ((2.0, 1.5), (6.0, 1.5), (6.0, 4.5)):
            assert cell(*centre) == 0, centre
        assert cell(2.0, 4.5) == -1  # the corner no room covers
        assert (cells == 100).sum() > 2 * (8 + 6) / 0.1  # the walls' length in cells, at least
        assert cells[:, 0].max() == -1 and cells[0, :].max() == -1  # the margin is unknown

        # the GeoJSON service writes the current rooms
        resp = rig.call()
        assert resp.success, resp.message
        geo = json.loads((tmp_path / "plan.geojson").read_text())
        assert geo["type"] == "FeatureCollection" and len(geo["features"]) == 3
        rig.diagnostics.clear()  # one made after the last update
        assert wait_for(lambda: rig.diagnostics, 5.0)
        values = {kv.key: kv.value for kv in rig.diagnostics[-1].status[0].values}
        assert values["keyframes"] == str(len(keys)) and values["rooms"] == "3"
        assert values["received/panorama"] == str(len(true))
    finally:
        rig.close()


@needs_ros
def test_node_counts_bad_messages_and_keeps_running(ros_context):
    true = tour_truth()[:6]
    odom = odometry(true)
    rig = Rig(ros_context, TruthEstimator(true), keyframe_distance=0.0, keyframe_turn_deg=0.0)
    try:
        node = rig.node
        s = [T0 + i * STEP_NS for i in range(6)]
        nan_odom = rig.odom_msg(s[0] + 1000, odom[0])
        nan_odom.pose.pose.position.x = float("nan")
        rig.send(rig.pub_odom, nan_odom, "odometry")
        rig.send(rig.pub_odom, rig.odom_msg(s[0], odom[0]), "odometry")
        rig.send(rig.pub_odom, rig.odom_msg(s[1], odom[1]), "odometry")
        bad_stamp = rig.image_msg(s[0], pano_rgb(0))
        bad_stamp.header.stamp.nanosec = 1_500_000_000
        rig.send(rig.pub_img, bad_stamp, "panorama")
        rig.send(rig.pub_img, rig.image_msg(s[0], pano_rgb(0), encoding="yuv422"), "panorama")  # a keyframe's
        rig.send(rig.pub_img, rig.image_msg(s[0] + NS // 4, pano_rgb(0)), "panorama")  # 0.25 s from any odometry
        rig.send(rig.pub_img, rig.image_msg(s[0], pano_rgb(0, h=32)[:, :48]), "panorama")  # not 2:1
        rig.send(rig.pub_img, rig.image_msg(s[0], pano_rgb(0)), "panorama")  # good: keyframe 0
        rig.send(rig.pub_img, rig.image_msg(s[1], pano_rgb(1, h=32)), "panorama")  # smaller than the model takes
        rig.send(rig.pub_img, rig.image_msg(s[1], pano_rgb(1)), "panorama")  # good: keyframe 1
        assert wait_for(lambda: node.keyframe_count == 2 and rig.poses and len(rig.poses[-1].poses) == 2, 10.0)
        bad = dict(node.stats.bad_input)
        assert bad == {"nan_pose": 1, "bad_stamp": 1, "unknown_encoding": 1, "no_odometry": 1, "not_2to1": 1,
                       "too_small": 1}, bad
        texts = " | ".join(t for _, t in node.recent_warnings)
        assert "no odometry within odom_max_gap_s = 0.1 s" in texts and "yuv422" in texts
        # an estimator that fails costs its pair, not the node
        rig.estimator.estimate = lambda *a, **k: (_ for _ in ()).throw(RuntimeError("model exploded"))
        rig.send(rig.pub_odom, rig.odom_msg(s[2], odom[2]), "odometry")
        rig.send(rig.pub_img, rig.image_msg(s[2], pano_rgb(2)), "panorama")
        assert wait_for(lambda: rig.poses and len(rig.poses[-1].poses) == 3, 10.0)
        assert node.pairs_failed >= 2 and "model exploded" in " ".join(t for _, t in node.recent_warnings)
        assert wait_for(lambda: rig.diagnostics and any(
            kv.key == "bad_input/no_odometry" and kv.value == "1" for kv in rig.diagnostics[-1].status[0].values), 5.0)
    finally:
        rig.close()


@needs_ros
def test_node_waits_for_late_odometry_then_uses_what_arrived_and_restarts_on_cleanup(ros_context):
    true = tour_truth()[:3]
    odom = odometry(true)
    rig = Rig(ros_context, TruthEstimator(true), keyframe_distance=0.0, keyframe_turn_deg=0.0, odom_wait_s=0.3)
    try:
        node = rig.node
        rig.send(rig.pub_img, rig.image_msg(T0, pano_rgb(0)), "panorama")  # before any odometry: it waits
        time.sleep(0.1)
        assert node.keyframe_count == 0
        rig.send(rig.pub_odom, rig.odom_msg(T0 - NS // 20, odom[0]), "odometry")  # 50 ms before it; none after
        assert wait_for(lambda: node.keyframe_count == 1, 5.0)  # answered after odom_wait_s with that sample
        assert sum(node.stats.bad_input.values()) == 0
        assert wait_for(lambda: rig.poses and len(rig.poses[-1].poses) == 1, 5.0)
        np.testing.assert_allclose(_xyyaw(rig.poses[-1].poses[0]), odom[0], atol=1e-9)
        # a cleanup drops the tour with the model; configure and activate start a new one
        from rclpy.lifecycle import TransitionCallbackReturn

        assert node.wait_idle(5.0)  # nothing in flight while the transitions run from this thread
        for step in (node.trigger_deactivate, node.trigger_cleanup, node.trigger_configure, node.trigger_activate):
            assert step() == TransitionCallbackReturn.SUCCESS, step.__name__
        assert node.keyframe_count == 0 and node.latest() is None
        assert wait_for(lambda: rig.pub_img.get_subscription_count() > 0, 5.0)
        for i in (1, 2):
            rig.send(rig.pub_odom, rig.odom_msg(T0 + i * STEP_NS, odom[i]), "odometry")
            rig.send(rig.pub_img, rig.image_msg(T0 + i * STEP_NS, pano_rgb(i)), "panorama")
        assert wait_for(lambda: node.keyframe_count == 2 and rig.poses and len(rig.poses[-1].poses) == 2, 5.0)
        np.testing.assert_allclose(_xyyaw(rig.poses[-1].poses[0]), odom[1], atol=1e-9)  # the new tour's first
    finally:
        rig.close()


@needs_ros
def test_node_with_the_tiny_model(ros_context, tiny_ckpt):
    """The real estimator behind the node (a random tiny model: the data path, not the accuracy)."""
    from psmnet_ros.estimator_factory import default_estimator_factory

    odom = odometry(tour_truth())[:8]
    est = default_estimator_factory(str(tiny_ckpt), "cpu", {"num_threads": 1})
    rig = Rig(ros_context, est, compressed=True, keyframe_distance=1.0)
    try:
        keys = expected_keyframes(odom, KeyframeRule(1.0, RULE.turn_deg))
        for i, pose in enumerate(odom):
            rig.send(rig.pub_odom, rig.odom_msg(T0 + i * STEP_NS, pose), "odometry")
            rig.send(rig.pub_img, rig.image_msg(T0 + i * STEP_NS, pano_rgb(i)), "panorama")
        assert wait_for(lambda: rig.poses and len(rig.poses[-1].poses) == len(keys), 30.0)
        assert rig.node.wait_idle(10.0)
        assert rig.node.pairs_failed == 0 and rig.node.stats.estimator_errors == 0
        fp = rig.node.floorplan
        assert len(fp.graph.measurements) == len(select_pairs(fp.tour, PairingConfig())) > 0
        assert np.isfinite(np.array([_xyyaw(p) for p in rig.poses[-1].poses])).all()
    finally:
        rig.close()


@needs_ros
def test_an_invalid_lifecycle_request_is_refused_not_fatal(ros_context):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    rig = Rig(ros_context, TruthEstimator(tour_truth()))
    try:
        client = rig.peer.create_client(ChangeState, f"{rig.ns}/psmnet_floorplan/change_state")
        assert wait_for(client.service_is_ready, 5.0)
        future = client.call_async(ChangeState.Request(transition=Transition(id=Transition.TRANSITION_ACTIVATE)))
        assert wait_for(future.done, 10.0), "change_state did not answer (the node died?)"
        assert future.result().success is False  # activate while active
        assert rig.node.stats.lifecycle_refused == 1
        assert any("not valid from state 'active'" in t for _, t in rig.node.recent_warnings)
        assert rig.call().success is False  # still serving: no room yet
    finally:
        rig.close()
