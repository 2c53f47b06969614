"""The ``psmnet_floorplan_node`` lifecycle node: panoramas and odometry in, a growing floor plan out.

Topics (relative, remappable):
  in   panorama/image                    sensor_msgs/Image (or CompressedImage on panorama/image/compressed)
  in   odom                              nav_msgs/Odometry (or geometry_msgs/PoseStamped, ``odom_type``)
  out  ~/floorplan                       visualization_msgs/MarkerArray, one closed LINE_STRIP per room
  out  ~/floorplan_grid                  nav_msgs/OccupancyGrid: floor 0, walls 100, unknown -1
  out  ~/keyframe_poses                  geometry_msgs/PoseArray, the optimised keyframe poses
  out  /diagnostics                      diagnostic_msgs/DiagnosticArray
  srv  ~/write_geojson                   std_srvs/Trigger: the rooms as GeoJSON at ``geojson_path``

Each panorama gets its odometry pose at its stamp; the keyframe rule (``keyframe_distance``,
``keyframe_turn_deg``) picks the keyframes; each keyframe is paired with the earlier ones in reach and the
pairs are estimated on a worker thread, which updates the pose graph (iSAM2) and publishes. The work is
``psmnet_core.floorplan.incremental``'s; this node holds parameters, subscriptions and publishers
(docs/floorplan.md, "The node").
"""
from __future__ import annotations

import array
import bisect
import sys
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Deque, Dict, List, Optional, Sequence, Tuple

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from psmnet_core.estimator_options import SPECS as OPTION_SPECS
from psmnet_core.estimator_options import EstimatorOptions
from psmnet_core.floorplan.candidates import CandidateConfig
from psmnet_core.floorplan.cli import SINGLE_VIEW_THRESHOLD, TRANSLATION_SEARCH_M, estimator_measurement
from psmnet_core.floorplan.graph import GraphConfig, PairMeasurement
from psmnet_core.floorplan.incremental import (Grid, IncrementalFloorplan, KeyframeRule, KeyframeSelector,
                                               occupancy_grid, pose_at)
from psmnet_core.floorplan.output import write_geojson
from psmnet_core.floorplan.pairs import PairingConfig
from psmnet_core.floorplan.rooms import ROOM_LAYOUTS, Room, RoomConfig
from psmnet_core.floorplan.tour import DriftModel, Tour, TourPano
from psmnet_ros import node as pair_node
from psmnet_ros.diagnostics import NodeStats, level_of, make_diagnostic_array
from psmnet_ros.estimator_factory import default_estimator_factory, resolve_device
from psmnet_ros.estimator_worker import EstimatorWorker
from psmnet_ros.image_conversion import ImageConversionError, compressed_msg_to_rgb
from psmnet_ros.msg_types import MsgTypes, rclpy_types
from psmnet_ros.pair_processing import check_estimate, image_to_rgb
from psmnet_ros.pose_conversion import (PoseConversionError, make_header, make_layout_marker, make_pose,
                                        pose_msg_to_xyyaw)
from psmnet_ros.sync import valid_stamp_ns

EstimatorFactory = pair_node.EstimatorFactory
INPUTS = ("panorama", "odometry")
_d = pair_node._descriptor  # the pair node's parameter descriptors, ranges and checks

