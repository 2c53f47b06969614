"""ZInD tours as two-view pairs: panoramas of the same complete room (see ZIND.md).

A pair's ground truth is the union of the two ``layout_visible`` polygons in the
anchor's pano frame (CONVENTIONS 6 via :mod:`psmnet_core.geometry.zind_frames`),
its spatial overlap is the IoU of the two visible layouts, and its co-visibility
comes from ``covis_scores.csv`` when the release ships one, otherwise it is
estimated from the layouts (:func:`estimate_covisibility`). Panoramas without
``layout_visible`` are skipped and counted (``ZindIndex.skipped_panos``).

Data licence: ZInD is for academic, non-commercial use; never train the shipped
model on it.
"""
from __future__ import annotations

import csv
import itertools
import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from shapely.geometry import Polygon

from ..geometry import pose2d, zind_frames
from ..geometry.topdown import TopDownGrid
from .augment import AugmentConfig
from .base import PairDataset
from .common import PairRecord, as_polygon_array, ccw, polygon_union, resize_equirect

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ZindPano:
    tour: Path
    tour_id: str
    floor: str
    complete_room: str
    partial_room: str
    pano: str
    image_path: str
    transform: dict
    layout_visible: Optional[np.ndarray]  # ZInD local frame (x, y), units; None when missing
    ceiling_height: float
    meters_per_coordinate: Optional[float]
    layout_complete: Optional[np.ndarray] = None  # the complete room, ZInD local frame; None when missing
    # doors, windows and openings of layout_visible: kind -> [(left xy, right xy, (z bottom, z top))], local frame
    visible_items: Dict[str, list] = field(default_factory=dict)

    @property
    def stem(self) -> str:
        return Path(self.image_path).stem


@dataclass(frozen=True)
class ZindPair:
    a: ZindPano
    b: ZindPano

    @property
    def id(self) -> str:
        return f"{self.a.tour_id}_{self.a.stem}_{self.b.stem}"


@dataclass
class ZindIndex:
    """All pairs of a set of tours, with what was skipped and why."""

    pairs: List[ZindPair] = field(default_factory=list)
    panos: int = 0
    skipped_panos: List[str] = field(default_factory=list)  # "tour/image: reason"
    skipped_pairs: int = 0  # pairs lost because one panorama lacks layout_visible
    covisibility: Dict[Tuple[str, str, str], float] = field(default_factory=dict)


def _load_json(path: Path) -> dict:
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"ZInD tour: {path} not found (expected <tour>/zind_data.json)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"ZInD tour: {path} is not valid JSON ({exc})") from None


WALL_ITEMS = ("doors", "windows", "openings")


def _triplets(flat, where: str) -> list:
    """ZInD's flat list [left xy, right xy, [z bottom, z top], ...] as (left, right, (z0, z1)) tuples."""
    flat = list(flat or [])
    if len(flat) % 3:
        raise ValueError(f"{where}: {len(flat)} entries, not triplets of left, right and heights")
    out = []
    for k in range(0, len(flat), 3):
        left, right, z = (np.asarray(flat[k + j], np.float64).reshape(2) for j in range(3))
        out.append((left, right, (float(z[0]), float(z[1]))))
    return out


