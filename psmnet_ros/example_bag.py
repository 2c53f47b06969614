"""Writing panorama-pair bags (the example bag, test bags) with rosbags, plus their ground-truth sidecar.

Topics written (all stamps of pair i near ``start + i * period``):
  /anchor/image[/compressed], /secondary/image[/compressed]   sensor_msgs/(Compressed)Image
  /pose_guess                                                geometry_msgs/PoseStamped (in the anchor frame)
  /ground_truth/pose, /ground_truth/layout                   PoseStamped, PolygonStamped (when truth is given)
and ``ground_truth.json`` in the bag folder (``pairs``: stamp_ns, pose_true, pose_guess, joint_layout, ...).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from psmnet_ros.image_conversion import rgb_to_compressed_fields, rgb_to_image_fields
from psmnet_ros.msg_types import typestore_types
from psmnet_ros.pose_conversion import make_header, make_polygon_stamped, make_pose_stamped
from psmnet_ros.sync import NS_PER_S

ANCHOR_FRAME = "anchor_pano"
SECONDARY_FRAME = "secondary_pano"
GROUND_TRUTH_FORMAT = "psmnet-pair-bag-ground-truth/1"


@dataclass
class BagPair:
    """One pair to write: images, the guess to publish and (optionally) its truth, all in metres."""

    anchor_rgb: np.ndarray
    secondary_rgb: np.ndarray
    guess: np.ndarray
    camera_height: float = 1.6
    truth: Optional[Dict[str, Any]] = None  # pose_true {x,y,yaw}, joint_layout [[x,y]], ceiling_height, ...
    anchor_msg: Any = None  # replaces the generated anchor message (bad-input test bags)
    pose_msg: Any = None  # replaces the generated pose guess message


@dataclass
class BagLayout:
    compressed: bool = True
    jpeg_quality: int = 90
    storage: str = "mcap"
    start_s: float = 1_700_000_000.0
    period_s: float = 1.0
    secondary_offset_s: float = 0.004  # stamps of one pair differ a little, as from separate drivers
    pose_offset_s: float = 0.002
    extra: Dict[str, Any] = field(default_factory=dict)  # merged into ground_truth.json


def _xyyaw_dict(p: Sequence[float]) -> Dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "yaw": float(p[2])}


def paper_style_guess(true_pose: Sequence[float], rng: np.random.Generator, max_trans_m: float = 1.0,
                      max_rot_deg: float = 40.0) -> np.ndarray:
    """True pose + the paper's evaluation noise (|t| ~ U(0, max) in a random direction, dyaw ~ U(-max, max))."""
    from psmnet_core.datasets.augment import sample_pose_noise
    from psmnet_core.geometry import pose2d

    noise = sample_pose_noise(rng, max_trans_m, math.radians(max_rot_deg))
    return np.asarray(pose2d.add_delta(np.asarray(true_pose, dtype=np.float64), noise), dtype=np.float64)


def image_message(types: Any, rgb: np.ndarray, stamp_ns: int, frame: str, layout: BagLayout) -> Any:
    header = make_header(types, stamp_ns, frame)
    if layout.compressed:
        return types["sensor_msgs/msg/CompressedImage"](header=header,
                                                        **rgb_to_compressed_fields(rgb, "jpeg", layout.jpeg_quality))
    return types["sensor_msgs/msg/Image"](header=header, **rgb_to_image_fields(rgb, "rgb8"))


