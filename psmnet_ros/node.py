"""The ``psmnet_node`` lifecycle node: synchronised panorama pairs + pose guess in, layout and refined pose out.

Topics (relative, remappable):
  in   anchor/image, secondary/image     sensor_msgs/Image (or CompressedImage on <base>/compressed)
  in   pose_guess                        geometry_msgs/PoseStamped, frame = the anchor's pano frame
  out  ~/refined_pose                    geometry_msgs/PoseWithCovarianceStamped
  out  ~/layout                          geometry_msgs/PolygonStamped (z = -camera_height)
  out  ~/layout_marker                   visualization_msgs/Marker (LINE_STRIP), when publish_marker
  out  /diagnostics                      diagnostic_msgs/DiagnosticArray

The estimator is injected (``estimator_factory``), so the node does not depend on which one runs.
"""
from __future__ import annotations

import re
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Deque, Dict, List, Optional, Tuple

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_policy_name_from_kind)

from psmnet_core.image_decode import DEFAULT_MAX_PIXELS
from psmnet_ros.diagnostics import NodeStats, level_of, make_diagnostic_array
from psmnet_core.estimator_options import SPECS as OPTION_SPECS
from psmnet_core.estimator_options import EstimatorOptions
from psmnet_ros.estimator_factory import default_estimator_factory, resolve_device
from psmnet_ros.estimator_worker import EstimatorWorker
from psmnet_ros.msg_types import rclpy_types
from psmnet_ros.pair_processing import BadInput, MarkerStyle, PairInput, build_outputs, prepare_pair
from psmnet_ros.sync import ApproximateTimeSynchronizer, valid_stamp_ns

# estimator_factory(checkpoint or None, device, options) -> object with .estimate(a, b, guess, camera_height)
EstimatorFactory = Callable[[Optional[str], str, Dict[str, Any]], Any]

INPUTS = ("anchor", "secondary", "pose_guess")
# what to do about lost input messages, named in the warning
LOSS_ADVICE = ("large messages over best-effort QoS are the usual cause (Fast DDS's default 512 KB shared-memory "
               "segment holds neither a camera-size raw image nor two large JPEGs at once); load "
               "config/fastdds_large_images.xml with FASTRTPS_DEFAULT_PROFILES_FILE in this node's and the camera "
               "driver's processes, or send smaller compressed images (image_transport:=compressed), or use "
               "reliable QoS on both sides (docs/ros.md, 'Large images')")
_DEVICE_RE = re.compile(r"^(cpu|cuda(:\d+)?)$")  # what psmnet_core.inference.resolve_device accepts


@dataclass
class _Job:
    pair: PairInput
    completed_at: float  # time.monotonic() when the synchroniser emitted the triple


def _descriptor(description: str, read_only: bool = False, float_range: Optional[Tuple[float, float]] = None,
                int_range: Optional[Tuple[int, int]] = None, constraints: str = "",
                dynamic_typing: bool = False) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, read_only=read_only, additional_constraints=constraints,
                            dynamic_typing=dynamic_typing)
    if float_range is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(float_range[0]), to_value=float(float_range[1]),
                                                     step=0.0)]
    if int_range is not None:
        d.integer_range = [IntegerRange(from_value=int(int_range[0]), to_value=int(int_range[1]), step=1)]
    return d


