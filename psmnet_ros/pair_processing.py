"""From three synchronised messages to a checked estimator input, and from an estimate to output messages.

Shared by the node and the bag replay so both convert and check messages the same way.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List, Optional, Tuple

import numpy as np

from psmnet_core.estimate import PairEstimate
from psmnet_core.image_decode import DEFAULT_MAX_PIXELS
from psmnet_ros.image_conversion import (ImageConversionError, check_pair_shapes, compressed_msg_to_rgb,
                                         image_msg_to_rgb)
from psmnet_ros.msg_types import MsgTypes
from psmnet_ros.pose_conversion import (PoseConversionError, make_layout_marker, make_polygon_stamped,
                                        make_pose_with_covariance, pose_msg_to_xyyaw)
from psmnet_ros.sync import stamp_to_ns


class BadInput(ValueError):
    """A synchronised triple that cannot be processed; ``kind`` keys the bad-input counters."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass
class PairInput:
    anchor_rgb: np.ndarray
    secondary_rgb: np.ndarray
    guess: np.ndarray  # (3,) x, y metres, yaw radians
    stamp_ns: int  # the anchor's header stamp: every output carries it
    frame_id: str  # the anchor's pano frame: every output is expressed in it
    ignored: List[str] = field(default_factory=list)


@dataclass
class MarkerStyle:
    color: Tuple[float, float, float, float] = (0.1, 0.9, 0.2, 1.0)
    width: float = 0.03


def image_to_rgb(msg: Any, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Image or CompressedImage (told apart by their fields) -> (H, W, 3) uint8 RGB.

    Images of more than ``max_pixels`` are refused from their header, before anything is decoded."""
    if hasattr(msg, "encoding"):
        return image_msg_to_rgb(msg, max_pixels=max_pixels)
    return compressed_msg_to_rgb(msg, max_pixels=max_pixels)


def prepare_pair(anchor_msg: Any, secondary_msg: Any, pose_msg: Any, max_tilt_deg: float = 5.0,
                 max_image_pixels: int = DEFAULT_MAX_PIXELS, min_image_rows: int = 1,
                 max_translation_m: Optional[float] = None) -> PairInput:
    """Decode and check one synchronised (anchor image, secondary image, PoseStamped guess) triple.

    Raises :class:`BadInput` naming what is wrong (its ``kind`` for the counters): images above
    ``max_image_pixels`` or below ``min_image_rows``, guesses farther than ``max_translation_m``
    (None: no limit here) and everything the conversions refuse.
    """
    frame = str(anchor_msg.header.frame_id)
    pose_frame = str(pose_msg.header.frame_id)
    if pose_frame != frame:
        raise BadInput("frame_mismatch", f"pose_guess is in frame {pose_frame!r} but the anchor image is in "
                                         f"{frame!r}; the guess must be expressed in the anchor's pano frame")
    try:
        planar = pose_msg_to_xyyaw(pose_msg.pose, max_tilt_deg=max_tilt_deg, max_translation_m=max_translation_m)
    except PoseConversionError as exc:
        raise BadInput(exc.kind, f"pose_guess: {exc}") from exc
    images = []
    for which, msg in (("anchor", anchor_msg), ("secondary", secondary_msg)):
        try:
            images.append(image_to_rgb(msg, max_pixels=max_image_pixels))
        except ImageConversionError as exc:
            raise BadInput(exc.kind, f"{which} image: {exc}") from exc
        if images[-1].shape[0] < min_image_rows:
            h, w = images[-1].shape[:2]
            raise BadInput("too_small", f"{which} image is {w}x{h}: panoramas need at least {min_image_rows} rows")
    try:
        check_pair_shapes(images[0], images[1])
    except ImageConversionError as exc:
        raise BadInput(exc.kind, str(exc)) from exc
    return PairInput(anchor_rgb=images[0], secondary_rgb=images[1], guess=planar.xyyaw,
                     stamp_ns=stamp_to_ns(anchor_msg.header.stamp), frame_id=frame, ignored=planar.ignored)


def check_estimate(est: PairEstimate) -> None:
    """The estimator's result must be finite before it is published."""
    pose = np.asarray(est.pose, dtype=np.float64).reshape(-1)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"estimator returned an invalid pose {pose!r}")
    cov = np.asarray(est.covariance, dtype=np.float64)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        raise ValueError(f"estimator returned an invalid covariance of shape {cov.shape}")


@dataclass
class OutputMessages:
    refined_pose: Any
    layout: Any
    marker: Optional[Any]


def build_outputs(types: MsgTypes, est: PairEstimate, stamp_ns: int, frame_id: str, camera_height: float,
                  marker: Optional[MarkerStyle] = MarkerStyle()) -> OutputMessages:
    """The refined pose, layout polygon and (optionally) the layout marker of one estimate."""
    check_estimate(est)
    layout = np.asarray(est.layout, dtype=np.float64).reshape(-1, 2)
    return OutputMessages(
        refined_pose=make_pose_with_covariance(types, stamp_ns, frame_id, est.pose, est.covariance),
        layout=make_polygon_stamped(types, stamp_ns, frame_id, layout, camera_height),
        marker=None if marker is None else make_layout_marker(types, stamp_ns, frame_id, layout, camera_height,
                                                              color=marker.color, width=marker.width),
    )