def _natural(key: str) -> list:
    """Sort key that orders pano_9 before pano_10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", key)]


def parse_tour(tour_dir: Path) -> Tuple[List[ZindPano], List[str]]:
    """Panoramas of one tour (those with a ``layout_visible``) and the skipped ones with a reason."""
    tour_dir = Path(tour_dir)
    data = _load_json(tour_dir / "zind_data.json")
    if "merger" not in data:
        raise ValueError(f"ZInD tour: {tour_dir / 'zind_data.json'} has no 'merger' field")
    scales = data.get("scale_meters_per_coordinate") or {}
    panos: List[ZindPano] = []
    skipped: List[str] = []
    by_key = lambda kv: _natural(kv[0])  # noqa: E731
    for floor, rooms in sorted(data["merger"].items(), key=by_key):
        for croom, partials in sorted(rooms.items(), key=by_key):
            for proom, entries in sorted(partials.items(), key=by_key):
                for pano_id, p in sorted(entries.items(), key=by_key):
                    where = f"{tour_dir.name}/{p.get('image_path', pano_id)}"
                    try:
                        vis = p.get("layout_visible")
                        layout = None
                        if vis is not None and vis.get("vertices"):
                            layout = as_polygon_array(vis["vertices"], f"{where} layout_visible")
                        comp = p.get("layout_complete") or {}
                        complete = as_polygon_array(comp["vertices"], f"{where} layout_complete") if comp.get("vertices") else None
                        panos.append(
                            ZindPano(
                                tour=tour_dir,
                                tour_id=tour_dir.name,
                                floor=floor,
                                complete_room=croom,
                                partial_room=proom,
                                pano=pano_id,
                                image_path=str(p["image_path"]),
                                transform=dict(p["floor_plan_transformation"]),
                                layout_visible=layout,
                                ceiling_height=float(p.get("ceiling_height", float("nan"))),
                                meters_per_coordinate=scales.get(floor),
                                layout_complete=complete,
                                visible_items={k: _triplets((vis or {}).get(k), f"{where} layout_visible {k}")
                                               for k in WALL_ITEMS},
                            )
                        )
                        if layout is None:
                            skipped.append(f"{where}: no layout_visible")
                    except (KeyError, TypeError, ValueError) as exc:
                        skipped.append(f"{where}: bad entry ({exc})")
    return panos, skipped


def _read_covis(path: Path) -> Dict[Tuple[str, str, str], float]:
    """covis_scores.csv -> {(home_id, pano stem-ish key 1, key 2): score} (both orders)."""
    out: Dict[Tuple[str, str, str], float] = {}
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            try:
                home = str(row["home_id"]).zfill(4)
                k1 = f"{row['floor_id']}_{row['room_id1']}_{row['pano_id1']}"
                k2 = f"{row['floor_id']}_{row['room_id2']}_{row['pano_id2']}"
                s = float(row["covis_score"])
            except (KeyError, ValueError) as exc:
                raise ValueError(f"{path}: row {row} lacks a field or a number ({exc})") from None
            out[(home, k1, k2)] = s
            out[(home, k2, k1)] = s
    return out


def _covis_key(p: ZindPano) -> str:
    return f"{p.floor}_{p.partial_room}_{p.pano}"


def tour_dirs(root: Path, split: Optional[str] = None) -> List[Path]:
    """The tour folders under ``root`` (or ``root`` itself when it is a tour), filtered by the official split."""
    root = Path(root)
    if (root / "zind_data.json").is_file():
        return [root]
    if not root.is_dir():
        raise FileNotFoundError(f"ZInD: {root} is neither a tour folder (with zind_data.json) nor a folder of tours")
    tours = sorted(d for d in root.iterdir() if (d / "zind_data.json").is_file())
    if split:
        part_file = root / "zind_partition.json"
        if not part_file.is_file():
            raise FileNotFoundError(f"ZInD: split '{split}' asked for but {part_file} is missing")
        part = _load_json(part_file)
        if split not in part:
            raise ValueError(f"ZInD: {part_file} has no split '{split}' (has {sorted(part)})")
        wanted = {str(x).zfill(4) for x in part[split]}
        tours = [t for t in tours if t.name.zfill(4) in wanted]
    if not tours:
        raise FileNotFoundError(f"ZInD: no tours found under {root}" + (f" for split '{split}'" if split else ""))
    return tours


def index_tours(tours: Sequence[Path]) -> ZindIndex:
    """Every unordered pair of panoramas in the same complete room, over all tours."""
    idx = ZindIndex()
    for tour in tours:
        panos, skipped = parse_tour(tour)
        idx.panos += len(panos)
        idx.skipped_panos.extend(skipped)
        for covis_file in (tour / "covis_scores.csv", tour.parent / "covis_scores.csv"):
            if covis_file.is_file() and not idx.covisibility:
                idx.covisibility = _read_covis(covis_file)
        rooms: Dict[Tuple[str, str], List[ZindPano]] = {}
        for p in panos:
            rooms.setdefault((p.floor, p.complete_room), []).append(p)
        for members in rooms.values():
            for a, b in itertools.combinations(members, 2):
                if a.layout_visible is None or b.layout_visible is None:
                    idx.skipped_pairs += 1
                    continue
                idx.pairs.append(ZindPair(a, b))
    if idx.skipped_panos:
        log.info(
            "ZInD: %d of %d panoramas skipped (no layout_visible or bad entry), %d pairs lost; %d pairs kept",
            len(idx.skipped_panos), idx.panos, idx.skipped_pairs, len(idx.pairs),
        )
    return idx


def estimate_covisibility(layout_a: np.ndarray, layout_b_in_a: np.ndarray) -> float:
    """Co-visibility estimate when the release has no scores: the mean share of each view's visible floor
    that the other view also sees (area of the intersection over each area, averaged)."""
    from ..synth.visibility import covisibility  # the definition the synthetic scenes use

    pa, pb = Polygon(layout_a).buffer(0), Polygon(layout_b_in_a).buffer(0)
    if pa.is_empty or pb.is_empty:
        return 0.0
    return float(covisibility(pa, pb))


def spatial_overlap(layout_a: np.ndarray, layout_b_in_a: np.ndarray) -> float:
    """IoU of the two visible layouts in A's frame (psmnet_core.layout.metrics owns the formula when present)."""
    from ..layout import metrics

    return float(metrics.spatial_overlap(layout_a, layout_b_in_a))


def load_pano_image(pano: ZindPano, height: Optional[int] = None) -> np.ndarray:
    path = pano.tour / pano.image_path
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"ZInD: cannot read panorama image {path}")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return resize_equirect(img, height) if height else img


