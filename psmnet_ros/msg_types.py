"""Message classes by name, from rclpy's generated packages or from a rosbags typestore.

The builders in :mod:`psmnet_ros.pose_conversion` construct messages with keyword arguments
only, which both kinds of class accept, so the node and the bag replay share one code path.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Dict


class MsgTypes:
    """``types["geometry_msgs/msg/Pose"]`` -> the message class."""

    def __init__(self, resolve: Callable[[str], Any]) -> None:
        self._resolve = resolve
        self._cache: Dict[str, Any] = {}

    def __getitem__(self, name: str) -> Any:
        if name not in self._cache:
            self._cache[name] = self._resolve(name)
        return self._cache[name]


def _import_rclpy_type(name: str) -> Any:
    package, kind, cls = name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), cls)


def rclpy_types() -> MsgTypes:
    """Classes of the ROS 2 Python message packages (what rclpy publishes)."""
    return MsgTypes(_import_rclpy_type)


def typestore_types(typestore: Any) -> MsgTypes:
    """Classes of a rosbags typestore (what rosbags serialises into bags)."""
    return MsgTypes(lambda name: typestore.types[name])
