"""Zillow's released PSMNet pair files (one JSON per pair, see ZIND.md), read as pair datasets.

File name ``home_<id>_<pano1 stem>_<pano2 stem>.json``; fields in pano 1's ZInD
local frame (left-handed, camera-height units): ``pano2_coordinates_relative_to_pano1``
([[x, y]]), ``pano2_rotation_relative_to_pano1`` (degrees), ``joint_visible_layout``,
plus ``covisibility_score``, ``spatial_overlap`` and ``ceiling_height``.

Reading (CONVENTIONS 6): the translation swaps axes into our pano frame and the
rotation, given like ZInD's ``rotation`` (theta_2 - theta_1, degrees), becomes
yaw = -radians(rotation). Panorama images are looked up in the ZInD tour folders
(``<zind_root>/<home id>/panos/<stem>.jpg``); when the tour's ``zind_data.json``
is there too, the per-view ``layout_visible`` polygons give the equirect masks,
otherwise the joint layout stands in for both views (said in each record's
``extra['single_layouts']``).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..geometry import pose2d, zind_frames
from ..geometry.topdown import TopDownGrid
from .augment import AugmentConfig
from .base import PairDataset
from .common import PairRecord, as_polygon_array, ccw
from .zind import ZindPair, ZindPano, load_pano_image, pair_geometry, parse_tour

STEM = r"floor_\d+_partial_room_\d+_pano_\d+"
NAME = re.compile(rf"^home_(\d+)_({STEM})_({STEM})\.json$")
REQUIRED = ("pano2_rotation_relative_to_pano1", "pano2_coordinates_relative_to_pano1", "joint_visible_layout")


def parse_pair_name(name: str) -> Tuple[str, str, str]:
    """(home id, pano-1 stem, pano-2 stem) of a pair file name; ValueError when it does not fit."""
    m = NAME.match(name)
    if not m:
        raise ValueError(
            f"pair file name '{name}' does not match home_<id>_<floor_XX_partial_room_XX_pano_N>_<...>.json"
        )
    return m.group(1), m.group(2), m.group(3)


def pose_from_pair_file(d: dict, where: str = "pair file") -> np.ndarray:
    """Pose (x, y, yaw) of pano 2 in pano 1's pano frame, camera-height units."""
    try:
        xy = np.asarray(d["pano2_coordinates_relative_to_pano1"], dtype=np.float64).reshape(-1)
        rot = float(d["pano2_rotation_relative_to_pano1"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{where}: bad or missing relative pose field ({exc})") from None
    if xy.shape != (2,) or not np.all(np.isfinite(xy)) or not math.isfinite(rot):
        raise ValueError(f"{where}: pano2_coordinates_relative_to_pano1 must be [[x, y]] finite, got {xy.tolist()}")
    p = zind_frames.zind_local_to_pano(xy)
    return np.array([p[0], p[1], pose2d.wrap_angle(-math.radians(rot))])


def pair_file_from_geometry(pose: np.ndarray, joint_layout: np.ndarray, covisibility: float, overlap: float,
                            ceiling_height: float) -> dict:
    """The pair-file fields for a pair given in our pano frame (inverse of the reading above)."""
    return {
        "pano2_rotation_relative_to_pano1": -math.degrees(float(pose[2])),
        "pano2_coordinates_relative_to_pano1": [zind_frames.pano_to_zind_local(np.asarray(pose[:2])).tolist()],
        "joint_visible_layout": zind_frames.pano_to_zind_local(np.asarray(joint_layout)).tolist(),
        "covisibility_score": float(covisibility),
        "spatial_overlap": float(overlap),
        "ceiling_height": float(ceiling_height),
        "vanishing_angle_pano1": 0.0,
        "vanishing_angle_pano2": 0.0,
    }


def write_pair_files_for_tour(tour_dir: Path, out_dir: Path, home_id: Optional[str] = None) -> List[Path]:
    """Write one pair file per pair of a ZInD tour (how tests and users without the release make some).

    ``home_id`` names the files (default: the tour folder's name when it is a number, else 0000).
    """
    from .zind import estimate_covisibility, index_tours, spatial_overlap

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    idx = index_tours([Path(tour_dir)])
    for pair in idx.pairs:
        g = pair_geometry(pair)
        body = pair_file_from_geometry(
            g["pose"], g["joint_layout"],
            estimate_covisibility(g["layout_anchor"], g["layout_secondary_in_anchor"]),
            spatial_overlap(g["layout_anchor"], g["layout_secondary_in_anchor"]),
            g["ceiling_height"],
        )
        home = home_id or (pair.a.tour_id if pair.a.tour_id.isdigit() else "0000")
        path = out_dir / f"home_{home}_{pair.a.stem}_{pair.b.stem}.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(body))
        tmp.replace(path)
        written.append(path)
    return written


class PairFileDataset(PairDataset):
    """Pairs read from a folder of Zillow pair files, images from the ZInD tours under ``zind_root``."""

    def __init__(
        self,
        pair_dir: Path | str,
        zind_root: Path | str,
        height: int,
        grid: TopDownGrid,
        augment: Optional[AugmentConfig] = None,
        seed: int = 0,
    ):
        super().__init__(height, grid, augment, seed)
        self.pair_dir = Path(pair_dir)
        self.zind_root = Path(zind_root)
        if not self.pair_dir.is_dir():
            raise FileNotFoundError(f"pair files: folder {self.pair_dir} not found")
        self.files: List[Path] = []
        self.bad: List[str] = []
        for f in sorted(self.pair_dir.glob("home_*.json")):
            try:
                parse_pair_name(f.name)
                self.files.append(f)
            except ValueError as exc:
                self.bad.append(str(exc))
        if not self.files:
            raise ValueError(f"pair files: no home_<id>_<pano>_<pano>.json files in {self.pair_dir}")
        self._tours: Dict[str, Optional[Dict[str, ZindPano]]] = {}

    def __len__(self) -> int:
        return len(self.files)

    def _tour_dir(self, home: str) -> Path:
        for name in (home, home.zfill(4), str(int(home))):
            d = self.zind_root / name
            if d.is_dir():
                return d
        if (self.zind_root / "zind_data.json").is_file():  # the root is the tour itself
            return self.zind_root
        raise FileNotFoundError(f"pair files: tour folder for home {home} not found under {self.zind_root}")

    def _panos(self, tour: Path) -> Optional[Dict[str, ZindPano]]:
        key = str(tour)
        if key not in self._tours:
            if (tour / "zind_data.json").is_file():
                panos, _ = parse_tour(tour)
                self._tours[key] = {p.stem: p for p in panos}
            else:
                self._tours[key] = None
        return self._tours[key]

    def _image_pano(self, tour: Path, stem: str, panos: Optional[Dict[str, ZindPano]]) -> ZindPano:
        if panos and stem in panos:
            return panos[stem]
        return ZindPano(tour, tour.name, "", "", "", "", f"panos/{stem}.jpg", {}, None, float("nan"), None)

    def record(self, index: int) -> PairRecord:
        path = self.files[index]
        home, s1, s2 = parse_pair_name(path.name)
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"pair file {path}: not valid JSON ({exc})") from None
        missing = [k for k in REQUIRED if k not in d]
        if missing:
            raise ValueError(f"pair file {path}: missing field(s) {missing}")
        pose = pose_from_pair_file(d, str(path))
        joint = ccw(zind_frames.zind_local_to_pano(as_polygon_array(d["joint_visible_layout"], f"{path} joint_visible_layout")))
        tour = self._tour_dir(home)
        panos = self._panos(tour)
        pa, pb = self._image_pano(tour, s1, panos), self._image_pano(tour, s2, panos)
        camera_height = float("nan")
        if pa.layout_visible is not None and pb.layout_visible is not None:
            g = pair_geometry(ZindPair(pa, pb))
            lay_a, lay_b, single = g["layout_anchor"], g["layout_secondary"], "layout_visible"
            camera_height = g["camera_height"]
        else:
            lay_a, lay_b, single = joint, pose2d.apply_inverse(pose, joint), "joint layout (no zind_data.json)"
        ceiling = float(d.get("ceiling_height", pa.ceiling_height))
        return PairRecord(
            id=path.stem,
            anchor_rgb=load_pano_image(pa, self.height),
            secondary_rgb=load_pano_image(pb, self.height),
            pose=pose,
            layout_anchor=lay_a,
            layout_secondary=lay_b,
            joint_layout=joint,
            camera_height=camera_height,
            ceiling_height=ceiling,
            overlap=float(d.get("spatial_overlap", float("nan"))),
            covisibility=float(d.get("covisibility_score", float("nan"))),
            extra={"single_layouts": single},
        )
