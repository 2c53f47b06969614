"""A tour: its panoramas, a guessed pose for each in one map frame, and (when known) the truth.

Readers: a tour JSONL file (CONVENTIONS 8) and a ZInD tour folder (true poses through
``geometry.zind_frames``, guesses from the odometry-drift model of this module). The drift model
has one owner, :class:`DriftModel` with :func:`drift_poses`; the pose graph takes its odometry
noise from the same object, so the guesses and the graph agree on how wrong odometry is.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .. import cli_io
from ..datasets.zind import parse_tour
from ..geometry import pose2d, zind_frames
from ..geometry.polygons import as_polygon_array, ccw

MAX_CAMERA_HEIGHT_M = 10.0  # the estimator's own limit (docs/model.md)


@dataclass
class TourPano:
    """One panorama of a tour. Poses are (x, y, yaw) of the pano frame in the map frame, metres / radians."""

    id: str
    image: Path
    pose_guess: np.ndarray
    camera_height: float
    pose_true: Optional[np.ndarray] = None
    room_true: Optional[str] = None  # the true room's id, when known
    footprint_true: Optional[np.ndarray] = None  # this panorama's own copy of its true room, map frame, CCW


@dataclass
class Tour:
    """Panoramas in capture order (odometry runs between consecutive ones) and what the reader skipped."""

    panos: List[TourPano]
    source: str
    rooms_true: Dict[str, np.ndarray] = field(default_factory=dict)  # room id -> polygon, map frame, metres, CCW
    skipped: List[str] = field(default_factory=list)  # one message per skipped line or panorama

    def __len__(self) -> int:
        return len(self.panos)

    @property
    def guesses(self) -> np.ndarray:
        return np.array([p.pose_guess for p in self.panos], np.float64).reshape(-1, 3)

    @property
    def has_true_poses(self) -> bool:
        return bool(self.panos) and all(p.pose_true is not None for p in self.panos)

    @property
    def true_poses(self) -> Optional[np.ndarray]:
        return np.array([p.pose_true for p in self.panos], np.float64) if self.has_true_poses else None


# ------------------------------------------------------------------------------------------------ drift model


@dataclass(frozen=True)
class DriftModel:
    """Odometry drift: each step between consecutive panoramas (in the earlier one's frame) gets independent
    zero-mean Gaussian noise, sigma = ``translation_fraction`` x the step's length on x and on y, and
    ``yaw_sigma_deg`` on the yaw; the errors accumulate along the tour.

    ``min_translation_sigma_m`` is used by the pose graph only, so that a step of (almost) no length does not
    become an infinitely certain factor; it does not change the noise drawn.
    """

    translation_fraction: float = 0.10
    yaw_sigma_deg: float = 2.0
    min_translation_sigma_m: float = 0.02

    def __post_init__(self) -> None:
        if not (math.isfinite(self.translation_fraction) and self.translation_fraction >= 0):
            raise ValueError(f"drift: translation_fraction must be >= 0, got {self.translation_fraction}")
        if not (math.isfinite(self.yaw_sigma_deg) and self.yaw_sigma_deg >= 0):
            raise ValueError(f"drift: yaw_sigma_deg must be >= 0, got {self.yaw_sigma_deg}")
        if not (math.isfinite(self.min_translation_sigma_m) and self.min_translation_sigma_m > 0):
            raise ValueError(f"drift: min_translation_sigma_m must be > 0, got {self.min_translation_sigma_m}")

    def step_sigmas(self, step: np.ndarray) -> np.ndarray:
        """Sigmas (x, y, yaw) of one odometry step (x, y, yaw) as the pose graph uses them."""
        length = float(np.hypot(step[0], step[1]))
        s_t = max(self.translation_fraction * length, self.min_translation_sigma_m)
        # a zero yaw sigma would make the factor singular; a hundredth of a degree is "exact"
        s_yaw = max(math.radians(self.yaw_sigma_deg), math.radians(0.01))
        return np.array([s_t, s_t, s_yaw])


def drift_poses(true_poses: np.ndarray, model: DriftModel, seed: int) -> np.ndarray:
    """Drifted guesses of poses (N, 3) given in capture order: the first is kept, every later step
    between consecutive true poses gets the model's noise, and the noisy steps are chained."""
    true_poses = np.asarray(true_poses, np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    out = np.zeros_like(true_poses)
    if not len(true_poses):
        return out
    out[0] = true_poses[0]
    for k in range(1, len(true_poses)):
        step = pose2d.compose(pose2d.invert(true_poses[k - 1]), true_poses[k])
        s_t = model.translation_fraction * float(np.hypot(step[0], step[1]))
        noise = rng.normal(0.0, 1.0, 3) * np.array([s_t, s_t, math.radians(model.yaw_sigma_deg)])
        out[k] = pose2d.compose(out[k - 1], pose2d.add_delta(step, noise))
    return out


# ------------------------------------------------------------------------------------------------ tour JSONL


def _number(obj: Any, key: str, where: str) -> float:
    if not isinstance(obj, dict) or key not in obj:
        raise ValueError(f"{where}: missing field '{key}'")
    return cli_io.finite_number(obj[key], f"{where}: '{key}'")


def _pose(obj: Any, field_name: str) -> np.ndarray:
    if not isinstance(obj, dict):
        raise ValueError(f"'{field_name}' must be an object {{x, y, yaw}}")
    return np.array([_number(obj, k, field_name) for k in ("x", "y", "yaw")])


def _parse_line(obj: Any, folder: Path) -> Tuple[TourPano, Optional[np.ndarray]]:
    if not isinstance(obj, dict):
        raise ValueError("a line must be a JSON object")
    pid = obj.get("id")
    if not isinstance(pid, str) or not pid:
        raise ValueError("missing field 'id' (a non-empty string)")
    image = obj.get("image")
    if not isinstance(image, str) or not image:
        raise ValueError(f"id {pid!r}: missing field 'image' (a path)")
    if "pose_guess" not in obj:
        raise ValueError(f"id {pid!r}: no 'pose_guess': every panorama needs a guessed pose")
    guess = _pose(obj["pose_guess"], "pose_guess")
    h = _number(obj, "camera_height", f"id {pid!r}")
    if not 0.0 < h <= MAX_CAMERA_HEIGHT_M:
        raise ValueError(f"id {pid!r}: camera_height must be in (0, {MAX_CAMERA_HEIGHT_M:g}] m, got {h:g}")
    true = _pose(obj["pose_true"], "pose_true") if obj.get("pose_true") is not None else None
    room, poly = None, None
    if obj.get("room_true") is not None:
        rt = obj["room_true"]
        if not isinstance(rt, dict) or not isinstance(rt.get("id"), str):
            raise ValueError(f"id {pid!r}: 'room_true' must be {{\"id\": str, \"polygon\": [[x, y], ...]}}")
        room = rt["id"]
        if rt.get("polygon") is not None:
            poly = ccw(as_polygon_array(rt["polygon"], "room_true.polygon"))
            if len(poly) < 3:
                raise ValueError(f"id {pid!r}: room_true.polygon needs at least 3 vertices")
    path = Path(image) if Path(image).is_absolute() else folder / image
    if not path.is_file():
        raise ValueError(f"id {pid!r}: image not found: {path}")
    pano = TourPano(pid, path, guess, h, true, room, poly)
    return pano, poly


def read_tour_jsonl(path: Path | str) -> Tour:
    """A tour JSONL file (CONVENTIONS 8). A bad line (bad JSON, a missing field or guess, a missing image, a
    repeated id) is skipped with a message naming the line; the other lines make the tour."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"tour file not found: {path}") from None
    tour = Tour([], str(path))
    seen = set()
    for n, raw in enumerate(cli_io.split_jsonl(data), 1):
        where = f"{path.name} line {n}"
        try:
            text = cli_io.decode_line(raw)
            if not text.strip():
                raise ValueError("empty line")
            pano, poly = _parse_line(cli_io.loads_line(text), path.parent)
            if pano.id in seen:
                raise ValueError(f"id {pano.id!r} repeats an earlier line")
        except ValueError as exc:
            tour.skipped.append(f"{where}: {exc}")
            continue
        seen.add(pano.id)
        tour.panos.append(pano)
        if pano.room_true is not None and poly is not None:
            tour.rooms_true.setdefault(pano.room_true, poly)  # the first line that draws a room owns it
    return tour


# ------------------------------------------------------------------------------------------------ ZInD tour


def _pano_number(pano_id: str) -> Tuple[int, str]:
    m = re.search(r"(\d+)$", pano_id)
    return (int(m.group(1)) if m else 1 << 30, pano_id)


def read_zind_tour(folder: Path | str, drift: DriftModel = DriftModel(), seed: int = 0,
                   floor: Optional[str] = None) -> Tour:
    """One floor of a ZInD tour (default: its first floor) as a Tour.

    Capture order is ZInD's pano number. The map frame is the pano frame (CONVENTIONS 1, metres) of the
    first panorama in capture order; true poses come from ``floor_plan_transformation`` through
    ``zind_frames.zind_relative_pose``, true rooms from each panorama's ``layout_complete``. Guesses are
    :func:`drift_poses` of the true poses with ``drift`` and ``seed``. A panorama whose image is missing is
    skipped with a message.
    """
    folder = Path(folder)
    panos, skipped = parse_tour(folder)
    tour = Tour([], str(folder))
    # parse_tour lists panoramas without layout_visible too (it says so); only unreadable entries are lost
    tour.skipped.extend(s for s in skipped if "bad entry" in s)
    floors = sorted({p.floor for p in panos}, key=_pano_number)
    if not floors:
        raise ValueError(f"ZInD tour {folder}: no panoramas")
    if floor is None:
        floor = floors[0]
    elif floor not in floors:
        raise ValueError(f"ZInD tour {folder}: no floor {floor!r} (has {floors})")
    chosen = sorted((p for p in panos if p.floor == floor), key=lambda p: _pano_number(p.pano))
    kept = []
    for p in chosen:
        if not (p.tour / p.image_path).is_file():
            tour.skipped.append(f"{folder.name}/{p.image_path}: image not found")
            continue
        kept.append(p)
    if not kept:
        raise ValueError(f"ZInD tour {folder}: no panorama of {floor} has its image")
    ref = kept[0]
    ref_mpu = zind_frames.metres_per_unit(ref.transform, ref.meters_per_coordinate)
    if ref_mpu is None:
        raise ValueError(f"ZInD tour {folder}: {floor} has no scale_meters_per_coordinate, so no metric map")
    truths = []
    for p in kept:
        rel = zind_frames.zind_relative_pose(ref.transform, p.transform)
        truths.append(np.array([rel[0] * ref_mpu, rel[1] * ref_mpu, rel[2]]))
    guesses = drift_poses(np.array(truths), drift, seed)
    for p, true, guess in zip(kept, truths, guesses):
        mpu = zind_frames.metres_per_unit(p.transform, p.meters_per_coordinate)
        footprint = None
        if p.layout_complete is not None and len(p.layout_complete) >= 3:
            own = ccw(zind_frames.zind_local_to_pano(p.layout_complete)) * mpu
            footprint = ccw(pose2d.apply(true, own))
            tour.rooms_true.setdefault(p.complete_room, footprint)
        tour.panos.append(TourPano(p.stem, p.tour / p.image_path, guess, float(mpu), true, p.complete_room, footprint))
    return tour


def read_tour(path: Path | str, drift: DriftModel = DriftModel(), seed: int = 0,
              floor: Optional[str] = None) -> Tour:
    """A ZInD tour folder (holding zind_data.json) or a tour JSONL file."""
    path = Path(path)
    if path.is_dir():
        if not (path / "zind_data.json").is_file():
            raise ValueError(f"{path} is a folder without zind_data.json: give a ZInD tour folder or a tour JSONL")
        return read_zind_tour(path, drift, seed, floor)
    return read_tour_jsonl(path)


def pano_index(tour: Tour) -> Dict[str, int]:
    return {p.id: i for i, p in enumerate(tour.panos)}


def relative_guess(tour: Tour, a: int, b: int) -> np.ndarray:
    """The guessed pose of panorama b in panorama a's frame (CONVENTIONS 3)."""
    return pose2d.compose(pose2d.invert(tour.panos[a].pose_guess), tour.panos[b].pose_guess)


__all__: Sequence[str] = ("TourPano", "Tour", "DriftModel", "drift_poses", "read_tour_jsonl", "read_zind_tour",
                          "read_tour", "relative_guess", "pano_index")
