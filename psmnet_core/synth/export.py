"""Writing synthetic pairs to disk: batch-inference JSONL (CONVENTIONS 7) and ZInD-format tours (ZIND.md).

Files are written atomically (temporary file in the same folder, then os.replace).
"""
from __future__ import annotations

import hashlib
import json
import os
from typing import Dict, List, Optional

import cv2
import numpy as np

from ..atomic_io import atomic_write_bytes, atomic_write_text
from ..datasets.augment import sample_pose_noise_signed
from ..geometry import pose2d, zind_frames
from .pair import SynthPair

# ZInD's usual global scale; metres per camera height = s * scale_meters_per_coordinate
ZIND_SCALE = 0.4042260417272217
ZIND_METRES_PER_COORDINATE = 3.5




def encode_jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise OSError("JPEG encoding failed")
    return buf.tobytes()


def pose_guess(seed: int, pose: np.ndarray, noise_m: float = 1.0, noise_deg: float = 40.0) -> np.ndarray:
    """The true pose plus the paper's noise: a rotation of uniform magnitude in [0, noise_deg] with a random
    sign, and a translation of uniform length in [0, noise_m] in a uniformly random direction.

    The noise comes from its owner, ``datasets.augment.sample_pose_noise_signed``, on a stream of the seed's
    own, so a seed's guess is the same in every set it appears in."""
    noise = sample_pose_noise_signed(np.random.default_rng([int(seed), 3]), noise_m, noise_deg)
    out = np.asarray(pose, dtype=np.float64) + noise
    out[2] = pose2d.wrap_angle(float(out[2]))
    return out


def _pts(a: np.ndarray) -> List[List[float]]:
    return [[float(x), float(y)] for x, y in np.asarray(a).reshape(-1, 2)]


def _pose_json(p: np.ndarray) -> Dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "yaw": float(p[2])}


def ground_truth_record(pair_id: str, pair: SynthPair, guess: np.ndarray) -> dict:
    """Ground truth of one pair in metres and radians (A's frame unless named otherwise)."""
    return {
        "id": pair_id, "seed": pair.seed, "pose": _pose_json(pair.pose), "pose_guess": _pose_json(guess),
        "camera_height": pair.camera_height, "ceiling_height": pair.ceiling_height,
        "joint_layout": _pts(pair.joint_layout), "layout_anchor": _pts(pair.layout_anchor),
        "layout_secondary_in_secondary": _pts(pair.layout_secondary), "footprint": _pts(pair.footprint),
        "overlap": pair.overlap, "covisibility": pair.covisibility, "stratum": pair.stratum,
    }


class JsonlWriter:
    """Images under ``images/`` plus ``pairs.jsonl`` (inference input) and ``ground_truth.jsonl``."""

    def __init__(self, out_dir: str, noise_m: float = 1.0, noise_deg: float = 40.0, jpeg_quality: int = 95):
        self.out = out_dir
        self.noise_m, self.noise_deg, self.q = noise_m, noise_deg, jpeg_quality
        self.pairs: List[str] = []
        self.truth: List[str] = []

    def add(self, pair: SynthPair) -> str:
        pid = f"synth_{pair.seed:08d}"
        rel_a, rel_b = f"images/{pid}_anchor.jpg", f"images/{pid}_secondary.jpg"
        atomic_write_bytes(os.path.join(self.out, rel_a), encode_jpeg(pair.anchor_rgb, self.q))
        atomic_write_bytes(os.path.join(self.out, rel_b), encode_jpeg(pair.secondary_rgb, self.q))
        guess = pose_guess(pair.seed, pair.pose, self.noise_m, self.noise_deg)
        self.pairs.append(json.dumps({"id": pid, "anchor_image": rel_a, "secondary_image": rel_b,
                                      "pose_guess": _pose_json(guess), "camera_height": pair.camera_height}))
        self.truth.append(json.dumps(ground_truth_record(pid, pair, guess)))
        return pid

    def close(self) -> None:
        atomic_write_text(os.path.join(self.out, "pairs.jsonl"), "".join(l + "\n" for l in self.pairs))
        atomic_write_text(os.path.join(self.out, "ground_truth.jsonl"), "".join(l + "\n" for l in self.truth))


