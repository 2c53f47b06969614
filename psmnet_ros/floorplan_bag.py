"""A tour from a rosbag: one panorama image topic and one odometry topic, keyframes by distance and turn.

``psmnet-floorplan BAG --out DIR`` reads its tour through :func:`read_bag_tour` (docs/floorplan.md, "Bag
input"). The bag is read with rosbags, through psmnet-replay's reader helpers; images are converted with the
node's functions. Each panorama gets its odometry pose at its stamp (``incremental.pose_at``), the keyframe rule
(``incremental.KeyframeSelector``) picks the keyframes, and each keyframe's panorama is written into a folder
(a compressed message's own bytes, a raw image as PNG; the tour's image paths point there, so the output can be
run again as a tour JSONL).

A panorama without odometry near its stamp, an undecodable message or an unusable image is skipped with a
message naming the message and the reason (in ``Tour.skipped``); the others make the tour.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from psmnet_core.atomic_io import atomic_write_bytes
from psmnet_core.floorplan.incremental import KeyframeRule, KeyframeSelector, pose_at
from psmnet_core.floorplan.tour import MAX_CAMERA_HEIGHT_M, Tour, TourPano
from psmnet_core.image_decode import DEFAULT_MAX_PIXELS
from psmnet_core.viz import write_png
from psmnet_ros.image_conversion import ImageConversionError
from psmnet_ros.pair_processing import image_to_rgb
from psmnet_ros.pose_conversion import PoseConversionError, pose_msg_to_xyyaw
from psmnet_ros.sync import valid_stamp_ns

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
ODOM_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")


class BagTourError(ValueError):
    """A bag that cannot make a tour (unreadable, no such topic, several candidates, no panorama)."""


@dataclass(frozen=True)
class BagTourOptions:
    image_topic: Optional[str] = None  # None: the bag's one image topic
    odom_topic: Optional[str] = None  # None: the bag's one Odometry or PoseStamped topic
    keyframes: KeyframeRule = field(default_factory=KeyframeRule)
    camera_height: float = 1.6
    odom_max_gap_s: float = 0.1  # a panorama needs an odometry sample this close to its stamp
    max_tilt_deg: float = 5.0
    max_image_pixels: int = DEFAULT_MAX_PIXELS
    min_image_rows: int = 64  # the model's smallest input

    def __post_init__(self) -> None:
        if not 0.0 < self.camera_height <= MAX_CAMERA_HEIGHT_M:
            raise ValueError(f"bag tour: camera_height must be in (0, {MAX_CAMERA_HEIGHT_M:g}] m, "
                             f"got {self.camera_height}")
        if not self.odom_max_gap_s >= 0.0:
            raise ValueError(f"bag tour: odom_max_gap_s must be >= 0, got {self.odom_max_gap_s}")


def odometry_pose(msg: Any, max_tilt_deg: float) -> np.ndarray:
    """(x, y, yaw) of a nav_msgs/Odometry or a geometry_msgs/PoseStamped (told apart by their fields; rclpy and
    rosbags messages alike). Raises PoseConversionError (its ``kind`` names the problem)."""
    pose = msg.pose.pose if hasattr(msg, "child_frame_id") else msg.pose
    return pose_msg_to_xyyaw(pose, max_tilt_deg=max_tilt_deg).xyyaw


def _pick_topic(topics: Dict[str, Any], given: Optional[str], wanted: Sequence[str], what: str, option: str) -> str:
    from psmnet_ros.replay import _describe_topics

    if given:
        if given not in topics:
            raise BagTourError(f"{what} topic {given} not found; {_describe_topics(topics)}")
        if topics[given].msgtype not in wanted:
            raise BagTourError(f"{what} topic {given} has type {topics[given].msgtype}, expected "
                               f"{' or '.join(wanted)}")
        if topics[given].msgcount == 0:
            raise BagTourError(f"{what} topic {given} has no messages")
        return given
    found = sorted(t for t, info in topics.items() if info.msgtype in wanted and info.msgcount > 0)
    if len(found) != 1:
        raise BagTourError(f"{'no' if not found else 'more than one'} {what} topic ({' or '.join(wanted)}) in the bag"
                           f"{': ' + ', '.join(found) if found else ''}; choose one with {option}; "
                           f"{_describe_topics(topics)}")
    return found[0]


def _odometry(reader: Any, conns: List[Any], topic: str, options: BagTourOptions,
              skipped: List[str]) -> Tuple[List[int], List[np.ndarray]]:
    """The odometry samples sorted by stamp (a repeated stamp keeps its last sample)."""
    by_stamp: Dict[int, np.ndarray] = {}
    for n, (conn, _, raw) in enumerate(_messages(reader, conns, topic, skipped), 1):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = valid_stamp_ns(msg.header.stamp)
            by_stamp[stamp] = odometry_pose(msg, options.max_tilt_deg)
        except (ValueError, PoseConversionError) as exc:
            skipped.append(f"{topic} message {n}: {exc}")
        except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds for a message it cannot decode
            skipped.append(f"{topic} message {n}: undecodable: {type(exc).__name__}: {exc}")
    stamps = sorted(by_stamp)
    return stamps, [by_stamp[s] for s in stamps]


def _messages(reader: Any, conns: List[Any], topic: str, skipped: List[str]) -> Any:
    """The topic's messages; a reader error (a damaged chunk) ends them with a message."""
    from psmnet_ros.replay import _Messages

    messages = _Messages(reader, conns)
    yield from messages
    if messages.error:
        skipped.append(f"{topic}: {messages.error}")