def write_pair_bag(out: Path, pairs: List[BagPair], layout: BagLayout = BagLayout()) -> Path:
    """Write ``pairs`` to a new bag folder ``out`` (atomically: built beside it, then renamed)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; bags are never overwritten")
    ts = get_typestore(Stores.ROS2_JAZZY)
    types = typestore_types(ts)
    storage = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[layout.storage]
    suffix = "/compressed" if layout.compressed else ""
    image_type = "sensor_msgs/msg/CompressedImage" if layout.compressed else "sensor_msgs/msg/Image"
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    truth_lines: List[Dict[str, Any]] = []
    try:
        partial = staging / out.name
        with Writer(partial, version=9, storage_plugin=storage) as writer:
            conns = {
                "anchor": writer.add_connection("/anchor/image" + suffix, image_type, typestore=ts),
                "secondary": writer.add_connection("/secondary/image" + suffix, image_type, typestore=ts),
                "pose": writer.add_connection("/pose_guess", "geometry_msgs/msg/PoseStamped", typestore=ts),
            }
            if any(p.truth for p in pairs):
                conns["gt_pose"] = writer.add_connection("/ground_truth/pose", "geometry_msgs/msg/PoseStamped",
                                                         typestore=ts)
                conns["gt_layout"] = writer.add_connection("/ground_truth/layout", "geometry_msgs/msg/PolygonStamped",
                                                           typestore=ts)
            for i, pair in enumerate(pairs):
                stamp = int(round((layout.start_s + i * layout.period_s) * NS_PER_S))
                s_stamp = stamp + int(round(layout.secondary_offset_s * NS_PER_S))
                p_stamp = stamp + int(round(layout.pose_offset_s * NS_PER_S))
                anchor = pair.anchor_msg or image_message(types, pair.anchor_rgb, stamp, ANCHOR_FRAME, layout)
                secondary = image_message(types, pair.secondary_rgb, s_stamp, SECONDARY_FRAME, layout)
                pose = pair.pose_msg or make_pose_stamped(types, p_stamp, ANCHOR_FRAME, pair.guess)
                log = stamp + 10_000_000  # recorded a little after capture
                msgs = [(conns["anchor"], log, anchor), (conns["pose"], log + 1, pose),
                        (conns["secondary"], log + 2, secondary)]
                if pair.truth:
                    t = pair.truth
                    msgs.append((conns["gt_pose"], log + 3,
                                 make_pose_stamped(types, stamp, ANCHOR_FRAME,
                                                   [t["pose_true"][k] for k in ("x", "y", "yaw")])))
                    msgs.append((conns["gt_layout"], log + 4,
                                 make_polygon_stamped(types, stamp, ANCHOR_FRAME, np.asarray(t["joint_layout"]),
                                                      pair.camera_height)))
                for conn, logtime, msg in msgs:
                    writer.write(conn, logtime, ts.serialize_cdr(msg, conn.msgtype))
                line = {"index": i, "stamp_ns": stamp, "pose_guess": _xyyaw_dict(pair.guess),
                        "camera_height": float(pair.camera_height)}
                line.update(pair.truth or {})
                truth_lines.append(line)
        if any(p.truth for p in pairs):
            doc = {"format": GROUND_TRUTH_FORMAT, "anchor_frame": ANCHOR_FRAME, "units": "metres, radians",
                   "camera_height": float(pairs[0].camera_height), **layout.extra, "pairs": truth_lines}
            with open(partial / "ground_truth.json", "w") as f:
                json.dump(doc, f, indent=1)
        os.replace(partial, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out


def convert_bag(src: Path, dst: Path, storage: str = "sqlite3") -> Path:
    """Copy every topic of ``src`` into a new bag ``dst`` with another storage plugin (and the sidecar)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    with AnyReader([Path(src)], default_typestore=ts) as reader, \
            Writer(Path(dst), version=9, storage_plugin=plugin) as writer:
        conns = {}
        for conn in reader.connections:
            if conn.topic not in conns:
                conns[conn.topic] = writer.add_connection(conn.topic, conn.msgtype, typestore=ts)
        for conn, timestamp, raw in reader.messages():
            writer.write(conns[conn.topic], timestamp, raw)
    sidecar = Path(src) / "ground_truth.json"
    if sidecar.is_file():
        shutil.copyfile(sidecar, Path(dst) / "ground_truth.json")
    return Path(dst)