# name -> (default, descriptor)
PARAMETERS: Dict[str, Tuple[Any, ParameterDescriptor]] = {
    "checkpoint": ("", _descriptor("Model checkpoint (.pt); empty = the shipped default model", read_only=True)),
    "camera_height": (1.6, _descriptor("Camera height above the floor in metres (both cameras)",
                                       float_range=(0.05, 10.0))),
    "sync_slop": (0.05, _descriptor("Largest stamp spread (s, strict) of a synchronised triple",
                                    float_range=(0.0001, 10.0))),
    "sync_queue_size": (10, _descriptor("Messages kept per input by the synchroniser", int_range=(1, 1000))),
    "image_transport": ("raw", _descriptor("raw: sensor_msgs/Image on <base>; compressed: CompressedImage on "
                                           "<base>/compressed", read_only=True, constraints="raw | compressed")),
    "qos_reliability": ("best_effort", _descriptor("Reliability of the input subscriptions (camera drivers "
                                                   "publish best_effort)", read_only=True,
                                                   constraints="best_effort | reliable")),
    "qos_depth": (5, _descriptor("History depth of the input subscriptions", read_only=True, int_range=(1, 100))),
    "max_tilt_deg": (5.0, _descriptor("Largest roll/pitch (deg) of a pose guess still treated as planar",
                                      float_range=(0.0, 90.0))),
    "publish_marker": (True, _descriptor("Also publish the layout as a LINE_STRIP marker")),
    "marker_color": ([0.1, 0.9, 0.2, 1.0], _descriptor("Marker colour r, g, b, a in [0, 1]",
                                                       constraints="4 values in [0, 1], a > 0")),
    "marker_width": (0.03, _descriptor("Marker line width (m)", float_range=(0.001, 1.0))),
    "diagnostics_period": (1.0, _descriptor("Seconds between /diagnostics messages", read_only=True,
                                            float_range=(0.05, 60.0))),
    "warn_throttle": (5.0, _descriptor("Seconds between repeated warnings of the same kind",
                                       float_range=(0.0, 3600.0))),
    "autostart": (True, _descriptor("Configure and activate at start-up", read_only=True)),
    "max_image_pixels": (DEFAULT_MAX_PIXELS, _descriptor(
        "Largest image (width x height pixels) accepted; a larger one is refused from its header (raw) or its "
        "file header (compressed) before anything is decoded or copied", int_range=(1, 2 ** 31 - 1))),
    "min_image_rows": (64, _descriptor("Smallest panorama height (rows) accepted; the model needs 64",
                                       int_range=(1, 100000))),
    "max_future_stamp_s": (10.0, _descriptor(
        "Inputs stamped more than this (s) ahead of the node clock are refused, so they cannot wait in the "
        "synchroniser for a partner that never comes; 0 = no check (past stamps, as in replayed bags, are always "
        "accepted)", float_range=(0.0, 1.0e9))),
    "partner_timeout_s": (3.0, _descriptor("Warn when an input arrives but one of its partners has sent nothing for "
                                           "this long (s)", float_range=(0.1, 3600.0))),
}


def _option_parameters() -> Dict[str, Tuple[Any, ParameterDescriptor]]:
    """The estimator's options as parameters, from their one spec (psmnet_core.estimator_options): same names,
    defaults, ranges and help as the command-line tools; read-only unless the option may change while running."""
    defaults = EstimatorOptions()
    out = {}
    for name, spec in OPTION_SPECS.items():
        constraints = " | ".join(spec.choices) if spec.choices else ("cpu | cuda | cuda:N" if name == "device" else "")
        out[name] = (getattr(defaults, name), _descriptor(spec.help, read_only=not spec.runtime,
                                                          float_range=spec.range, constraints=constraints))
    return out


PARAMETERS.update(_option_parameters())


def validate_parameter(name: str, value: Any) -> Optional[str]:
    """Why ``value`` is not acceptable for ``name``, or None (the checks rclpy's ranges cannot express)."""
    if name == "image_transport" and value not in ("raw", "compressed"):
        return f"image_transport must be 'raw' or 'compressed', got {value!r}"
    if name == "qos_reliability" and value not in ("best_effort", "reliable"):
        return f"qos_reliability must be 'best_effort' or 'reliable', got {value!r}"
    if name == "device" and not _DEVICE_RE.match(str(value)):
        return f"device must be cpu, cuda or cuda:N, got {value!r}"
    if name in OPTION_SPECS and name != "device" and not (name == "pose_refinement" and value == ""):
        try:  # the options' own checks: choices and open ranges that rclpy's descriptors cannot express
            EstimatorOptions(**{name: value})
        except (TypeError, ValueError) as exc:
            return str(exc)
    if name == "marker_color":
        vals = list(value)
        if len(vals) != 4 or not all(0.0 <= float(v) <= 1.0 for v in vals):
            return f"marker_color must be 4 values r, g, b, a in [0, 1], got {vals}"
        if float(vals[3]) <= 0.0:
            return "marker_color alpha must be > 0 (an invisible marker)"
    return None


