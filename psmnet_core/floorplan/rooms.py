"""Rooms from pair layouts: placed in the map, grouped, merged and made mostly Manhattan.

1. Each pair's joint layout (A's frame, metres) is placed in the map through A's pose
   (``pose2d.apply``): the optimised pose for the floor plan, the guessed pose for the baseline.
2. Layouts are grouped into rooms with union-find: two layouts join when their IoU is at least
   ``iou_threshold`` (default 0.5: a view into the next room through an opening overlaps it little, so
   rooms stay apart; layouts of one room overlap much).
3. A room's layouts are merged by union (``geometry.polygons.polygon_union``, largest part kept).
4. The union is post-processed with ``postprocess.polygon_to_mostly_manhattan`` on a top-down grid
   centred on the room, in camera-height units, wide enough to hold it (the raw union is kept when
   the post-processing finds no polygon).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import numpy as np
from shapely.geometry import Polygon

from ..geometry import pose2d
from ..geometry.polygons import ccw, polygon_union
from ..geometry.topdown import TopDownGrid
from ..layout.postprocess import polygon_to_mostly_manhattan
from .graph import PairMeasurement


ROOM_LAYOUTS = ("single_views", "pairs")


@dataclass(frozen=True)
class RoomConfig:
    iou_threshold: float = 0.5  # 0.3 joined neighbouring rooms seen through openings (docs/floorplan.md)
    manhattan: bool = True
    grid_size: int = 128  # pixels of the post-processing grid (supersampled 4x inside), as the model's view
    margin: float = 1.2  # the grid's half-extent over the room's largest half-extent
    # which layouts make the rooms: "single_views" (each panorama's own single-view layout, placed through its
    # pose: they stay in their room) or "pairs" (the pair layouts, a panorama in no pair its single view; they
    # run through doors and chain rooms together); docs/floorplan.md
    layouts: str = "single_views"

    def __post_init__(self) -> None:
        if self.layouts not in ROOM_LAYOUTS:
            raise ValueError(f"rooms: layouts must be one of {', '.join(ROOM_LAYOUTS)}, got {self.layouts!r}")
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ValueError(f"rooms: iou_threshold must be in (0, 1], got {self.iou_threshold}")
        if self.grid_size < 16:
            raise ValueError(f"rooms: grid_size must be >= 16, got {self.grid_size}")
        if not self.margin > 1.0:
            raise ValueError(f"rooms: margin must be > 1, got {self.margin}")


@dataclass
class Room:
    polygon: np.ndarray  # (N, 2) map frame, metres, CCW
    layouts: List[int]  # indices into the measurements
    panoramas: List[int]  # tour indices of the panoramas whose pairs made it
    union: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # before the Manhattan post-processing

    @property
    def area(self) -> float:
        return float(Polygon(self.polygon).area) if len(self.polygon) >= 3 else 0.0


def place_layouts(measurements: Sequence[PairMeasurement], poses: np.ndarray) -> List[np.ndarray]:
    """Each measurement's layout in the map frame through its anchor's pose ((0, 2) when it has none)."""
    out = []
    for m in measurements:
        lay = np.asarray(m.layout, np.float64).reshape(-1, 2)
        out.append(ccw(pose2d.apply(np.asarray(poses[m.a], np.float64), lay)) if len(lay) >= 3 else np.zeros((0, 2)))
    return out


def _shape(poly: np.ndarray) -> Optional[Polygon]:
    if len(poly) < 3:
        return None
    g = Polygon(poly).buffer(0)
    return None if g.is_empty or g.area <= 0 else g


def group_layouts(placed: Sequence[np.ndarray], iou_threshold: float) -> List[List[int]]:
    """Union-find over layouts joined by IoU >= threshold; groups sorted by their first index. Empty
    layouts belong to no group."""
    shapes = [_shape(p) for p in placed]
    parent = list(range(len(placed)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, si in enumerate(shapes):
        if si is None:
            continue
        for j in range(i + 1, len(shapes)):
            sj = shapes[j]
            if sj is None or not si.intersects(sj):
                continue
            inter = si.intersection(sj).area
            if inter / max(si.union(sj).area, 1e-12) >= iou_threshold:
                parent[find(j)] = find(i)
    groups: dict = {}
    for i, s in enumerate(shapes):
        if s is not None:
            groups.setdefault(find(i), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


def merge_polygons(polys: Sequence[np.ndarray]) -> np.ndarray:
    """Union of polygons (largest part, holes dropped), CCW."""
    out = np.zeros((0, 2))
    for p in polys:
        if len(p) < 3:
            continue
        out = ccw(p) if len(out) < 3 else polygon_union(out, p)
    return out


def mostly_manhattan_in_map(poly: np.ndarray, camera_height: float, cfg: RoomConfig = RoomConfig()) -> np.ndarray:
    """``polygon_to_mostly_manhattan`` for a polygon in map metres: moved to a grid centred on it, in camera
    heights (the unit the post-processing's sizes are tuned for), and back. The input when it fails."""
    poly = np.asarray(poly, np.float64).reshape(-1, 2)
    if len(poly) < 3:
        return poly
    centre = 0.5 * (poly.min(0) + poly.max(0))
    units = (poly - centre) / camera_height
    half = float(np.abs(units).max()) * cfg.margin
    grid = TopDownGrid(cfg.grid_size, 2.0 * math.degrees(math.atan(half)))
    res = polygon_to_mostly_manhattan(units, grid)
    if not res.ok:
        return ccw(poly)
    return ccw(np.asarray(res.polygon, np.float64) * camera_height + centre)


def build_rooms(measurements: Sequence[PairMeasurement], poses: np.ndarray, camera_height: float,
                cfg: RoomConfig = RoomConfig()) -> List[Room]:
    """The floor plan: one Room per group of placed layouts."""
    placed = place_layouts(measurements, poses)
    rooms = []
    for group in group_layouts(placed, cfg.iou_threshold):
        union = merge_polygons([placed[i] for i in group])
        if len(union) < 3:
            continue
        poly = mostly_manhattan_in_map(union, camera_height, cfg) if cfg.manhattan else union
        panos = sorted({measurements[i].a for i in group} | {measurements[i].b for i in group})
        rooms.append(Room(poly, list(group), panos, union))
    return rooms


def room_layouts(measurements: Sequence[PairMeasurement], singles: Sequence[PairMeasurement],
                 cfg: RoomConfig) -> List[PairMeasurement]:
    """The measurements whose layouts make the rooms (``cfg.layouts``): the single views alone, or the pairs' with
    the single views of panoramas no pair gives a layout."""
    if cfg.layouts == "single_views":
        return list(singles)
    with_layout = {i for m in measurements if len(m.layout) >= 3 for i in (m.a, m.b)}
    return list(measurements) + [s for s in singles if s.a not in with_layout]