PARAMETERS: Dict[str, Tuple[Any, ParameterDescriptor]] = {
    "checkpoint": pair_node.PARAMETERS["checkpoint"],
    "camera_height": (1.6, _d("Camera height above the floor in metres", float_range=(0.05, 10.0))),
    "image_transport": pair_node.PARAMETERS["image_transport"],
    "odom_type": ("odometry", _d("odometry: nav_msgs/Odometry on odom; pose_stamped: geometry_msgs/PoseStamped on odom",
                                 read_only=True, constraints="odometry | pose_stamped")),
    "qos_reliability": pair_node.PARAMETERS["qos_reliability"],
    "qos_depth": pair_node.PARAMETERS["qos_depth"],
    "map_frame": ("map", _d("frame_id of the outputs: the odometry frame as corrected by the pose graph (the two "
                            "coincide at the first keyframe)", read_only=True)),
    "keyframe_distance": (1.0, _d("A panorama becomes a keyframe after this many metres travelled since the last "
                                  "keyframe", read_only=True, float_range=(0.0, 100.0))),
    "keyframe_turn_deg": (30.0, _d("... or after turning this many degrees", read_only=True,
                                   float_range=(0.0, 3600.0))),
    "odom_max_gap_s": (0.1, _d("A panorama needs an odometry sample within this many seconds of its stamp "
                               "(interpolated between the samples around it)", float_range=(0.0, 60.0))),
    "max_pending_images": (5, _d("Panoramas held waiting for the odometry of their stamp; beyond this the oldest is "
                                 "answered with what has arrived", int_range=(1, 1000))),
    "odom_wait_s": (0.5, _d("A panorama newer than the newest odometry waits this long (s, steady clock) for the "
                            "odometry after its stamp, then is answered with what has arrived", read_only=True,
                            float_range=(0.01, 60.0))),
    "max_pair_distance": (PairingConfig.max_distance_m, _d("Pair a keyframe with the earlier ones whose guessed "
                                                           "positions lie within this many metres", read_only=True,
                                                           float_range=(0.01, 100.0))),
    "max_pairs_per_keyframe": (0, _d("Keep only the N nearest earlier keyframes of each new one; 0 = all in reach",
                                     read_only=True, int_range=(0, 100000))),
    "drift_translation": (DriftModel.translation_fraction, _d("Odometry translation sigma per metre of step",
                                                              read_only=True, float_range=(0.0, 1.0))),
    "drift_yaw_deg": (DriftModel.yaw_sigma_deg, _d("Odometry yaw sigma per step, degrees", read_only=True,
                                                   float_range=(0.0, 45.0))),
    "robust": (GraphConfig.robust, _d("Robust kernel of the pair factors", read_only=True,
                                      constraints="huber | cauchy")),
    "robust_k": (GraphConfig.robust_k, _d("Kernel width in sigmas", read_only=True, float_range=(0.001, 100.0))),
    "unregistered_translation_sigma_m": (GraphConfig.unregistered_translation_sigma_m, _d(
        "Translation sigma of the pairs whose translation the registration did not give: they constrain the yaw "
        "only (0: their covariance as measured)", read_only=True, float_range=(0.0, 1000.0))),
    "translation_search_m": (TRANSLATION_SEARCH_M, _d(
        "Where a pair's registration fails, search its translation this far (m) around the estimate; the graph "
        "takes a fit that agrees with it (0: off)", read_only=True, float_range=(0.0, 20.0))),
    "search_gate": (CandidateConfig.gate, _d(
        "A searched fit is taken within this squared Mahalanobis distance of the graph's relative pose",
        read_only=True, float_range=(0.001, 1e6))),
    "room_iou": (RoomConfig.iou_threshold, _d("Layouts overlapping by at least this IoU belong to one room",
                                              read_only=True, float_range=(0.01, 1.0))),
    "room_layouts": (RoomConfig.layouts, _d("The layouts the rooms are made of: every keyframe's own single-view "
                                            "layout, or the pair layouts (docs/floorplan.md)", read_only=True,
                                            constraints="single_views | pairs")),
    "single_view_threshold": (SINGLE_VIEW_THRESHOLD, _d(
        "Floor level of the single-view layouts the rooms are made of (a room is the union of its views, so each is "
        "cut tighter than a pair's layout)", read_only=True, float_range=(0.01, 0.99))),
    "single_views": (True, _d("Run a keyframe against itself for its room's layout (with room_layouts pairs: only "
                              "a keyframe no pair reached)", read_only=True)),
    "grid_resolution": (0.05, _d("Occupancy grid cell size (m)", float_range=(0.001, 10.0))),
    "grid_margin": (0.5, _d("Unknown border around the rooms in the occupancy grid (m)", float_range=(0.0, 100.0))),
    "grid_wall_cells": (2, _d("Wall thickness in the occupancy grid (cells)", int_range=(1, 100))),
    "marker_width": (0.05, _d("Room outline line width (m)", float_range=(0.001, 1.0))),
    "marker_color": ([0.1, 0.4, 0.9, 1.0], _d("Room outline colour r, g, b, a in [0, 1]",
                                              constraints="4 values in [0, 1], a > 0")),
    "geojson_path": ("floorplan.geojson", _d("Where ~/write_geojson writes (relative: to the working directory)")),
    "diagnostics_period": pair_node.PARAMETERS["diagnostics_period"],
    "warn_throttle": pair_node.PARAMETERS["warn_throttle"],
    "autostart": pair_node.PARAMETERS["autostart"],
    "max_image_pixels": pair_node.PARAMETERS["max_image_pixels"],
    "min_image_rows": pair_node.PARAMETERS["min_image_rows"],
    "max_tilt_deg": (5.0, _d("Largest roll/pitch (deg) of an odometry pose still treated as planar",
                             float_range=(0.0, 90.0))),
}
PARAMETERS.update(pair_node._option_parameters())