def pair_geometry(pair: ZindPair) -> dict:
    """Pose of B in A and the layouts in our pano frames, all in A's camera-height units."""
    a, b = pair.a, pair.b
    pose = zind_frames.zind_relative_pose(a.transform, b.transform)
    # B's local units are its own camera heights; rescale into A's in case the scales differ
    ratio = float(b.transform["scale"]) / float(a.transform["scale"])
    lay_a = ccw(zind_frames.zind_local_to_pano(a.layout_visible))
    lay_b = ccw(zind_frames.zind_local_to_pano(b.layout_visible) * ratio)
    lay_b_in_a = pose2d.apply(pose, lay_b)
    joint = polygon_union(lay_a, lay_b_in_a)
    mpu = zind_frames.metres_per_unit(a.transform, a.meters_per_coordinate)
    return {
        "pose": pose,
        "layout_anchor": lay_a,
        "layout_secondary": lay_b,
        "layout_secondary_in_anchor": lay_b_in_a,
        "joint_layout": joint,
        "camera_height": float("nan") if mpu is None else mpu,
        "ceiling_height": a.ceiling_height,
    }


def pair_wall_items(pair: ZindPair) -> Dict[str, List[Tuple[np.ndarray, np.ndarray, Tuple[float, float]]]]:
    """The doors, windows and openings of both visible layouts of ``pair`` in A's pano frame (A's camera-height
    units): kind -> [(end 1 (2,), end 2 (2,), (z bottom, z top))]; an item seen by both panoramas is listed twice."""
    a, b = pair.a, pair.b
    pose = zind_frames.zind_relative_pose(a.transform, b.transform)
    ratio = float(b.transform["scale"]) / float(a.transform["scale"])
    out: Dict[str, list] = {k: [] for k in WALL_ITEMS}
    for pano, to_a in ((a, lambda q: q), (b, lambda q: pose2d.apply(pose, q * ratio))):
        for kind in WALL_ITEMS:
            for left, right, z in pano.visible_items.get(kind, []):
                ends = to_a(zind_frames.zind_local_to_pano(np.stack([left, right])))
                out[kind].append((ends[0], ends[1], z))
    return out


def complete_layout(pair: ZindPair) -> Optional[np.ndarray]:
    """The complete room of ``pair`` (A's ``layout_complete``) in A's pano frame, counter-clockwise; None when missing."""
    if pair.a.layout_complete is None:
        return None
    return ccw(zind_frames.zind_local_to_pano(pair.a.layout_complete))


class ZindPairDataset(PairDataset):
    """Pairs of ZInD panoramas (anchor = first of the pair in the tour's sorted order)."""

    def __init__(
        self,
        root: Path | str,
        height: int,
        grid: TopDownGrid,
        split: Optional[str] = None,
        augment: Optional[AugmentConfig] = None,
        seed: int = 0,
    ):
        super().__init__(height, grid, augment, seed)
        self.root = Path(root)
        self.index = index_tours(tour_dirs(self.root, split))
        if not self.index.pairs:
            raise ValueError(f"ZInD: no usable pairs under {self.root} ({len(self.index.skipped_panos)} panoramas skipped)")

    def __len__(self) -> int:
        return len(self.index.pairs)

    @property
    def pairs(self) -> List[ZindPair]:
        return self.index.pairs

    def source_ids(self) -> List[str]:
        """The pairs' ids, in index order (for ``source_images`` by id)."""
        return [p.id for p in self.index.pairs]

    def source_images(self, index: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
        """Anchor and secondary panorama of pair ``index`` read from their files at ``height`` rows (RGB)."""
        return self.panoramas(index, height)

    def panoramas(self, index: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
        """Anchor and secondary panorama of pair ``index`` read from their files at ``height`` rows (RGB), for pictures."""
        pair = self.index.pairs[index]
        return load_pano_image(pair.a, height), load_pano_image(pair.b, height)

    def record(self, index: int) -> PairRecord:
        pair = self.index.pairs[index]
        g = pair_geometry(pair)
        key = (pair.a.tour_id.zfill(4), _covis_key(pair.a), _covis_key(pair.b))
        covis = self.index.covisibility.get(key)
        if covis is None:
            covis = estimate_covisibility(g["layout_anchor"], g["layout_secondary_in_anchor"])
        return PairRecord(
            id=pair.id,
            anchor_rgb=load_pano_image(pair.a, self.height),
            secondary_rgb=load_pano_image(pair.b, self.height),
            pose=g["pose"],
            layout_anchor=g["layout_anchor"],
            layout_secondary=g["layout_secondary"],
            joint_layout=g["joint_layout"],
            camera_height=g["camera_height"],
            ceiling_height=g["ceiling_height"],
            overlap=spatial_overlap(g["layout_anchor"], g["layout_secondary_in_anchor"]),
            covisibility=float(covis),
            extra={"covisibility_source": "covis_scores.csv" if key in self.index.covisibility else "estimated"},
        )