def declare_checked_parameters(node: Any, parameters: Dict[str, Tuple[Any, ParameterDescriptor]],
                               validate: Callable[[str, Any], Optional[str]]) -> None:
    """Declare every parameter, then check the values given at start-up; the first bad one destroys the node
    and raises ValueError naming it (both nodes of the package start this way)."""
    for name, (default, desc) in parameters.items():
        node.declare_parameter(name, default, desc)
    for name in parameters:
        reason = validate(name, node.get_parameter(name).value)
        if reason:
            node.destroy_node()
            raise ValueError(f"invalid parameter {name}: {reason}")


def refuse_invalid(params: List[Any], validate: Callable[[str, Any], Optional[str]]) -> Optional[SetParametersResult]:
    """The refusal of a run-time parameter change holding a bad value, or None when every value is good."""
    for p in params:
        reason = validate(p.name, p.value)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
    return None


class PsmnetNode(LifecycleNode):
    """Lifecycle node: configure loads the model, activate subscribes, deactivate/cleanup release them."""

    def __init__(self, node_name: str = "psmnet", estimator_factory: Optional[EstimatorFactory] = None,
                 **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._estimator_factory = estimator_factory or default_estimator_factory
        self._types = rclpy_types()
        self._stats = NodeStats(inputs=INPUTS)
        self._warn_lock = threading.Lock()
        self._last_warn: Dict[str, float] = {}
        self.recent_warnings: Deque[Tuple[str, str]] = deque(maxlen=200)  # (kind, text), newest last
        self._ignored_logged = False
        self._estimator: Any = None
        self._device = "cpu"
        self._model_name = "none"
        self._sync: Optional[ApproximateTimeSynchronizer] = None
        self._worker: Optional[EstimatorWorker] = None
        self._subs: List[Any] = []
        self._pubs: Dict[str, Any] = {}
        self._diag_timer: Any = None
        self._active = False
        self._activated_at = 0.0  # time.monotonic() of the last activation
        self._last_arrival: Dict[str, float] = {}  # input name -> time.monotonic() of its last message
        self._was_missing = False  # a partner was missing at the last check (counts episodes, not checks)
        self._pub_lock = threading.Lock()  # publishing vs. destroying the publishers (a transition mid-pair)
        self.message_lost_supported: Optional[bool] = None  # None until the first subscription is made
        self.configure_error: Optional[str] = None
        self._guard_change_state_service()

        declare_checked_parameters(self, PARAMETERS, validate_parameter)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        if self.get_parameter("autostart").value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    # ------------------------------------------------------------------ parameters
    def _p(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _on_set_parameters(self, params: List[Any]) -> SetParametersResult:
        refused = refuse_invalid(params, validate_parameter)
        if refused is not None:
            return refused
        for p in params:  # apply the run-time ones
            if p.name == "max_pose_translation_m" and hasattr(self._estimator, "max_pose_translation_m"):
                self._estimator.max_pose_translation_m = float(p.value)  # the estimator checks guesses too
            elif self._sync is not None and p.name == "sync_slop":
                self._sync.configure(slop=float(p.value))
            elif self._sync is not None and p.name == "sync_queue_size":
                self._sync.configure(queue_size=int(p.value))
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ warnings
    def _warn(self, kind: str, text: str) -> None:
        """Record a warning and log it, at most once per ``warn_throttle`` seconds for each kind."""
        now = time.monotonic()
        with self._warn_lock:
            self.recent_warnings.append((kind, text))
            last = self._last_warn.get(kind)
            if last is not None and now - last < float(self._p("warn_throttle")):
                return
            self._last_warn[kind] = now
        self.get_logger().warning(f"[{kind}] {text}")

    def _bad(self, kind: str, text: str) -> None:
        self._stats.bad(kind)
        self._warn(kind, f"skipped input: {text}")

    # ------------------------------------------------------------------ lifecycle
    def _guard_change_state_service(self) -> None:
        """Refuse invalid ``change_state`` requests instead of letting rclpy raise inside the service.

        rclpy's lifecycle service triggers the requested transition without checking it, and an id that is not
        valid from the current state (activate while active, an unknown id) raises RCLError in the executor,
        which ends the process: any peer on the graph could stop the node.
        """
        service = getattr(self, "_service_change_state", None)
        if service is None:  # no communication interface: nothing a peer can call
            return
        inner = service.callback

        def change_state(req: Any, resp: Any) -> Any:
            current = self._state_machine.current_state
            allowed = {t[0]: t[1] for t in self._state_machine.available_transitions}
            wanted = int(req.transition.id)
            if req.transition.label:
                by_label = {label: tid for tid, label in allowed.items()}
                if req.transition.label not in by_label:
                    return self._refuse_transition(resp, f"label {req.transition.label!r}", current, allowed)
                wanted = by_label[req.transition.label]
            if wanted not in allowed:
                return self._refuse_transition(resp, f"id {wanted}", current, allowed)
            try:
                return inner(req, resp)
            except Exception as exc:  # noqa: BLE001 - a failed transition is an error response, not a crash
                return self._refuse_transition(resp, f"id {wanted} ({type(exc).__name__}: {exc})", current, allowed)

        service.callback = change_state

    def _refuse_transition(self, resp: Any, what: str, current: Tuple[int, str], allowed: Dict[int, str]) -> Any:
        self._stats.count("lifecycle_refused")
        valid = ", ".join(f"{label} ({tid})" for tid, label in sorted(allowed.items())) or "none"
        self._warn("lifecycle_refused", f"change_state refused: transition {what} is not valid from state "
                                        f"{current[1]!r}; valid: {valid}")
        resp.success = False
        return resp

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        checkpoint = self._p("checkpoint") or None
        try:
            device, warning = resolve_device(self._p("device"))
        except ValueError as exc:  # e.g. cuda:3 on a machine with one GPU
            self.configure_error = f"could not use device {self._p('device')!r}: {exc}"
            self.get_logger().error(self.configure_error)
            return TransitionCallbackReturn.FAILURE
        if warning:
            self._warn("device", warning)
        try:
            values = {name: self._p(name) for name in OPTION_SPECS}
            values["pose_refinement"] = values["pose_refinement"] or EstimatorOptions.pose_refinement  # "": default
            options = EstimatorOptions(**values).changed_kwargs()
            self._estimator = self._estimator_factory(checkpoint, device, options)
        except Exception as exc:  # noqa: BLE001 - a failed load is reported, the node stays unconfigured
            self.configure_error = f"could not load the model ({checkpoint or 'shipped default'}): {exc}"
            self.get_logger().error(self.configure_error)
            return TransitionCallbackReturn.FAILURE
        self.configure_error = None
        self._device = device
        self._model_name = str(getattr(self._estimator, "checkpoint_path", None) or checkpoint or "shipped default")
        self._sync = ApproximateTimeSynchronizer(3, self._on_triple, queue_size=int(self._p("sync_queue_size")),
                                                 slop=float(self._p("sync_slop")))
        self._worker = EstimatorWorker(self._process, on_error=self._on_estimator_error)
        out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                             durability=DurabilityPolicy.VOLATILE)
        Msg = self._types
        for key, msgtype, topic in (
            ("refined_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", "~/refined_pose"),
            ("layout", "geometry_msgs/msg/PolygonStamped", "~/layout"),
            ("layout_marker", "visualization_msgs/msg/Marker", "~/layout_marker"),
            ("diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "/diagnostics"),
        ):
            self._pubs[key] = self.create_publisher(
                Msg[msgtype], topic, out_qos,
                event_callbacks=PublisherEventCallbacks(incompatible_qos=self._qos_cb("publisher", topic)))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_timer = self.create_timer(float(self._p("diagnostics_period")), self.publish_diagnostics,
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
        suffix = "/compressed" if compressed else ""
        topics = [("anchor/image" + suffix, image_type), ("secondary/image" + suffix, image_type),
                  ("pose_guess", self._types["geometry_msgs/msg/PoseStamped"])]
        for index, (topic, msgtype) in enumerate(topics):
            self._subs.append(self._subscribe(index, topic, msgtype, qos))
        self._last_arrival = {}
        self._activated_at = time.monotonic()
        self._active = True
        self.get_logger().info("active: subscribed to " + ", ".join(s.topic_name for s in self._subs))
        return super().on_activate(state)

    def _subscribe(self, index: int, topic: str, msgtype: Any, qos: QoSProfile) -> Any:
        """A subscription with QoS-incompatibility and, where the RMW reports it, message-lost events."""
        incompatible = self._qos_cb("subscription", topic)
        if self.message_lost_supported is not False:
            try:
                sub = self.create_subscription(msgtype, topic, self._input_cb(index), qos,
                                               event_callbacks=SubscriptionEventCallbacks(
                                                   incompatible_qos=incompatible,
                                                   message_lost=self._lost_cb(INPUTS[index], topic)))
                self.message_lost_supported = True
                return sub
            except UnsupportedEventTypeError:
                self.message_lost_supported = False
                self._warn("message_lost_unsupported", "this RMW does not report lost messages: losses in "
                                                       "transport cannot be counted")
        return self.create_subscription(msgtype, topic, self._input_cb(index), qos,
                                        event_callbacks=SubscriptionEventCallbacks(incompatible_qos=incompatible))

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release_subscriptions()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release_all()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release_all()
        return TransitionCallbackReturn.SUCCESS

    def _release_subscriptions(self) -> None:
        self._active = False
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        if self._sync is not None:
            self._sync.reset()

    def _release_all(self) -> None:
        self._release_subscriptions()
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        with self._pub_lock:  # a pair still in the estimator publishes before this, or not at all
            pubs, self._pubs = self._pubs, {}
            for pub in pubs.values():
                self.destroy_publisher(pub)
        self._sync = None
        self._estimator = None

    # ------------------------------------------------------------------ QoS events
    def _qos_cb(self, kind: str, topic: str) -> Callable[[Any], None]:
        def callback(event: Any) -> None:
            policy = qos_policy_name_from_kind(event.last_policy_kind)
            self._stats.count("qos_incompatible", max(1, int(event.total_count_change)))
            other = "publisher" if kind == "subscription" else "subscriber"
            resolved = self.resolve_topic_name(topic)
            self._warn("qos_incompatible", f"{kind} on {resolved} is QoS-incompatible with a {other} "
                                           f"(policy {policy}); no messages will flow between them")
        return callback

    def _lost_cb(self, name: str, topic: str) -> Callable[[Any], None]:
        def callback(event: Any) -> None:
            n = max(1, int(event.total_count_change))
            total = self._stats.lost_messages(name, n)
            resolved = self.resolve_topic_name(topic)
            self._warn(f"message_lost/{name}", f"{n} message(s) lost in transport on {resolved} ({total} so far): "
                                               + LOSS_ADVICE)
        return callback

    # ------------------------------------------------------------------ data path
    def _input_cb(self, index: int) -> Callable[[Any], None]:
        name = INPUTS[index]

        def callback(msg: Any) -> None:
            self._stats.input(name)
            self._last_arrival[name] = time.monotonic()
            sync = self._sync
            if sync is None or not self._active:
                self._stats.count("skipped_inactive")  # between deactivate and the subscription's end
                return
            now_ns = self.get_clock().now().nanoseconds
            if sync.note_time(now_ns):
                self._stats.count("sync_resets")
                self._warn("clock_jump", "the clock jumped backwards (looped bag?): synchroniser reset")
            try:
                stamp_ns = valid_stamp_ns(msg.header.stamp)
            except ValueError as exc:
                self._bad("bad_stamp", f"{name} message: {exc}")
                return
            ahead_s = (stamp_ns - now_ns) / 1e9
            limit = float(self._p("max_future_stamp_s"))
            # a clock at 0 is sim time before the first /clock message: nothing to compare with yet
            if limit > 0.0 and now_ns > 0 and ahead_s > limit:
                self._bad("future_stamp", f"{name} message stamped {ahead_s:.3g} s ahead of the node clock "
                                          f"(limit max_future_stamp_s = {limit:g} s); is the sender's clock set?")
                return
            replaced = sync.replaced
            sync.add(index, stamp_ns, msg)
            if sync.replaced != replaced:
                self._bad("duplicate_stamp", f"{name} message with the stamp {stamp_ns} ns of one still waiting "
                                             "for its partners: the earlier one is dropped")
        return callback

    def _on_triple(self, anchor_msg: Any, secondary_msg: Any, pose_msg: Any) -> None:
        """Called by the synchroniser, outside its lock, on the executor thread."""
        self._stats.pair()
        completed_at = time.monotonic()
        try:
            pair = prepare_pair(anchor_msg, secondary_msg, pose_msg, max_tilt_deg=float(self._p("max_tilt_deg")),
                                max_image_pixels=int(self._p("max_image_pixels")),
                                min_image_rows=int(self._p("min_image_rows")),
                                max_translation_m=float(self._p("max_pose_translation_m")))
        except BadInput as exc:
            self._bad(exc.kind, str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - an exception here would end the executor, and the node with it
            self._bad("unexpected", f"{type(exc).__name__}: {exc}")
            return
        if pair.ignored and not self._ignored_logged:
            self._ignored_logged = True
            self.get_logger().info("pose_guess: ignoring " + "; ".join(pair.ignored) + " (planar model; logged once)")
        worker = self._worker
        try:
            replaced = worker is not None and worker.submit(_Job(pair, completed_at))
        except RuntimeError:  # the worker stopped (cleanup from another thread) after it was read above
            worker = None
            replaced = False
        if worker is None:
            self._stats.count("discarded_inactive")
        elif replaced:
            self._warn("dropped", "estimator busy: an older pending pair was dropped (latest-only)")

    def _process(self, job: _Job) -> None:
        """Worker thread: run the estimator and publish the three outputs."""
        estimator = self._estimator
        if estimator is None:  # cleaned up meanwhile
            self._stats.count("discarded_inactive")
            return
        camera_height = float(self._p("camera_height"))
        t0 = time.perf_counter()
        est = estimator.estimate(job.pair.anchor_rgb, job.pair.secondary_rgb, job.pair.guess, camera_height)
        estimator_ms = (time.perf_counter() - t0) * 1000.0
        marker = None
        if self._p("publish_marker"):
            c = [float(v) for v in self._p("marker_color")]
            marker = MarkerStyle(color=(c[0], c[1], c[2], c[3]), width=float(self._p("marker_width")))
        out = build_outputs(self._types, est, job.pair.stamp_ns, job.pair.frame_id, camera_height, marker)
        with self._pub_lock:
            pubs = self._pubs
            if not pubs or not self._active:  # deactivated or cleaned up while the estimator ran
                self._stats.count("discarded_inactive")
                return
            pubs["refined_pose"].publish(out.refined_pose)
            pubs["layout"].publish(out.layout)
            if out.marker is not None:
                pubs["layout_marker"].publish(out.marker)
        layout_empty = len(out.layout.polygon.points) == 0
        if layout_empty:
            self._warn("empty_layout", f"no layout for the pair at {job.pair.stamp_ns} ns: "
                                       f"{getattr(est, 'layout_error', None) or 'unknown reason'}")
        self._stats.output((time.monotonic() - job.completed_at) * 1000.0, estimator_ms, layout_empty)

    def _on_estimator_error(self, job: _Job, exc: BaseException) -> None:
        self._stats.count("estimator_errors")
        self._warn("estimator_error", f"estimator failed on the pair at {job.pair.stamp_ns} ns: "
                                      f"{type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------ diagnostics
    @property
    def stats(self) -> NodeStats:
        return self._stats

    def diagnostic_values(self) -> List[Tuple[str, str]]:
        worker = self._worker
        extra = {
            "device": self._device,
            "model": self._model_name,
            "dropped_busy": worker.dropped if worker is not None else 0,
            "image_transport": self._p("image_transport"),
            "active": self._active,
        }
        if self._sync is not None:
            extra["sync_queue_lengths"] = ",".join(str(n) for n in self._sync.queue_lengths())
            extra["sync_evicted"] = self._sync.evicted
            for name, n in zip(INPUTS, self._sync.evicted_by_input):
                extra[f"sync_evicted/{name}"] = n
        extra["message_lost_supported"] = {None: "unknown", True: "yes", False: "no"}[self.message_lost_supported]
        extra["waiting_for"] = ",".join(self.missing_partners()) or "none"
        return self._stats.snapshot(extra)

    def missing_partners(self, now: Optional[float] = None) -> List[str]:
        """Inputs that sent nothing for ``partner_timeout_s`` while another input did (empty when idle)."""
        if not self._active:
            return []
        now = time.monotonic() if now is None else now
        timeout = float(self._p("partner_timeout_s"))
        last = dict(self._last_arrival)
        if not any(now - t <= timeout for t in last.values()):
            return []  # nothing arrives at all: idle, not a missing partner
        return [name for name in INPUTS
                if now - last.get(name, self._activated_at) > timeout and now - self._activated_at > timeout]

    def _check_partners(self) -> None:
        missing = self.missing_partners()
        was_missing, self._was_missing = self._was_missing, bool(missing)
        if not missing:
            return
        if not was_missing:
            self._stats.count("partner_missing_episodes")
        timeout = float(self._p("partner_timeout_s"))
        now = time.monotonic()
        arriving = [n for n in INPUTS if n not in missing and now - self._last_arrival.get(n, -1e18) <= timeout]
        lost = {n: self._stats.lost[n] for n in missing if self._stats.lost[n]}
        self._warn("partner_missing", f"{', '.join(arriving)} arriving but nothing from {', '.join(missing)} for more "
                                      f"than partner_timeout_s = {timeout:g} s: no pair can be matched. "
                                      + (f"Messages were lost in transport ({lost}): " + LOSS_ADVICE if lost else
                                         "Check the remapping of the topics and that their publishers run"))

    def publish_diagnostics(self) -> None:
        self._check_partners()
        level, message = level_of(self._stats, self._estimator is not None)
        msg = make_diagnostic_array(self._types, self.get_clock().now().nanoseconds,
                                    f"{self.get_name()}: psmnet", self._device, level, message,
                                    self.diagnostic_values())
        with self._pub_lock:  # not on a publisher that a cleanup in another thread is destroying
            pub = self._pubs.get("diagnostics")
            if pub is not None:
                pub.publish(msg)


def run_node(node_cls: Callable[[], Any], program: str, argv: Optional[List[str]] = None) -> int:
    """Start rclpy, spin one lifecycle node of ``node_cls`` until Ctrl-C or SIGTERM, release it; the exit code
    (1 when the node's configuration failed at start-up). The console entry points of both nodes."""
    rclpy.init(args=sys.argv if argv is None else [program, *argv])
    context = rclpy.get_default_context()
    node = None
    code = 0
    try:
        executor = SingleThreadedExecutor()
        node = node_cls()
        if node.configure_error:
            code = 1
        else:
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A Ctrl-C or SIGTERM shuts the context down wherever the node is: finishing its activation
        # transition, or the executor building its next wait set. rclpy then raises a plain RCLError
        # ("context is invalid") instead of ExternalShutdownException; that is the same normal stop.
        # Any error while the context is still valid is a real one.
        if context.ok():
            raise
    finally:
        if node is not None:
            node._release_all()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def main(argv: Optional[List[str]] = None) -> int:
    """Console entry point ``psmnet_node`` (ROS arguments: ``--ros-args -p name:=value -r from:=to``)."""
    return run_node(PsmnetNode, "psmnet_node", argv)


if __name__ == "__main__":
    sys.exit(main())
