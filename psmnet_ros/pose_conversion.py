"""PoseStamped <-> (x, y, yaw), covariance, PolygonStamped and Marker builders (CONVENTIONS 3-4).

Builders take a :class:`psmnet_ros.msg_types.MsgTypes` so the same code fills rclpy messages
in the node and rosbags messages in the bag replay.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np

from psmnet_core.geometry import pose2d
from psmnet_ros.msg_types import MsgTypes
from psmnet_ros.sync import NS_PER_S

# Variance given to z, roll and pitch in the 6x6 pose covariance: the estimate is planar, so
# these axes are unknown. 1e6 (m^2 / rad^2) is the usual "ignore this axis" value.
UNUSED_AXIS_VARIANCE = 1.0e6


class PoseConversionError(ValueError):
    """A pose guess that cannot be used; ``kind`` is a short counter key."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass
class PlanarPose:
    """A pose guess reduced to the plane, plus what was ignored on the way."""

    xyyaw: np.ndarray
    ignored: List[str] = field(default_factory=list)  # e.g. ["z=0.1 m"], for a once-only log line


def pose_msg_to_xyyaw(pose: Any, max_tilt_deg: float = 5.0, ignore_tol: float = 1e-6,
                      max_translation_m: Optional[float] = None) -> PlanarPose:
    """``geometry_msgs/Pose`` (of a PoseStamped) -> planar (x, y, yaw).

    z, roll and pitch are ignored (reported in ``ignored`` when not zero); a tilt above
    ``max_tilt_deg`` means the pose is not planar and is refused, as are NaN / inf values,
    quaternions without a rotation (a non-normalised one is normalised) and, when
    ``max_translation_m`` is given, guesses farther than that from the anchor.
    """
    p, q = pose.position, pose.orientation
    values = [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
    if not all(math.isfinite(float(v)) for v in values):
        raise PoseConversionError("nan_pose", f"pose has non-finite values: position ({p.x}, {p.y}, {p.z}), "
                                              f"orientation ({q.x}, {q.y}, {q.z}, {q.w})")
    if max_translation_m is not None:
        dist = math.hypot(float(p.x), float(p.y))
        if not dist <= max_translation_m:  # hypot overflows to inf for 1e300: refused too
            raise PoseConversionError(
                "pose_out_of_range",
                f"pose guess (x, y) = ({float(p.x):.6g}, {float(p.y):.6g}) m is {dist:.6g} m from the anchor, beyond "
                f"max_pose_translation_m = {max_translation_m:g} m (a wrong unit?)")
    try:
        yaw, roll, pitch = pose2d.quaternion_to_yaw_roll_pitch(float(q.x), float(q.y), float(q.z), float(q.w))
    except ValueError as exc:
        raise PoseConversionError("bad_quaternion", str(exc)) from exc
    tilt = math.degrees(max(abs(roll), abs(pitch)))
    if tilt > max_tilt_deg:
        raise PoseConversionError(
            "non_planar_pose",
            f"pose is tilted by {tilt:.1f} deg (roll {math.degrees(roll):.1f}, pitch {math.degrees(pitch):.1f}); "
            f"panoramas must be upright (at most {max_tilt_deg:g} deg)",
        )
    ignored = []
    if abs(float(p.z)) > ignore_tol:
        ignored.append(f"z={float(p.z):.3g} m")
    if abs(roll) > ignore_tol or abs(pitch) > ignore_tol:
        ignored.append(f"roll={math.degrees(roll):.2f} deg, pitch={math.degrees(pitch):.2f} deg")
    xyyaw = np.array([float(p.x), float(p.y), float(pose2d.wrap_angle(yaw))], dtype=np.float64)
    return PlanarPose(xyyaw=xyyaw, ignored=ignored)


def covariance_6x6(cov3: np.ndarray, unused_variance: float = UNUSED_AXIS_VARIANCE) -> np.ndarray:
    """(3, 3) over (x, y, yaw) -> (36,) row-major over (x, y, z, rot x, rot y, rot z)."""
    cov3 = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    out = np.zeros((6, 6), dtype=np.float64)
    idx = [0, 1, 5]
    out[np.ix_(idx, idx)] = cov3
    for i in (2, 3, 4):
        out[i, i] = unused_variance
    return out.reshape(36)


def covariance_3x3(cov36: Sequence[float]) -> np.ndarray:
    """Inverse of :func:`covariance_6x6`: the (x, y, yaw) block."""
    full = np.asarray(cov36, dtype=np.float64).reshape(6, 6)
    idx = [0, 1, 5]
    return full[np.ix_(idx, idx)].copy()


def make_time(types: MsgTypes, stamp_ns: int) -> Any:
    return types["builtin_interfaces/msg/Time"](sec=int(stamp_ns // NS_PER_S), nanosec=int(stamp_ns % NS_PER_S))


def make_header(types: MsgTypes, stamp_ns: int, frame_id: str) -> Any:
    return types["std_msgs/msg/Header"](stamp=make_time(types, stamp_ns), frame_id=str(frame_id))


def make_pose(types: MsgTypes, xyyaw: Sequence[float], z: float = 0.0) -> Any:
    qx, qy, qz, qw = pose2d.yaw_to_quaternion(float(xyyaw[2]))
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(xyyaw[0]), y=float(xyyaw[1]), z=float(z)),
        orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )


def make_pose_stamped(types: MsgTypes, stamp_ns: int, frame_id: str, xyyaw: Sequence[float]) -> Any:
    return types["geometry_msgs/msg/PoseStamped"](header=make_header(types, stamp_ns, frame_id),
                                                   pose=make_pose(types, xyyaw))


def make_pose_with_covariance(types: MsgTypes, stamp_ns: int, frame_id: str, xyyaw: Sequence[float],
                              cov3: np.ndarray) -> Any:
    """``PoseWithCovarianceStamped`` of a planar pose; z, roll, pitch get :data:`UNUSED_AXIS_VARIANCE`."""
    pwc = types["geometry_msgs/msg/PoseWithCovariance"](pose=make_pose(types, xyyaw),
                                                         covariance=covariance_6x6(cov3))
    return types["geometry_msgs/msg/PoseWithCovarianceStamped"](header=make_header(types, stamp_ns, frame_id),
                                                                 pose=pwc)


def make_polygon_stamped(types: MsgTypes, stamp_ns: int, frame_id: str, polygon: np.ndarray,
                         camera_height: float) -> Any:
    """Layout polygon (N, 2) metres on the floor plane z = -camera_height (closing edge implicit)."""
    pts = [types["geometry_msgs/msg/Point32"](x=float(x), y=float(y), z=float(-camera_height))
           for x, y in np.asarray(polygon, dtype=np.float64).reshape(-1, 2)]
    return types["geometry_msgs/msg/PolygonStamped"](header=make_header(types, stamp_ns, frame_id),
                                                      polygon=types["geometry_msgs/msg/Polygon"](points=pts))


def polygon_msg_to_array(msg: Any) -> np.ndarray:
    """``PolygonStamped`` -> (N, 2) float array of the x, y of its points."""
    return np.array([[p.x, p.y] for p in msg.polygon.points], dtype=np.float64).reshape(-1, 2)


def make_layout_marker(types: MsgTypes, stamp_ns: int, frame_id: str, polygon: np.ndarray, camera_height: float,
                       color: Tuple[float, float, float, float] = (0.1, 0.9, 0.2, 1.0), width: float = 0.03,
                       ns: str = "psmnet_layout", marker_id: int = 0) -> Any:
    """A closed LINE_STRIP marker of the layout (first point repeated) for RViz and Foxglove.

    An empty polygon gives a DELETE action, so a stale outline disappears.
    """
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    Point = types["geometry_msgs/msg/Point"]
    points = [Point(x=float(x), y=float(y), z=float(-camera_height)) for x, y in poly]
    if points:
        points.append(Point(x=points[0].x, y=points[0].y, z=points[0].z))
    Marker = types["visualization_msgs/msg/Marker"]
    line_strip = 4  # visualization_msgs/Marker LINE_STRIP
    action = 0 if points else 2  # ADD, or DELETE when there is no layout
    r, g, b, a = (float(c) for c in color)
    return Marker(
        header=make_header(types, stamp_ns, frame_id),
        ns=ns,
        id=int(marker_id),
        type=line_strip,
        action=action,
        pose=make_pose(types, (0.0, 0.0, 0.0)),
        scale=types["geometry_msgs/msg/Vector3"](x=float(width), y=0.0, z=0.0),
        color=types["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a),
        lifetime=types["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
        frame_locked=False,
        points=points,
        colors=[],
        texture_resource="",
        texture=types["sensor_msgs/msg/CompressedImage"](header=make_header(types, 0, ""), format="",
                                                          data=np.zeros(0, np.uint8)),
        uv_coordinates=[],
        text="",
        mesh_resource="",
        mesh_file=types["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False,
    )