def read_bag_tour(bag: Path, image_dir: Path, options: BagTourOptions = BagTourOptions()) -> Tour:
    """The keyframes of a bag as a Tour (guesses = odometry, no truth). Keyframe panoramas are written into
    ``image_dir`` (made when missing), atomically. BagTourError when the bag cannot make a tour."""
    from psmnet_ros.replay import ReplayError, _open_reader, _typestore

    bag, image_dir = Path(bag), Path(image_dir)
    if not bag.exists():
        raise BagTourError(f"bag {bag} does not exist")
    tour = Tour([], str(bag))
    try:
        with _open_reader(bag, _typestore()) as reader:
            topics = reader.topics
            image_topic = _pick_topic(topics, options.image_topic, IMAGE_TYPES, "panorama image", "--image-topic")
            odom_topic = _pick_topic(topics, options.odom_topic, ODOM_TYPES, "odometry", "--odom-topic")
            odom_conns = [c for c in reader.connections if c.topic == odom_topic]
            stamps, poses = _odometry(reader, odom_conns, odom_topic, options, tour.skipped)
            if not stamps:
                raise BagTourError(f"odometry topic {odom_topic} holds no usable message")
            image_conns = [c for c in reader.connections if c.topic == image_topic]
            _keyframes(reader, image_conns, image_topic, odom_topic, stamps, poses, image_dir, options, tour)
    except ReplayError as exc:
        raise BagTourError(str(exc)) from exc
    if not tour.panos:
        raise BagTourError(f"bag {bag}: no keyframe could be made from {image_topic}"
                           + (f" ({len(tour.skipped)} message(s) skipped, the first: {tour.skipped[0]})"
                              if tour.skipped else ""))
    return tour


_MAGIC = ((b"\xff\xd8\xff", ".jpg"), (b"\x89PNG\r\n\x1a\n", ".png"), (b"BM", ".bmp"))


def _write_keyframe(stem: Path, msg: Any, rgb: np.ndarray) -> Path:
    """A keyframe's panorama as a file, atomically: a compressed message's own bytes (they decoded to ``rgb``; no
    second compression, and far faster than a PNG of the pixels), a raw image as PNG."""
    if not hasattr(msg, "encoding"):
        data = bytes(memoryview(np.ascontiguousarray(np.asarray(msg.data, np.uint8))))
        for magic, suffix in _MAGIC:
            if data.startswith(magic):
                path = stem.with_suffix(suffix)
                atomic_write_bytes(path, data)
                return path
    path = stem.with_suffix(".png")
    write_png(path, rgb)
    return path


def _keyframes(reader: Any, conns: List[Any], topic: str, odom_topic: str, stamps: List[int],
               poses: List[np.ndarray], image_dir: Path, options: BagTourOptions, tour: Tour) -> None:
    selector = KeyframeSelector(options.keyframes)
    gap = int(round(options.odom_max_gap_s * 1e9))
    shape: Optional[Tuple[int, ...]] = None
    for n, (conn, _, raw) in enumerate(_messages(reader, conns, topic, tour.skipped), 1):
        where = f"{topic} message {n}"
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # noqa: BLE001 - one bad message costs that message
            tour.skipped.append(f"{where}: undecodable: {type(exc).__name__}: {exc}")
            continue
        try:
            stamp = valid_stamp_ns(msg.header.stamp)
        except ValueError as exc:
            tour.skipped.append(f"{where}: {exc}")
            continue
        pose = pose_at(stamps, poses, stamp, gap)
        if pose is None:
            tour.skipped.append(f"{where} at {stamp} ns: no odometry on {odom_topic} within {options.odom_max_gap_s:g} s "
                                f"of its stamp (odometry covers {stamps[0]} .. {stamps[-1]} ns)")
            continue
        if not selector.offer(pose):
            continue
        try:
            rgb = image_to_rgb(msg, max_pixels=options.max_image_pixels)
        except ImageConversionError as exc:
            tour.skipped.append(f"{where} at {stamp} ns: {exc}")
            continue
        h, w = rgb.shape[:2]
        reason = None
        if w != 2 * h:
            reason = f"the panorama is {w}x{h}: equirectangular input needs width = 2 x height"
        elif h < options.min_image_rows:
            reason = f"the panorama is {w}x{h}: at least {options.min_image_rows} rows are needed"
        elif shape is not None and rgb.shape != shape:
            reason = f"the panorama is {w}x{h} but the keyframes before it are {shape[1]}x{shape[0]}"
        if reason:
            tour.skipped.append(f"{where} at {stamp} ns: {reason}")
            continue
        shape = rgb.shape
        k = selector.keyframes
        pano_id = f"keyframe_{k:04d}_{stamp}"
        image_dir.mkdir(parents=True, exist_ok=True)
        path = _write_keyframe(image_dir / pano_id, msg, rgb)
        selector.accept()
        tour.panos.append(TourPano(pano_id, path, pose, float(options.camera_height)))


__all__: Sequence[str] = ("BagTourError", "BagTourOptions", "odometry_pose", "read_bag_tour")