def validate_parameter(name: str, value: Any) -> Optional[str]:
    """Why ``value`` is not acceptable for ``name``, or None."""
    if name == "odom_type" and value not in ("odometry", "pose_stamped"):
        return f"odom_type must be 'odometry' or 'pose_stamped', got {value!r}"
    if name == "robust" and value not in ("huber", "cauchy"):
        return f"robust must be 'huber' or 'cauchy', got {value!r}"
    if name == "room_layouts" and value not in ROOM_LAYOUTS:
        return f"room_layouts must be one of {', '.join(ROOM_LAYOUTS)}, got {value!r}"
    if name == "geojson_path" and not str(value):
        return "geojson_path must not be empty"
    return pair_node.validate_parameter(name, value)


# ------------------------------------------------------------------------------------------------ messages


def floorplan_markers(types: MsgTypes, stamp_ns: int, frame_id: str, rooms: Sequence[Room],
                      color: Tuple[float, float, float, float], width: float) -> Any:
    """MarkerArray: a DELETEALL (rooms merge and vanish as the plan grows), then one closed LINE_STRIP per room
    on z = 0, ids 0..N-1 in namespace ``psmnet_floorplan``."""
    clear = make_layout_marker(types, stamp_ns, frame_id, np.zeros((0, 2)), 0.0, ns="psmnet_floorplan")
    clear.action = 3  # DELETEALL
    markers = [clear] + [make_layout_marker(types, stamp_ns, frame_id, room.polygon, 0.0, color=color, width=width,
                                            ns="psmnet_floorplan", marker_id=k) for k, room in enumerate(rooms)]
    return types["visualization_msgs/msg/MarkerArray"](markers=markers)


def occupancy_grid_msg(types: MsgTypes, stamp_ns: int, frame_id: str, grid: Grid) -> Any:
    """nav_msgs/OccupancyGrid of a :class:`Grid` (row-major from the origin cell, rows along y)."""
    height, width = grid.cells.shape
    info = types["nav_msgs/msg/MapMetaData"](
        map_load_time=make_header(types, stamp_ns, "").stamp, resolution=float(grid.resolution),
        width=int(width), height=int(height), origin=make_pose(types, (grid.origin[0], grid.origin[1], 0.0)))
    return types["nav_msgs/msg/OccupancyGrid"](header=make_header(types, stamp_ns, frame_id), info=info,
                                                data=array.array("b", grid.cells.astype(np.int8).tobytes()))


def pose_array_msg(types: MsgTypes, stamp_ns: int, frame_id: str, poses: np.ndarray) -> Any:
    return types["geometry_msgs/msg/PoseArray"](header=make_header(types, stamp_ns, frame_id),
                                                 poses=[make_pose(types, p) for p in np.asarray(poses).reshape(-1, 3)])


def odometry_pose(msg: Any, max_tilt_deg: float) -> np.ndarray:
    """(x, y, yaw) of a nav_msgs/Odometry or a geometry_msgs/PoseStamped (told apart by their fields)."""
    pose = msg.pose.pose if hasattr(msg, "child_frame_id") else msg.pose
    return pose_msg_to_xyyaw(pose, max_tilt_deg=max_tilt_deg).xyyaw


@dataclass
class _Keyframe:
    pano: TourPano
    stamp_ns: int
    image: Any  # (H, W, 3) RGB, or the CompressedImage message, decoded again when a pair needs it
    queued_at: float  # time.monotonic()


