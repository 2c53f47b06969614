"""Synthetic pairs: rendered on the fly, cached to disk, or read back from ``psmnet-synth`` sets.

Seeds are disjoint by purpose: training renders seeds >= 10_000_000 (sample g of
the run uses ``base_seed + g``, i.e. item i of epoch e uses base_seed + e * N + i),
validation sets use 1_000_000.. and test sets 2_000_000.. (:data:`SEEDS`).
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import cv2
import numpy as np

from ..atomic_io import atomic_write_bytes
from ..geometry.topdown import TopDownGrid
from .augment import AugmentConfig
from .base import PairDataset
from .common import PairRecord, as_polygon_array, ccw, resize_equirect

SEEDS = {"train": 10_000_000, "val": 1_000_000, "test": 2_000_000}
VIRTUAL_LENGTH = 1_000_000_000  # the on-the-fly stream never repeats within a run


def _synth_config(d: Optional[Mapping[str, Any]]):
    from ..synth import SynthConfig

    if d is None:
        return None
    if isinstance(d, SynthConfig):
        return d
    if hasattr(SynthConfig, "from_dict"):
        return SynthConfig.from_dict(dict(d))
    return SynthConfig(**dict(d))


def synth_pair_to_record(pair: Any, pair_id: Optional[str] = None) -> PairRecord:
    """A ``SynthPair`` (metres) as a record in camera-height units."""
    h = float(pair.camera_height)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"synthetic pair {getattr(pair, 'seed', '?')}: camera height {h} is not positive")
    pose = np.asarray(pair.pose, dtype=np.float64)
    return PairRecord(
        id=pair_id or f"synth_{int(pair.seed)}",
        anchor_rgb=np.asarray(pair.anchor_rgb),
        secondary_rgb=np.asarray(pair.secondary_rgb),
        pose=np.array([pose[0] / h, pose[1] / h, pose[2]]),
        layout_anchor=ccw(as_polygon_array(pair.layout_anchor) / h),
        layout_secondary=ccw(as_polygon_array(pair.layout_secondary) / h),
        joint_layout=ccw(as_polygon_array(pair.joint_layout) / h),
        camera_height=h,
        ceiling_height=float(pair.ceiling_height) / h,
        overlap=float(pair.overlap),
        covisibility=float(pair.covisibility),
    )


class SyntheticPairDataset(PairDataset):
    """Pairs rendered on the fly: index i renders seed ``base_seed + i`` at the dataset's size."""

    def __init__(
        self,
        height: int,
        grid: TopDownGrid,
        base_seed: int = SEEDS["train"],
        length: int = VIRTUAL_LENGTH,
        synth: Optional[Mapping[str, Any]] = None,
        augment: Optional[AugmentConfig] = None,
        seed: int = 0,
    ):
        super().__init__(height, grid, augment, seed)
        self.base_seed = int(base_seed)
        self.length = int(length)
        self.synth_config = _synth_config(synth)

    def __len__(self) -> int:
        return self.length

    def record(self, index: int) -> PairRecord:
        from ..synth import make_pair

        pair = make_pair(self.base_seed + int(index), width=2 * self.height, config=self.synth_config)
        return synth_pair_to_record(pair)


# ---- cache of pre-rendered pairs (npz per pair, JPEG-encoded images) --------------------------------

CACHE_FORMAT = "psmnet-pair-cache-1"


def _encode_jpeg(rgb: np.ndarray, quality: int = 92) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.reshape(-1)