_LABELS = ("living room", "bedroom", "kitchen", "dining room", "office", "family room", "bonus room", "hallway")


def items_on_boundary(poly_m: np.ndarray, items: list, min_length_m: float = 0.01, tol_m: float = 1e-6) -> list:
    """The parts of wall items (key, ends (2, 2) left then right, z0, z1) that lie on a layout's boundary,
    as (key, left, right, z0, z1), each part still ordered left to right. A visible layout that sees
    only part of a wall lists the visible part of its items (as ZInD's visible layouts do)."""
    ring = np.asarray(poly_m, np.float64).reshape(-1, 2)
    edges = np.stack([ring, np.roll(ring, -1, 0)], 1)  # (N, 2, 2)
    out = []
    for key, ends, z0, z1 in items:
        ends = np.asarray(ends, np.float64)
        length = float(np.linalg.norm(ends[1] - ends[0]))
        if length <= 0:
            continue
        e = (ends[1] - ends[0]) / length
        rel = edges - ends[0]
        off = np.abs(rel[..., 0] * e[1] - rel[..., 1] * e[0])  # distance of the edges' ends from the item's line
        t = np.sort(np.clip(rel @ e, 0.0, length), axis=1)  # the edges' extent along the item
        spans = sorted((a, b) for (a, b), o in zip(t, off) if o.max() < tol_m and b > a)
        merged: list = []
        for a, b in spans:  # consecutive collinear edges make one part
            if merged and a <= merged[-1][1] + tol_m:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        out += [(key, ends[0] + e * a, ends[0] + e * b, z0, z1) for a, b in merged if b - a >= min_length_m]
    return out


def _zind_layout(poly_m: np.ndarray, camera_height: float, items: list, internal: Optional[list] = None) -> dict:
    """One ZInD layout in the pano's local frame (camera heights). ``items`` (pano frame, metres:
    SynthPair.wall_items) are listed where they lie on this layout's boundary (items_on_boundary),
    each as ZInD's triplet [left_xy], [right_xy], [z_bottom, z_top], z from the camera (floor at -1)."""
    local = zind_frames.pano_to_zind_local(np.asarray(poly_m) / camera_height)
    out: dict = {"vertices": _pts(local), "windows": [], "doors": [], "openings": []}
    for key, left, right, z0, z1 in items_on_boundary(poly_m, items):
        left, right = zind_frames.pano_to_zind_local(np.stack([left, right]) / camera_height)
        out[key] += [_pts(left)[0], _pts(right)[0], [z0 / camera_height - 1.0, z1 / camera_height - 1.0]]
    if internal is not None:
        out["internal"] = internal
    return out