class _Session:
    """What one configuration builds up, owned by the worker: the keyframes, their images and the incremental floor
    plan. A cleanup while an update runs leaves that update to finish on its old session, which then publishes
    nothing; the next configure starts a new one."""

    def __init__(self, estimator: Any, max_pixels: int, make_floorplan: Callable[..., IncrementalFloorplan],
                 single_view_threshold: Optional[float] = None) -> None:
        self.estimator = estimator
        self.single_view_threshold = single_view_threshold
        self.max_pixels = max_pixels
        self.queue: Deque[_Keyframe] = deque()  # keyframes waiting for the worker (guarded by the node's lock)
        self.keyframes: List[_Keyframe] = []  # by tour index
        self.decoded: "OrderedDict[int, np.ndarray]" = OrderedDict()  # a few compressed keyframes, decoded
        self.floorplan = make_floorplan(self.measure)
        # tour, rooms, poses, stamp of the last keyframe, pair factors down-weighted
        self.latest: Optional[Tuple[Tour, List[Room], np.ndarray, int, int]] = None
        self.pairs_failed = 0

    def image(self, k: int) -> np.ndarray:
        img = self.keyframes[k].image
        if isinstance(img, np.ndarray):
            return img
        if k in self.decoded:
            self.decoded.move_to_end(k)
            return self.decoded[k]
        rgb = compressed_msg_to_rgb(img, max_pixels=self.max_pixels)
        self.decoded[k] = rgb
        while len(self.decoded) > 6:
            self.decoded.popitem(last=False)
        return rgb

    def measure(self, tour: Tour, a: int, b: int, guess: np.ndarray) -> PairMeasurement:
        return estimator_measurement(self.estimator, a, b, self.image(a), self.image(b), guess,
                                     tour.panos[a].camera_height, check=check_estimate,
                                     single_view_threshold=self.single_view_threshold)