def _decode_jpeg(buf: np.ndarray, where: str) -> np.ndarray:
    img = cv2.imdecode(np.asarray(buf, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{where}: image bytes do not decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_cached_record(path: Path, rec: PairRecord) -> None:
    """One record as an npz (atomic)."""
    buf = io.BytesIO()
    np.savez(
        buf,
        format=np.array(CACHE_FORMAT),
        id=np.array(rec.id),
        anchor_jpg=_encode_jpeg(rec.anchor_rgb),
        secondary_jpg=_encode_jpeg(rec.secondary_rgb),
        pose=np.asarray(rec.pose, np.float64),
        layout_anchor=np.asarray(rec.layout_anchor, np.float64),
        layout_secondary=np.asarray(rec.layout_secondary, np.float64),
        joint_layout=np.asarray(rec.joint_layout, np.float64),
        scalars=np.array([rec.camera_height, rec.ceiling_height, rec.overlap, rec.covisibility], np.float64),
    )
    atomic_write_bytes(path, buf.getvalue())


def read_cached_record(path: Path) -> PairRecord:
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != CACHE_FORMAT:
                raise ValueError(f"{path}: not a {CACHE_FORMAT} file")
            s = z["scalars"]
            return PairRecord(
                id=str(z["id"]),
                anchor_rgb=_decode_jpeg(z["anchor_jpg"], str(path)),
                secondary_rgb=_decode_jpeg(z["secondary_jpg"], str(path)),
                pose=z["pose"].copy(),
                layout_anchor=z["layout_anchor"].copy(),
                layout_secondary=z["layout_secondary"].copy(),
                joint_layout=z["joint_layout"].copy(),
                camera_height=float(s[0]),
                ceiling_height=float(s[1]),
                overlap=float(s[2]),
                covisibility=float(s[3]),
            )
    except (KeyError, OSError, ValueError) as exc:
        raise ValueError(f"pair cache file {path}: unreadable ({exc})") from None


def cache_path(folder: Path, seed: int) -> Path:
    return Path(folder) / f"pair_{int(seed):09d}.npz"


def _at_most(rgb: np.ndarray, height: int) -> np.ndarray:
    """A panorama reduced to ``height`` rows when it is larger, else as it is."""
    return resize_equirect(rgb, height) if rgb.shape[0] > height else rgb


class CachedPairDataset(PairDataset):
    """Pre-rendered pairs read from a cache folder (``pair_*.npz``), in file-name order."""

    def __init__(self, folder: Path | str, height: int, grid: TopDownGrid, augment: Optional[AugmentConfig] = None,
                 seed: int = 0, limit: Optional[int] = None):
        super().__init__(height, grid, augment, seed)
        self.folder = Path(folder)
        files = sorted(self.folder.glob("pair_*.npz"))
        if not files:
            raise FileNotFoundError(f"pair cache: no pair_*.npz files in {self.folder} (render them with "
                                    f"python -m psmnet_core.datasets.cache)")
        self.files = files[: limit] if limit else files

    def __len__(self) -> int:
        return len(self.files)

    def source_ids(self) -> List[str]:
        """The pairs' ids, in index order (for ``source_images`` by id)."""
        out = []
        for f in self.files:
            with np.load(f) as z:
                out.append(str(z["id"]))
        return out

    def source_images(self, index: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
        """Anchor and secondary panorama of pair ``index`` as rendered, reduced to ``height`` rows when larger."""
        rec = read_cached_record(self.files[index])
        return _at_most(rec.anchor_rgb, height), _at_most(rec.secondary_rgb, height)

    def record(self, index: int) -> PairRecord:
        rec = read_cached_record(self.files[index])
        rec.anchor_rgb = resize_equirect(rec.anchor_rgb, self.height)
        rec.secondary_rgb = resize_equirect(rec.secondary_rgb, self.height)
        return rec


# ---- fixed sets written by psmnet-synth --format jsonl -----------------------------------------------


def _read_jsonl(path: Path) -> List[Dict[str, Any]]:
    out = []
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path} line {n}: not valid JSON ({exc})") from None
    return out


def _pose_of(d: Any, where: str) -> np.ndarray:
    if isinstance(d, Mapping):
        return np.array([float(d["x"]), float(d["y"]), float(d["yaw"])])
    arr = np.asarray(d, dtype=np.float64).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"{where}: pose must be {{x, y, yaw}} or [x, y, yaw]")
    return arr


class SyntheticSetDataset(PairDataset):
    """A fixed synthetic set on disk (``psmnet-synth --format jsonl``), read through its ground-truth JSONL.

    ``ground_truth.jsonl`` holds one pair per line in metres (``pose``, ``camera_height``,
    ``ceiling_height``, ``joint_layout``, ``layout_anchor``, ``layout_secondary_in_secondary``,
    ``overlap``, ``covisibility``); the image paths come from the same line when it has
    them, else from ``pairs.jsonl`` (the inference input) by id. A ZInD-format synthetic
    tour's ``synth_pairs.jsonl`` reads the same way. Records convert to camera-height units.
    """

    TRUTH_NAMES = ("ground_truth.jsonl", "synth_pairs.jsonl")

    def __init__(self, folder: Path | str, height: int, grid: TopDownGrid, augment: Optional[AugmentConfig] = None,
                 seed: int = 0, limit: Optional[int] = None):
        super().__init__(height, grid, augment, seed)
        self.folder = Path(folder)
        self.truth_file = next((self.folder / n for n in self.TRUTH_NAMES if (self.folder / n).is_file()), None)
        if self.truth_file is None:
            raise FileNotFoundError(
                f"synthetic set: none of {list(self.TRUTH_NAMES)} in {self.folder} (make one with psmnet-synth --format jsonl)"
            )
        rows = _read_jsonl(self.truth_file)
        self.rows = rows[:limit] if limit else rows
        if not self.rows:
            raise ValueError(f"synthetic set: {self.truth_file} has no pairs")
        self.images: Dict[str, Dict[str, Any]] = {}
        inputs = self.folder / "pairs.jsonl"
        if inputs.is_file():
            self.images = {str(r.get("id")): r for r in _read_jsonl(inputs)}

    def __len__(self) -> int:
        return len(self.rows)

    def _path(self, p: str) -> Path:
        q = Path(p)
        return q if q.is_absolute() else self.truth_file.parent / q

    def _source(self, d: Mapping[str, Any], key: str) -> np.ndarray:
        """The image of ``key`` (RGB uint8) as stored."""
        rel = d.get(key) or self.images.get(str(d.get("id")), {}).get(key)
        if rel is None:
            raise ValueError(f"no {key} on the line nor in pairs.jsonl")
        img = cv2.imread(str(self._path(rel)), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"cannot read {key} {self._path(rel)}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def _image(self, d: Mapping[str, Any], key: str, where: str) -> np.ndarray:
        return resize_equirect(self._source(d, key), self.height)

    def source_ids(self) -> List[str]:
        """The pairs' ids, in index order (for ``source_images`` by id)."""
        return [str(d.get("id", i)) for i, d in enumerate(self.rows)]

    def source_images(self, index: int, height: int) -> Tuple[np.ndarray, np.ndarray]:
        """Anchor and secondary panorama of pair ``index`` from their files, reduced to ``height`` rows when larger."""
        d = self.rows[index]
        return tuple(_at_most(self._source(d, key), height) for key in ("anchor_image", "secondary_image"))

    def record(self, index: int) -> PairRecord:
        d = self.rows[index]
        where = f"{self.truth_file} pair {d.get('id', index)}"
        try:
            h = float(d["camera_height"])
            if not (math.isfinite(h) and h > 0):
                raise ValueError(f"camera_height {h} is not positive")
            pose = _pose_of(d["pose"], where)
            lay_a = as_polygon_array(d["layout_anchor"], f"{where} layout_anchor")
            lay_b = as_polygon_array(d.get("layout_secondary_in_secondary", d.get("layout_secondary")),
                                     f"{where} layout_secondary_in_secondary")
            joint = as_polygon_array(d["joint_layout"], f"{where} joint_layout")
            rec = PairRecord(
                id=str(d.get("id", index)),
                anchor_rgb=self._image(d, "anchor_image", where),
                secondary_rgb=self._image(d, "secondary_image", where),
                pose=np.array([pose[0] / h, pose[1] / h, pose[2]]),
                layout_anchor=ccw(lay_a / h),
                layout_secondary=ccw(lay_b / h),
                joint_layout=ccw(joint / h),
                camera_height=h,
                ceiling_height=float(d.get("ceiling_height", float("nan"))) / h,
                overlap=float(d.get("overlap", float("nan"))),
                covisibility=float(d.get("covisibility", float("nan"))),
            )
            if "pose_guess" in d:
                g = _pose_of(d["pose_guess"], where)
                rec.extra["file_pose_guess"] = np.array([g[0] / h, g[1] / h, g[2]])
            return rec
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None