class ZindWriter:
    """A ZInD-format tour: ``zind_data.json`` + ``panos/``; one complete room per pair on ``floor_01``.

    Each pair's two panoramas share one partial room. Local coordinates are camera heights
    (camera_height 1.0); a room's transformation scale is chosen so that
    scale x scale_meters_per_coordinate = its camera height in metres. ``synth_pairs.jsonl``
    lists the pairs with their ground truth (metres, A's pano frame).
    """

    floor = "floor_01"

    def __init__(self, out_dir: str, noise_m: float = 1.0, noise_deg: float = 40.0, jpeg_quality: int = 95):
        self.out = out_dir
        self.noise_m, self.noise_deg, self.q = noise_m, noise_deg, jpeg_quality
        self.rooms: Dict[str, dict] = {}
        self.truth: List[str] = []
        self.n_pano = 0

    def _pano(self, room: int, rgb: np.ndarray, layout_m: np.ndarray, footprint_m: np.ndarray, transform: dict,
              pair: SynthPair, primary: bool, label: str, internal: list, items: list) -> tuple:
        pano_id = self.n_pano
        self.n_pano += 1
        rel = f"panos/{self.floor}_partial_room_{room:02d}_pano_{pano_id}.jpg"
        data = encode_jpeg(rgb, self.q)
        atomic_write_bytes(os.path.join(self.out, rel), data)
        h = pair.camera_height
        rec = {
            "is_primary": primary, "is_inside": True, "is_ceiling_flat": True, "label": label,
            "camera_height": 1.0, "ceiling_height": pair.ceiling_height / h, "floor_number": 1,
            "image_path": rel, "checksum": hashlib.md5(data).hexdigest(), "floor_plan_transformation": transform,
            "layout_raw": _zind_layout(layout_m, h, items), "layout_visible": _zind_layout(layout_m, h, items),
            "layout_complete": _zind_layout(footprint_m, h, items, internal),
        }
        return f"pano_{pano_id}", rec

    def add(self, pair: SynthPair) -> str:
        room = len(self.rooms) + 1
        h = pair.camera_height
        s = h / ZIND_METRES_PER_COORDINATE
        # the rooms sit side by side on the floor's global frame, 30 m apart
        ref = {"translation": [30.0 * (room - 1) / ZIND_METRES_PER_COORDINATE, 0.0], "rotation": 0.0, "scale": s}
        units = lambda p: np.array([p[0] / h, p[1] / h, p[2]])  # noqa: E731
        t_a = zind_frames.pano_pose_to_zind_transform(np.zeros(3), s, ref)
        t_b = zind_frames.pano_pose_to_zind_transform(units(pair.pose), s, ref)
        rng = np.random.default_rng([pair.seed, 4])
        label = _LABELS[int(rng.integers(len(_LABELS)))]
        islands_m = pair.islands
        internal_a = [_pts(zind_frames.pano_to_zind_local(np.asarray(q) / h)) for q in (islands_m or [])]
        fp_b = pose2d.apply_inverse(pair.pose, pair.footprint)
        internal_b = [_pts(zind_frames.pano_to_zind_local(pose2d.apply_inverse(pair.pose, np.asarray(q)) / h))
                      for q in (islands_m or [])]
        items_b = [(key, pose2d.apply_inverse(pair.pose, ends), z0, z1) for key, ends, z0, z1 in pair.wall_items]
        ka, ra = self._pano(room, pair.anchor_rgb, pair.layout_anchor, pair.footprint, t_a, pair, True, label,
                            internal_a, pair.wall_items)
        kb, rb = self._pano(room, pair.secondary_rgb, pair.layout_secondary, fp_b, t_b, pair, False, label,
                            internal_b, items_b)
        self.rooms[f"complete_room_{room:02d}"] = {f"partial_room_{room:02d}": {ka: ra, kb: rb}}
        guess = pose_guess(pair.seed, pair.pose, self.noise_m, self.noise_deg)
        rec = ground_truth_record(f"synth_{pair.seed:08d}", pair, guess)
        rec.update({"floor": self.floor, "complete_room": f"complete_room_{room:02d}",
                    "partial_room": f"partial_room_{room:02d}", "anchor_pano": ka, "secondary_pano": kb,
                    "anchor_image": ra["image_path"], "secondary_image": rb["image_path"]})
        self.truth.append(json.dumps(rec))
        return rec["id"]

    def close(self) -> None:
        data = {"scale_meters_per_coordinate": {self.floor: ZIND_METRES_PER_COORDINATE},
                "merger": {self.floor: self.rooms}, "redraw": {}, "floorplan_to_redraw_transformation": {}}
        atomic_write_text(os.path.join(self.out, "zind_data.json"), json.dumps(data))
        atomic_write_text(os.path.join(self.out, "synth_pairs.jsonl"), "".join(l + "\n" for l in self.truth))