class FloorplanNode(LifecycleNode):
    """Lifecycle node: configure loads the model, activate subscribes; cleanup drops the floor plan too."""

    # the pair node's handling of warnings, bad input, lifecycle requests and QoS events, unchanged
    _warn = pair_node.PsmnetNode._warn
    _bad = pair_node.PsmnetNode._bad
    _guard_change_state_service = pair_node.PsmnetNode._guard_change_state_service
    _refuse_transition = pair_node.PsmnetNode._refuse_transition
    on_cleanup = pair_node.PsmnetNode.on_cleanup  # each releases through its own _release_all
    on_shutdown = pair_node.PsmnetNode.on_shutdown
    _qos_cb = pair_node.PsmnetNode._qos_cb
    _lost_cb = pair_node.PsmnetNode._lost_cb

    def __init__(self, node_name: str = "psmnet_floorplan", estimator_factory: Optional[EstimatorFactory] = None,
                 **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._estimator_factory = estimator_factory or default_estimator_factory
        self._types = rclpy_types()
        self._stats = NodeStats(inputs=INPUTS)
        self._warn_lock = threading.Lock()
        self._last_warn: Dict[str, float] = {}
        self.recent_warnings: Deque[Tuple[str, str]] = deque(maxlen=200)
        self._estimator: Any = None
        self._device = "cpu"
        self._model_name = "none"
        self._worker: Optional[EstimatorWorker] = None
        self._subs: List[Any] = []
        self._pubs: Dict[str, Any] = {}
        self._service: Any = None
        self._diag_timer: Any = None
        self._wait_timer: Any = None
        self._active = False
        self._pub_lock = threading.Lock()
        self._input_lock = threading.Lock()  # odometry buffer, pending panoramas, keyframe rule
        self._queue_lock = threading.Lock()  # keyframes waiting for the worker
        self._result_lock = threading.Lock()  # the latest solution, read by the service
        self.message_lost_supported: Optional[bool] = None
        self.configure_error: Optional[str] = None
        self._reset_tour()
        self._guard_change_state_service()

        pair_node.declare_checked_parameters(self, PARAMETERS, validate_parameter)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        if self.get_parameter("autostart").value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    def _p(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _on_set_parameters(self, params: List[Any]) -> SetParametersResult:
        return pair_node.refuse_invalid(params, validate_parameter) or SetParametersResult(successful=True)

    def _reset_tour(self) -> None:
        self._odom_stamps: List[int] = []
        self._odom_poses: List[np.ndarray] = []
        self._pending: List[Tuple[int, Any, float]] = []  # (stamp ns, panorama, time.monotonic()), by stamp
        self._selector: Optional[KeyframeSelector] = None
        self._image_shape: Optional[Tuple[int, ...]] = None
        self._session: Optional[_Session] = None

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        checkpoint = self._p("checkpoint") or None
        try:
            device, warning = resolve_device(self._p("device"))
        except ValueError as exc:
            self.configure_error = f"could not use device {self._p('device')!r}: {exc}"
            self.get_logger().error(self.configure_error)
            return TransitionCallbackReturn.FAILURE
        if warning:
            self._warn("device", warning)
        try:
            values = {name: self._p(name) for name in OPTION_SPECS}
            values["pose_refinement"] = values["pose_refinement"] or EstimatorOptions.pose_refinement
            options = EstimatorOptions(**values).changed_kwargs()
            if float(self._p("translation_search_m")) > 0:  # the floor plan's own option, not a pair node's
                options["translation_search_m"] = float(self._p("translation_search_m"))
            self._estimator = self._estimator_factory(checkpoint, device, options)
        except Exception as exc:  # noqa: BLE001 - a failed load is reported, the node stays unconfigured
            self.configure_error = f"could not load the model ({checkpoint or 'shipped default'}): {exc}"
            self.get_logger().error(self.configure_error)
            return TransitionCallbackReturn.FAILURE
        self.configure_error = None
        self._device = device
        self._model_name = str(getattr(self._estimator, "checkpoint_path", None) or checkpoint or "shipped default")
        self._reset_tour()
        max_pairs = int(self._p("max_pairs_per_keyframe")) or None
        self._session = _Session(self._estimator, int(self._p("max_image_pixels")), lambda m: IncrementalFloorplan(
            m, source=f"{self.get_fully_qualified_name()} (live)",
            pairing=PairingConfig(float(self._p("max_pair_distance")), False, max_pairs),
            drift=DriftModel(float(self._p("drift_translation")), float(self._p("drift_yaw_deg"))),
            graph_cfg=GraphConfig(robust=self._p("robust"), robust_k=float(self._p("robust_k")),
                                  unregistered_translation_sigma_m=float(self._p("unregistered_translation_sigma_m"))),
            room_cfg=RoomConfig(iou_threshold=float(self._p("room_iou")), layouts=str(self._p("room_layouts"))),
            single_views=bool(self._p("single_views")),
            candidate_cfg=CandidateConfig(gate=float(self._p("search_gate")))),
            single_view_threshold=float(self._p("single_view_threshold")))
        self._selector = KeyframeSelector(KeyframeRule(float(self._p("keyframe_distance")),
                                                       float(self._p("keyframe_turn_deg"))))
        self._worker = EstimatorWorker(self._process, on_error=self._on_worker_error, name="psmnet-floorplan")
        # the map outputs are latched (transient local): a viewer that starts later gets the current plan
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        volatile = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                              durability=DurabilityPolicy.VOLATILE)
        for key, msgtype, topic, qos in (
            ("floorplan", "visualization_msgs/msg/MarkerArray", "~/floorplan", latched),
            ("grid", "nav_msgs/msg/OccupancyGrid", "~/floorplan_grid", latched),
            ("poses", "geometry_msgs/msg/PoseArray", "~/keyframe_poses", latched),
            ("diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "/diagnostics", volatile),
        ):
            self._pubs[key] = self.create_publisher(
                self._types[msgtype], topic, qos,
                event_callbacks=PublisherEventCallbacks(incompatible_qos=self._qos_cb("publisher", topic)))
        from std_srvs.srv import Trigger

        self._service = self.create_service(Trigger, "~/write_geojson", self._write_geojson)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_timer = self.create_timer(float(self._p("diagnostics_period")), self.publish_diagnostics,
                                             clock=steady)
        self._wait_timer = self.create_timer(min(0.1, float(self._p("odom_wait_s")) / 2), self._flush_pending,
                                             clock=steady)
        self.get_logger().info(f"configured: model {self._model_name} on {device}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        compressed = self._p("image_transport") == "compressed"
        reliability = (ReliabilityPolicy.RELIABLE if self._p("qos_reliability") == "reliable"
                       else ReliabilityPolicy.BEST_EFFORT)
        qos = QoSProfile(depth=int(self._p("qos_depth")), reliability=reliability, history=HistoryPolicy.KEEP_LAST,
                         durability=DurabilityPolicy.VOLATILE)
        image_type = self._types["sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"]
        odom_type = self._types["nav_msgs/msg/Odometry" if self._p("odom_type") == "odometry"
                                else "geometry_msgs/msg/PoseStamped"]
        # odometry comes far more often than panoramas: a deeper queue so that a burst is not lost
        odom_qos = QoSProfile(depth=max(50, int(self._p("qos_depth"))), reliability=reliability,
                              history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.VOLATILE)
        for name, topic, msgtype, q, cb in (
                ("panorama", "panorama/image" + ("/compressed" if compressed else ""), image_type, qos, self._on_image),
                ("odometry", "odom", odom_type, odom_qos, self._on_odom)):
            self._subs.append(self._subscribe(name, topic, msgtype, q, cb))
        self._active = True
        self.get_logger().info("active: subscribed to " + ", ".join(s.topic_name for s in self._subs))
        return super().on_activate(state)

    def _subscribe(self, name: str, topic: str, msgtype: Any, qos: QoSProfile, cb: Callable[[Any], None]) -> Any:
        incompatible = self._qos_cb("subscription", topic)
        if self.message_lost_supported is not False:
            try:
                sub = self.create_subscription(msgtype, topic, cb, qos, event_callbacks=SubscriptionEventCallbacks(
                    incompatible_qos=incompatible, message_lost=self._lost_cb(name, topic)))
                self.message_lost_supported = True
                return sub
            except Exception:  # noqa: BLE001 - UnsupportedEventTypeError: this RMW does not report losses
                self.message_lost_supported = False
        return self.create_subscription(msgtype, topic, cb, qos,
                                        event_callbacks=SubscriptionEventCallbacks(incompatible_qos=incompatible))

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release_subscriptions()
        return super().on_deactivate(state)

    def _release_subscriptions(self) -> None:
        self._active = False
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []

    def _release_all(self) -> None:
        self._release_subscriptions()
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        for timer in (self._diag_timer, self._wait_timer):
            if timer is not None:
                self.destroy_timer(timer)
        self._diag_timer = self._wait_timer = None
        if self._service is not None:
            self.destroy_service(self._service)
            self._service = None
        with self._pub_lock:
            pubs, self._pubs = self._pubs, {}
            for pub in pubs.values():
                self.destroy_publisher(pub)
        self._estimator = None
        self._session = None  # the floor plan goes with the model: a new configure starts a new tour

    # ------------------------------------------------------------------ inputs (executor thread)
    def _admit(self, name: str, msg: Any) -> Optional[int]:
        """Count an input and return its stamp, or None where it is not taken (inactive, or a bad stamp)."""
        self._stats.input(name)
        if not self._active:
            self._stats.count("skipped_inactive")
            return None
        try:
            return valid_stamp_ns(msg.header.stamp)
        except ValueError as exc:
            self._bad("bad_stamp", f"{name} message: {exc}")
            return None

    def _on_odom(self, msg: Any) -> None:
        stamp = self._admit("odometry", msg)
        if stamp is None:
            return
        try:
            pose = odometry_pose(msg, float(self._p("max_tilt_deg")))
        except PoseConversionError as exc:
            self._bad(exc.kind, f"odometry at {stamp} ns: {exc}")
            return
        with self._input_lock:
            i = bisect.bisect_left(self._odom_stamps, stamp)
            if i < len(self._odom_stamps) and self._odom_stamps[i] == stamp:
                self._odom_poses[i] = pose
            else:
                self._odom_stamps.insert(i, stamp)
                self._odom_poses.insert(i, pose)
            if len(self._odom_stamps) > 20000:  # about 7 minutes at 50 Hz; panoramas older than that are late
                del self._odom_stamps[:10000], self._odom_poses[:10000]
            ready = [p for p in self._pending if p[0] <= stamp]
            self._pending = [p for p in self._pending if p[0] > stamp]
        for s, m, _ in ready:
            self._offer(s, m)

    def _on_image(self, msg: Any) -> None:
        stamp = self._admit("panorama", msg)
        if stamp is None:
            return
        with self._input_lock:
            newest = self._odom_stamps[-1] if self._odom_stamps else None
            if newest is not None and newest >= stamp:
                ready = [(stamp, msg, 0.0)]
            else:  # its odometry may still be on the way
                self._pending.append((stamp, msg, time.monotonic()))
                self._pending.sort(key=lambda p: p[0])
                ready = []
                while len(self._pending) > int(self._p("max_pending_images")):
                    ready.append(self._pending.pop(0))
        for s, m, _ in ready:
            self._offer(s, m)

    def _flush_pending(self) -> None:
        """Timer: the panoramas that waited ``odom_wait_s`` for later odometry (the odometry stopped, or lags) are
        answered with what has arrived, oldest first."""
        limit = time.monotonic() - float(self._p("odom_wait_s"))
        with self._input_lock:
            n = 0
            while n < len(self._pending) and self._pending[n][2] <= limit:
                n += 1
            ready, self._pending = self._pending[:n], self._pending[n:]
        for s, m, _ in ready:
            self._offer(s, m)

    def _offer(self, stamp: int, msg: Any) -> None:
        """A panorama with its odometry pose to the keyframe rule; a keyframe's image is decoded and checked."""
        gap = int(float(self._p("odom_max_gap_s")) * 1e9)
        with self._input_lock:
            pose = pose_at(self._odom_stamps, self._odom_poses, stamp, gap)
            if pose is None:
                near = (f"odometry holds {len(self._odom_stamps)} samples" if not self._odom_stamps else
                        f"odometry covers {self._odom_stamps[0]} .. {self._odom_stamps[-1]} ns")
                self._bad("no_odometry", f"panorama at {stamp} ns: no odometry within odom_max_gap_s = "
                                         f"{gap / 1e9:g} s of its stamp ({near})")
                return
            selector = self._selector
            if selector is None or not selector.offer(pose):
                return
            try:
                rgb = image_to_rgb(msg, max_pixels=int(self._p("max_image_pixels")))
            except ImageConversionError as exc:
                self._bad(exc.kind, f"panorama at {stamp} ns: {exc}")
                return
            except Exception as exc:  # noqa: BLE001 - an exception here would end the executor
                self._bad("unexpected", f"panorama at {stamp} ns: {type(exc).__name__}: {exc}")
                return
            h, w = rgb.shape[:2]
            if w != 2 * h:
                self._bad("not_2to1", f"panorama at {stamp} ns is {w}x{h}: equirectangular input needs "
                                      "width = 2 x height")
                return
            if h < int(self._p("min_image_rows")):
                self._bad("too_small", f"panorama at {stamp} ns is {w}x{h}: at least {self._p('min_image_rows')} rows")
                return
            if self._image_shape is not None and rgb.shape != self._image_shape:
                self._bad("size_mismatch", f"panorama at {stamp} ns is {w}x{h} but the keyframes are "
                                           f"{self._image_shape[1]}x{self._image_shape[0]}")
                return
            self._image_shape = rgb.shape
            selector.accept()
            k = selector.keyframes - 1
        pano = TourPano(f"keyframe_{k:04d}_{stamp}", Path(self.resolve_topic_name("panorama/image")), pose,
                        float(self._p("camera_height")))
        keep = msg if not hasattr(msg, "encoding") else rgb  # compressed: its bytes, far smaller than the pixels
        session = self._session
        if session is None:
            return
        with self._queue_lock:
            session.queue.append(_Keyframe(pano, stamp, keep, time.monotonic()))
        worker = self._worker
        try:
            if worker is not None:
                worker.submit(None)  # a wake-up: the worker takes every queued keyframe
        except RuntimeError:
            pass

    # ------------------------------------------------------------------ worker thread
    def _process(self, _wake: Any) -> None:
        session = self._session
        if session is None:
            return
        fp = session.floorplan
        last: Optional[_Keyframe] = None
        t_est = 0.0
        while True:
            with self._queue_lock:
                if not session.queue:
                    break
                kf = session.queue.popleft()
            session.keyframes.append(kf)
            t0 = time.perf_counter()
            try:
                report = fp.add_keyframe(kf.pano)
            except Exception:
                session.keyframes.pop()
                raise
            t_est += time.perf_counter() - t0
            for text in report.failed:
                session.pairs_failed += 1
                self._stats.count("estimator_errors")
                self._warn("pair_failed", f"pair {text}")
            last = kf
        if last is None:
            return
        result, rooms = fp.solve()
        tour = Tour(list(fp.tour.panos), fp.tour.source)
        with self._result_lock:
            session.latest = (tour, rooms, result.poses, last.stamp_ns, len(result.down_weighted))
        if session is not self._session:  # cleaned up meanwhile
            self._stats.count("discarded_inactive")
            return
        self._publish(rooms, result.poses, last.stamp_ns)
        self._stats.output((time.monotonic() - last.queued_at) * 1000.0, t_est * 1000.0, not rooms)

    def _publish(self, rooms: List[Room], poses: np.ndarray, stamp_ns: int) -> None:
        frame = str(self._p("map_frame"))
        c = [float(v) for v in self._p("marker_color")]
        markers = floorplan_markers(self._types, stamp_ns, frame, rooms, (c[0], c[1], c[2], c[3]),
                                    float(self._p("marker_width")))
        grid = occupancy_grid([r.polygon for r in rooms], float(self._p("grid_resolution")),
                              float(self._p("grid_margin")), int(self._p("grid_wall_cells")))
        grid_msg = None if grid is None else occupancy_grid_msg(self._types, stamp_ns, frame, grid)
        poses_msg = pose_array_msg(self._types, stamp_ns, frame, poses)
        with self._pub_lock:
            pubs = self._pubs
            if not pubs or not self._active:
                self._stats.count("discarded_inactive")
                return
            pubs["floorplan"].publish(markers)
            if grid_msg is not None:
                pubs["grid"].publish(grid_msg)
            pubs["poses"].publish(poses_msg)

    def _on_worker_error(self, job: Any, exc: BaseException) -> None:
        self._stats.count("estimator_errors")
        self._warn("worker_error", f"floor-plan update failed: {type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------ service
    def _write_geojson(self, request: Any, response: Any) -> Any:
        latest = self.latest()
        path = Path(str(self._p("geojson_path"))).expanduser()
        if latest is None or not latest[1]:
            response.success, response.message = False, "no floor plan yet: no room has been built"
            return response
        tour, rooms = latest[0], latest[1]
        try:
            write_geojson(path, rooms, tour)
        except (OSError, ValueError) as exc:
            response.success, response.message = False, f"cannot write {path}: {exc}"
            self._warn("write_geojson", response.message)
            return response
        response.success, response.message = True, f"wrote {len(rooms)} room(s) to {path.resolve()}"
        return response

    # ------------------------------------------------------------------ diagnostics
    @property
    def stats(self) -> NodeStats:
        return self._stats

    @property
    def keyframe_count(self) -> int:
        session = self._session
        return len(session.keyframes) if session is not None else 0

    @property
    def pairs_failed(self) -> int:
        session = self._session
        return session.pairs_failed if session is not None else 0

    @property
    def floorplan(self) -> Optional[IncrementalFloorplan]:
        session = self._session
        return session.floorplan if session is not None else None

    def latest(self) -> Optional[Tuple[Tour, List[Room], np.ndarray, int, int]]:
        """(tour, rooms, poses, stamp of the last keyframe, pair factors down-weighted) of the last update."""
        session = self._session
        with self._result_lock:
            return session.latest if session is not None else None

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """True once no keyframe waits and the worker is idle (tests, shutdown)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            session = self._session
            with self._queue_lock:
                queued = bool(session and session.queue)
            worker = self._worker
            if not queued and (worker is None or worker.wait_idle(max(0.0, end - time.monotonic()))):
                with self._queue_lock:
                    if not (session and session.queue):
                        return True
            time.sleep(0.005)
        return False

    def diagnostic_values(self) -> List[Tuple[str, str]]:
        fp = self.floorplan
        latest = self.latest()
        with self._input_lock:
            pending = len(self._pending)
            odom = len(self._odom_stamps)
        session = self._session
        with self._queue_lock:
            queued = len(session.queue) if session is not None else 0
        extra = {
            "device": self._device, "model": self._model_name, "image_transport": self._p("image_transport"),
            "odom_type": self._p("odom_type"), "active": self._active,
            "keyframes": self.keyframe_count, "keyframes_queued": queued, "panoramas_waiting_for_odometry": pending,
            "odometry_samples": odom,
            "pairs_estimated": len(fp.graph.measurements) if fp is not None else 0, "pairs_failed": self.pairs_failed,
            "pairs_from_search": sum(m.from_search for m in list(fp.graph.measurements)) if fp is not None else 0,
            "pairs_down_weighted": latest[4] if latest else 0, "rooms": len(latest[1]) if latest else 0,
            "graph_updates": fp.graph.updates if fp is not None else 0,
            "message_lost_supported": {None: "unknown", True: "yes", False: "no"}[self.message_lost_supported],
        }
        return self._stats.snapshot(extra)

    def publish_diagnostics(self) -> None:
        level, message = level_of(self._stats, self._estimator is not None)
        msg = make_diagnostic_array(self._types, self.get_clock().now().nanoseconds,
                                    f"{self.get_name()}: psmnet_floorplan", self._device, level, message,
                                    self.diagnostic_values())
        with self._pub_lock:
            pub = self._pubs.get("diagnostics")
            if pub is not None:
                pub.publish(msg)


def main(argv: Optional[List[str]] = None) -> int:
    """Console entry point ``psmnet_floorplan_node`` (ROS arguments: ``--ros-args -p name:=value -r from:=to``)."""
    return pair_node.run_node(FloorplanNode, "psmnet_floorplan_node", argv)


if __name__ == "__main__":
    sys.exit(main())
