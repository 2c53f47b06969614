"""One PNG per replayed pair: both panoramas with the layout drawn on them, and a top-down plot."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import cv2
import numpy as np

from psmnet_core.geometry import pose2d
from psmnet_core.viz import draw_layout_on_pano, plot_topdown, write_png
from psmnet_ros.pair_processing import image_to_rgb

ESTIMATE_RGB = (40, 220, 60)
TRUTH_RGB = (0, 200, 255)
GUESS_RGB = (255, 80, 40)


def _xyyaw(d: Dict[str, float]) -> np.ndarray:
    return np.array([d["x"], d["y"], d["yaw"]], dtype=np.float64)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    scale = max(0.4, img.shape[1] / 1000.0)  # readable at any panorama size
    org = (int(8 * scale), int(26 * scale))
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale, (0, 0, 0), max(2, int(4 * scale)), cv2.LINE_AA)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale, (255, 255, 255), max(1, int(1.5 * scale)),
                cv2.LINE_AA)
    return out


def compose_pair_picture(path: Path, rec: Any, anchor_msg: Any, secondary_msg: Any, camera_height: float,
                         ceiling_height: float, truth: Optional[Dict[str, Any]] = None) -> np.ndarray:
    """Draw ``rec`` (a replay ReplayedPair with an estimate) and write it to ``path`` atomically; returns RGB."""

    est = rec.estimate
    layout = np.asarray(est.layout, dtype=np.float64).reshape(-1, 2)
    pose = np.asarray(est.pose, dtype=np.float64)
    anchor = image_to_rgb(anchor_msg)
    secondary = image_to_rgb(secondary_msg)
    gt_layout = np.asarray(truth["joint_layout"], dtype=np.float64).reshape(-1, 2) if truth else None
    gt_pose = _xyyaw(truth["pose_true"]) if truth else None
    ceiling = float(truth.get("ceiling_height", ceiling_height)) if truth else ceiling_height

    if gt_layout is not None and len(gt_layout) >= 3:
        anchor = draw_layout_on_pano(anchor, gt_layout, camera_height, ceiling, color=TRUTH_RGB, thickness=1)
        secondary = draw_layout_on_pano(secondary, pose2d.apply_inverse(gt_pose, gt_layout), camera_height, ceiling,
                                        color=TRUTH_RGB, thickness=1)
    if len(layout) >= 3:
        anchor = draw_layout_on_pano(anchor, layout, camera_height, ceiling, color=ESTIMATE_RGB, thickness=2)
        # the layout seen from the secondary camera, through the refined pose
        secondary = draw_layout_on_pano(secondary, pose2d.apply_inverse(pose, layout), camera_height, ceiling,
                                        color=ESTIMATE_RGB, thickness=2)
    anchor = _label(anchor, f"anchor  {rec.pair_id}")
    secondary = _label(secondary, "secondary (layout through the refined pose)")

    layers: List[Tuple[str, np.ndarray, Tuple[int, int, int]]] = []
    if gt_layout is not None:
        layers.append(("truth", gt_layout, TRUTH_RGB))
    layers.append(("estimate", layout, ESTIMATE_RGB))  # an empty one is listed as "(none)"
    cameras = [("A", np.zeros(3))]
    if rec.guess is not None:
        cameras.append(("guess", np.asarray(rec.guess, dtype=np.float64)))
    cameras.append(("refined", pose))
    if gt_pose is not None:
        cameras.append(("true", gt_pose))
    top = plot_topdown(None, layers, cameras)

    panos = np.concatenate([anchor, secondary], axis=0)
    h = panos.shape[0]
    scale = h / top.shape[0]
    top = cv2.resize(np.ascontiguousarray(top[..., :3]), (max(1, int(round(top.shape[1] * scale))), h),
                     interpolation=cv2.INTER_AREA)
    picture = np.concatenate([panos, top.astype(np.uint8)], axis=1)
    write_png(path, picture)
    return picture
