"""What every pair source produces: a :class:`PairRecord` (numpy, camera-height units) and the tensor item.

All datasets (synthetic on the fly, synthetic sets on disk, ZInD tours, Zillow pair
files) build a ``PairRecord``; augmentations act on records; :func:`record_to_item`
turns a record into the dict of tensors the training loop and the evaluation read.

Units: every length in a record is in the anchor's camera-height units (floor at
z = -1), as the model works; ``camera_height`` gives metres per unit (NaN when the
source has no metric scale). ``ceiling_height`` is floor to ceiling, in units.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Dict, List, Optional, Sequence

import cv2
import numpy as np
import shapely
import torch
from shapely.geometry import Polygon

from ..geometry import equirect
from ..geometry.topdown import TopDownGrid
# the polygon helpers live in geometry.polygons; these names stay importable from here
from ..geometry.polygons import as_polygon_array, ccw, polygon_union, signed_area  # noqa: F401

# metadata keys kept out of default tensor stacking (lists in the collated batch)
META_KEYS = (
    "id",
    "joint_layout",
    "layout_anchor",
    "layout_secondary",
    "camera_height",
    "ceiling_height",
    "overlap",
    "covisibility",
)
TENSOR_KEYS = (
    "anchor",
    "secondary",
    "pose_guess",
    "pose_true",
    "equi_mask_anchor",
    "equi_mask_secondary",
    "topdown_mask",
    "topdown_mask_anchor",
)


@dataclass
class PairRecord:
    """One (anchor A, secondary B) pair in camera-height units; images uint8 RGB (H, W, 3), W = 2H."""

    id: str
    anchor_rgb: np.ndarray
    secondary_rgb: np.ndarray
    pose: np.ndarray  # (3,) true pose of B in A (x, y units; yaw rad)
    layout_anchor: np.ndarray  # (N, 2) A's visible layout, A frame, CCW
    layout_secondary: np.ndarray  # (M, 2) B's visible layout, B frame, CCW
    joint_layout: np.ndarray  # (K, 2) union, A frame, CCW
    camera_height: float = float("nan")  # metres per unit
    ceiling_height: float = float("nan")  # floor to ceiling, units
    overlap: float = float("nan")
    covisibility: float = float("nan")
    pose_guess: Optional[np.ndarray] = None  # (3,) when the source or the augmentation sets one
    extra: Dict[str, Any] = field(default_factory=dict)

    def copy(self) -> "PairRecord":
        return replace(
            self,
            anchor_rgb=self.anchor_rgb.copy(),
            secondary_rgb=self.secondary_rgb.copy(),
            pose=np.array(self.pose, dtype=np.float64),
            layout_anchor=np.array(self.layout_anchor, dtype=np.float64),
            layout_secondary=np.array(self.layout_secondary, dtype=np.float64),
            joint_layout=np.array(self.joint_layout, dtype=np.float64),
            pose_guess=None if self.pose_guess is None else np.array(self.pose_guess, dtype=np.float64),
            extra=dict(self.extra),
        )


def equirect_floor_mask(polygon: np.ndarray, height: int, camera_height: float = 1.0) -> np.ndarray:
    """Boolean (H, 2H) equirect mask of the pixels whose floor point lies inside ``polygon`` (same frame).

    A per-pixel test of the floor point, so the seam and a camera inside the
    polygon need no special case: the floor region of every column is what lies
    below its boundary. Pixels at or above the horizon are never floor.
    """
    width = 2 * height
    poly = as_polygon_array(polygon)
    mask = np.zeros((height, width), bool)
    if len(poly) < 3:
        return mask
    rows = np.arange(height // 2, height)  # only rows below the horizon can see the floor
    ii, jj = np.meshgrid(np.arange(width, dtype=np.float64), rows.astype(np.float64))
    _, eps = equirect.pixel_to_angles(ii, jj, width, height)
    pts = equirect.pixel_to_floor(ii, jj, width, height, camera_height)
    below = eps < 0
    inside = np.zeros_like(below)
    geom = Polygon(poly).buffer(0)
    if geom.is_empty:
        return mask
    inside[below] = shapely.contains_xy(geom, pts[below][:, 0], pts[below][:, 1])
    mask[rows] = inside
    return mask


def resize_equirect(image: np.ndarray, height: int) -> np.ndarray:
    """Resize an equirect image to (height, 2 height); area filter when shrinking."""
    h, w = image.shape[:2]
    equirect.check_equirect_shape(w, h)
    if h == height:
        return image
    interp = cv2.INTER_AREA if height < h else cv2.INTER_LINEAR
    return cv2.resize(image, (2 * height, height), interpolation=interp)


def record_to_item(record: PairRecord, grid: TopDownGrid, height: int) -> Dict[str, Any]:
    """The training/evaluation item of a record: tensors plus metadata (see :data:`META_KEYS`)."""
    a = resize_equirect(record.anchor_rgb, height)
    b = resize_equirect(record.secondary_rgb, height)
    guess = record.pose if record.pose_guess is None else record.pose_guess
    item: Dict[str, Any] = {
        "anchor": torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1))).float().div_(255.0),
        "secondary": torch.from_numpy(np.ascontiguousarray(b.transpose(2, 0, 1))).float().div_(255.0),
        "pose_guess": torch.as_tensor(np.asarray(guess, dtype=np.float32)),
        "pose_true": torch.as_tensor(np.asarray(record.pose, dtype=np.float32)),
        "equi_mask_anchor": torch.from_numpy(equirect_floor_mask(record.layout_anchor, height)[None].astype(np.float32)),
        "equi_mask_secondary": torch.from_numpy(
            equirect_floor_mask(record.layout_secondary, height)[None].astype(np.float32)
        ),
        "topdown_mask": torch.from_numpy(grid.rasterize(record.joint_layout)[None].astype(np.float32)),
        # the single-view target: the anchor's own visible layout
        "topdown_mask_anchor": torch.from_numpy(grid.rasterize(record.layout_anchor)[None].astype(np.float32)),
        "id": record.id,
        "joint_layout": np.asarray(record.joint_layout, dtype=np.float64),
        "layout_anchor": np.asarray(record.layout_anchor, dtype=np.float64),
        "layout_secondary": np.asarray(record.layout_secondary, dtype=np.float64),
        "camera_height": float(record.camera_height),
        "ceiling_height": float(record.ceiling_height),
        "overlap": float(record.overlap),
        "covisibility": float(record.covisibility),
    }
    return item


def collate_pairs(items: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """Stack the tensors; metadata (polygons, ids, scalars) become lists, as polygons differ in length."""
    if not items:
        raise ValueError("cannot collate an empty batch")
    out: Dict[str, Any] = {}
    for key in items[0]:
        values = [it[key] for it in items]
        if key in TENSOR_KEYS and isinstance(values[0], torch.Tensor):
            out[key] = torch.stack(values, 0)
        else:
            out[key] = values
    return out


def overlap_group(overlap: float) -> str:
    """The paper's spatial-overlap strata: high (> 0.9), medium (0.5 - 0.9), low (< 0.5)."""
    if not math.isfinite(overlap):
        return "unknown"
    if overlap > 0.9:
        return "high"
    if overlap >= 0.5:
        return "medium"
    return "low"


def batch_to_device(batch: Dict[str, Any], device: torch.device | str) -> Dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def list_polygons(values: List[np.ndarray]) -> List[np.ndarray]:
    return [as_polygon_array(v) for v in values]
