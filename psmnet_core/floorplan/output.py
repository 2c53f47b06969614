"""What psmnet-floorplan writes: poses JSONL, GeoJSON rooms, a summary JSON and a picture, all atomically.

GeoJSON (RFC 7946 structure, but in the map frame in metres, not longitude / latitude): a
FeatureCollection with one Polygon Feature per room, its ring closed and counter-clockwise, properties
``room`` (index), ``panoramas`` (ids), ``area_m2`` and ``layouts`` (how many pair layouts made it).
"""
from __future__ import annotations

import json
import math
import os
from typing import Any, Dict, Optional, Sequence

import cv2
import numpy as np

from .. import cli_io
from ..atomic_io import atomic_write_text
from ..viz import label, write_png
from .graph import PairFactorReport, PairMeasurement
from .rooms import Room
from .tour import Tour


def _finite(obj: Any) -> Any:
    """The object with non-finite floats as None and numpy values as Python ones (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(float(obj)) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _pose_dict(p: Optional[np.ndarray]) -> Optional[Dict[str, float]]:
    return None if p is None else {"x": float(p[0]), "y": float(p[1]), "yaw": float(p[2])}


def write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(_finite(obj), indent=2, allow_nan=False, ensure_ascii=True) + "\n")


def write_poses_jsonl(path: str | os.PathLike, tour: Tour, poses: np.ndarray) -> None:
    """One line per panorama, in tour order: id, image, optimised pose, guess and (when known) truth."""
    lines = []
    for p, pose in zip(tour.panos, poses):
        rec = {"id": p.id, "image": str(p.image), "pose": _pose_dict(pose), "pose_guess": _pose_dict(p.pose_guess)}
        if p.pose_true is not None:
            rec["pose_true"] = _pose_dict(p.pose_true)
        lines.append(cli_io.dumps_strict(rec))
    atomic_write_text(path, "".join(line + "\n" for line in lines))


def floorplan_geojson(rooms: Sequence[Room], tour: Tour) -> Dict[str, Any]:
    features = []
    for k, room in enumerate(rooms):
        ring = [[float(x), float(y)] for x, y in room.polygon]
        ring.append(ring[0])
        features.append({
            "type": "Feature",
            "geometry": {"type": "Polygon", "coordinates": [ring]},
            "properties": {"room": k, "panoramas": [tour.panos[i].id for i in room.panoramas],
                           "area_m2": room.area, "layouts": len(room.layouts)},
        })
    return {"type": "FeatureCollection", "features": features,
            "properties": {"frame": "map", "units": "metres", "source": tour.source}}


def write_geojson(path: str | os.PathLike, rooms: Sequence[Room], tour: Tour) -> None:
    write_json(path, floorplan_geojson(rooms, tour))


# ------------------------------------------------------------------------------------------------ picture

_ROOM_COLOURS = [(141, 211, 199), (255, 255, 179), (190, 186, 218), (251, 128, 114), (128, 177, 211),
                 (253, 180, 98), (179, 222, 105), (252, 205, 229), (217, 217, 217), (188, 128, 189)]
_SHIFT = 4


def _weight_colour(w: float) -> tuple:
    """Red (weight 0) through yellow to green (weight 1)."""
    w = min(max(float(w), 0.0), 1.0)
    return (int(round(255 * min(1.0, 2 * (1 - w)))), int(round(200 * min(1.0, 2 * w))), 0)


def draw_floorplan(tour: Tour, rooms: Sequence[Room], optimised: np.ndarray,
                   measurements: Sequence[PairMeasurement] = (), reports: Sequence[PairFactorReport] = (),
                   size: int = 1000, true_rooms: Sequence[np.ndarray] = ()) -> np.ndarray:
    """RGB picture of the map (x right, y up): rooms filled, true rooms outlined in grey, the guessed camera path
    (orange) and the optimised one (blue), the true path (black, thin) when known, and pair edges between the
    optimised positions coloured by their final weight (green 1, red 0)."""
    guess = tour.guesses
    pts = [guess[:, :2], np.asarray(optimised)[:, :2]] + [r.polygon for r in rooms]
    pts += [np.asarray(q) for q in true_rooms]
    if tour.has_true_poses:
        pts.append(tour.true_poses[:, :2])
    allp = np.concatenate([p.reshape(-1, 2) for p in pts if len(p)])
    lo, hi = allp.min(0), allp.max(0)
    margin = 40
    scale = (size - 2 * margin) / max(float((hi - lo).max()), 1e-6)
    # at least 900 pixels wide so that the legend fits
    w = max(int(math.ceil((hi[0] - lo[0]) * scale)) + 2 * margin, 900)
    lo = lo - np.array([(w - 2 * margin) / scale - (hi[0] - lo[0]), 0.0]) / 2.0  # centre the map
    h = int(math.ceil((hi[1] - lo[1]) * scale)) + 2 * margin + 30  # room for the legend

    def px(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, np.float64).reshape(-1, 2)
        q = np.stack([(p[:, 0] - lo[0]) * scale + margin, (hi[1] - p[:, 1]) * scale + margin + 30], -1)
        return np.round(q * (1 << _SHIFT)).astype(np.int32)

    img = np.full((h, w, 3), 255, np.uint8)
    fill = img.copy()
    for k, room in enumerate(rooms):
        cv2.fillPoly(fill, [px(room.polygon)], _ROOM_COLOURS[k % len(_ROOM_COLOURS)], cv2.LINE_AA, _SHIFT)
    img = cv2.addWeighted(fill, 0.7, img, 0.3, 0.0)
    for k, room in enumerate(rooms):
        cv2.polylines(img, [px(room.polygon)], True, (60, 60, 60), 1, cv2.LINE_AA, _SHIFT)
    for q in true_rooms:
        cv2.polylines(img, [px(q)], True, (150, 150, 150), 1, cv2.LINE_AA, _SHIFT)
    for m, r in zip(measurements, reports):
        cv2.line(img, tuple(px(optimised[m.a, :2])[0]), tuple(px(optimised[m.b, :2])[0]), _weight_colour(r.weight),
                 1, cv2.LINE_AA, _SHIFT)
    if tour.has_true_poses:
        cv2.polylines(img, [px(tour.true_poses[:, :2])], False, (0, 0, 0), 1, cv2.LINE_AA, _SHIFT)
    for path, colour in ((guess, (255, 140, 0)), (np.asarray(optimised), (30, 90, 220))):
        cv2.polylines(img, [px(path[:, :2])], False, colour, 2, cv2.LINE_AA, _SHIFT)
        for p in px(path[:, :2]):
            cv2.circle(img, tuple(p), 3 << _SHIFT, colour, -1, cv2.LINE_AA, _SHIFT)
    n_down = sum(1 for r in reports if r.down_weighted)
    label(img, f"{len(rooms)} rooms  orange: guess  blue: optimised  black: true  "
               f"edges: pair weight (red 0, green 1), {n_down} of {len(reports)} down-weighted", (4, 4), 0.4)
    return img


def write_picture(path: str | os.PathLike, *args: Any, **kwargs: Any) -> None:
    write_png(path, draw_floorplan(*args, **kwargs))
