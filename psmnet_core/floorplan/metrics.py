"""How good a tour's poses and floor plan are against the truth.

Absolute trajectory error: the estimated trajectory is moved rigidly so that its first pose lands on
the true first pose (the graph fixes the first pose, so this is the comparison the graph allows), then
per panorama the translation error (metres) and the rotation error (degrees) of ``pose2d.pose_error``.
Floor-plan IoU: the union of all predicted rooms against the union of all true rooms; per-room IoU:
each true room against the predicted room that overlaps it best (0 when none does).
"""
from __future__ import annotations

from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union

from ..geometry import pose2d


def first_pose_alignment(estimated: np.ndarray, true: np.ndarray) -> np.ndarray:
    """The rigid transform (x, y, yaw) that maps the estimated map frame onto the true one at the first pose."""
    est0, true0 = np.asarray(estimated[0], np.float64), np.asarray(true[0], np.float64)
    return pose2d.compose(true0, pose2d.invert(est0))


def trajectory_error(estimated: np.ndarray, true: np.ndarray) -> Dict[str, float]:
    """ATE after aligning on the first pose: RMSE, mean and max of translation (m) and rotation (deg)."""
    est = np.asarray(estimated, np.float64).reshape(-1, 3)
    true = np.asarray(true, np.float64).reshape(-1, 3)
    if est.shape != true.shape or not len(est):
        raise ValueError(f"trajectory_error: shapes differ or are empty ({est.shape} vs {true.shape})")
    align = first_pose_alignment(est, true)
    aligned = pose2d.compose(np.broadcast_to(align, est.shape), est)
    trans, rot = pose2d.pose_error(aligned, true)
    return {
        "translation_rmse_m": float(np.sqrt(np.mean(trans ** 2))),
        "translation_mean_m": float(np.mean(trans)),
        "translation_max_m": float(np.max(trans)),
        "rotation_rmse_deg": float(np.sqrt(np.mean(rot ** 2))),
        "rotation_mean_deg": float(np.mean(rot)),
        "rotation_max_deg": float(np.max(rot)),
    }


def _shape(poly: np.ndarray) -> Optional[Polygon]:
    p = np.asarray(poly, np.float64).reshape(-1, 2)
    if len(p) < 3:
        return None
    g = Polygon(p).buffer(0)
    return None if g.is_empty else g


def _iou(a, b) -> float:
    if a is None or b is None:
        return 0.0
    u = a.union(b).area
    return float(a.intersection(b).area / u) if u > 0 else 0.0


def floorplan_iou(predicted: Sequence[np.ndarray], true: Sequence[np.ndarray]) -> float:
    """IoU of the union of the predicted rooms with the union of the true rooms (all rooms together)."""
    p = [s for s in (_shape(q) for q in predicted) if s is not None]
    t = [s for s in (_shape(q) for q in true) if s is not None]
    if not t:
        raise ValueError("floorplan_iou: no true room")
    if not p:
        return 0.0
    return _iou(unary_union(p), unary_union(t))


def per_room_iou(predicted: Sequence[np.ndarray], true_rooms: Mapping[str, np.ndarray]) -> Dict[str, Dict]:
    """For each true room: the best IoU with one predicted room and that room's index (None when none overlaps)."""
    p = [_shape(q) for q in predicted]
    out: Dict[str, Dict] = {}
    for name, poly in true_rooms.items():
        t = _shape(poly)
        scores: List[float] = [_iou(s, t) for s in p]
        best = int(np.argmax(scores)) if scores and max(scores) > 0 else None
        out[name] = {"iou": scores[best] if best is not None else 0.0, "room": best}
    return out


def align_polygons(polys: Sequence[np.ndarray], alignment: np.ndarray) -> List[np.ndarray]:
    """Polygons of the estimated map frame moved by :func:`first_pose_alignment`'s transform."""
    return [pose2d.apply(np.asarray(alignment, np.float64), np.asarray(q, np.float64).reshape(-1, 2)) for q in polys]
