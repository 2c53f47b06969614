"""The unlabeled pairs an adaptation run reads: a pairs JSONL (CONVENTIONS 7) or a tour (CONVENTIONS 8,
or a ZInD tour folder), through the project's own readers.

- pairs JSONL: the lines ``psmnet-infer`` reads, parsed by ``infer_cli.parse_line``;
- tour: ``floorplan.tour.read_tour``, pairs chosen by ``floorplan.pairs.select_pairs``, each pair's guess
  the relative pose of the two panoramas' guesses (``tour.relative_guess``);
- a rosbag2 folder or file (the topics ``psmnet-replay`` reads): its pairs as ``psmnet_ros.replay.iter_bag_pairs``
  synchronises and checks them (needs ``rosbags``, imported only for a bag).

Images are decoded once (``image_decode``), resized to the model's input (``inference.prepare_panorama``)
and kept as uint8. A bad line or image costs only itself: it is skipped with a message naming it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..cli_io import decode_line, loads_line, split_jsonl
from ..floorplan.pairs import PairingConfig, select_pairs
from ..floorplan.tour import read_tour, relative_guess
from ..image_decode import DEFAULT_MAX_PIXELS, ImageDecodeError, read_image_file
from ..inference import MAX_POSE_TRANSLATION_M, prepare_panorama, validate_pose, wall_direction
from ..pose.manhattan import relative_yaw_candidates
from ..infer_cli import LineError, parse_line

BAG_MESSAGE = ("{path}: reading a rosbag2 needs the ROS side of the package (psmnet_ros and rosbags: "
               "pip install rosbags); or write the pairs as a pairs JSONL (docs/conventions.md, section 7)")


class AdaptInputError(ValueError):
    """Input an adaptation run cannot use at all; the message names the file and the reason."""


@dataclass
class UnlabeledPair:
    """One pair without labels: images at the model's input size (3, H, 2H) uint8, the guessed pose of B in A
    in camera heights (CONVENTIONS 3) and metres per camera height. ``pose_true`` (camera heights) only when
    the source knows it, for reports; the losses never read it."""

    id: str
    anchor: torch.Tensor
    secondary: torch.Tensor
    pose_guess: np.ndarray
    camera_height: float
    pose_true: Optional[np.ndarray] = None
    # the yaws that line up the wall lines of both images (inference.line_yaw_from_images), from the images as
    # read, before resizing, as the estimator takes them; None: an image without a clear wall direction
    line_candidates: Optional[np.ndarray] = None


@dataclass
class UnlabeledSet:
    pairs: List[UnlabeledPair]
    source: str
    kind: str  # "pairs", "tour" or "bag"
    skipped: List[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.pairs)

    def batch(self, indices: Sequence[int]) -> Dict[str, torch.Tensor]:
        """Stacked float images in [0, 1] and guesses (N, 3) of the pairs at ``indices``."""
        ps = [self.pairs[i] for i in indices]
        return {
            "anchor": torch.stack([p.anchor for p in ps]).float().div_(255.0),
            "secondary": torch.stack([p.secondary for p in ps]).float().div_(255.0),
            "pose_guess": torch.as_tensor(np.stack([p.pose_guess for p in ps]), dtype=torch.float32),
        }


def is_bag(path: Path) -> bool:
    """A rosbag2 folder (metadata.yaml) or a bag file (.mcap, .db3)."""
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or path.suffix in (".mcap", ".db3")


def _prepared(rgb: np.ndarray, height: int, what: str) -> Tuple[torch.Tensor, Any]:
    """The model-size uint8 image (3, H, 2H) and the wall direction of the image as given."""
    t = prepare_panorama(rgb, height, what)
    # prepare_panorama divided a uint8 image by 255: exact
    return t.mul(255.0).round_().to(torch.uint8), wall_direction(np.asarray(rgb))


def _image(path: Path, height: int, what: str, max_pixels: int) -> Tuple[torch.Tensor, Any]:
    return _prepared(read_image_file(path, max_pixels, what), height, what)


def read_pairs_jsonl(path: Path, height: int, max_pixels: int = DEFAULT_MAX_PIXELS,
                     max_translation_m: float = MAX_POSE_TRANSLATION_M) -> UnlabeledSet:
    """The pairs of a pairs JSONL (CONVENTIONS 7), each line parsed as psmnet-infer parses it."""
    out = UnlabeledSet([], str(path), "pairs")
    base = path.resolve().parent
    for k, raw in enumerate(split_jsonl(path.read_bytes())):
        where = f"{path.name} line {k + 1}"
        try:
            text = decode_line(raw)
            if not text.strip():
                raise LineError("empty line")
            pid, rec = parse_line(text, base)
            pose, h = validate_pose(rec["pose"], rec["camera_height"], max_translation_m)
            a, da = _image(rec["paths"]["anchor_image"], height, "anchor_image", max_pixels)
            b, db = _image(rec["paths"]["secondary_image"], height, "secondary_image", max_pixels)
        except (LineError, ImageDecodeError, ValueError, OSError) as exc:
            out.skipped.append(f"{where} skipped: {exc}")
            continue
        out.pairs.append(UnlabeledPair(str(pid), a, b, np.array([pose[0] / h, pose[1] / h, pose[2]]), h,
                                       line_candidates=relative_yaw_candidates(da, db)))
    return out


def read_bag_pairs(path: Path, height: int, max_pixels: int = DEFAULT_MAX_PIXELS,
                   max_translation_m: float = MAX_POSE_TRANSLATION_M) -> UnlabeledSet:
    """The pairs of a rosbag2 with the topics psmnet-replay reads (its default topics, its camera-height rule:
    the bag's ground-truth sidecar, else 1.6 m)."""
    try:
        from psmnet_ros.replay import ReplayError, ReplayOptions, iter_bag_pairs
    except ImportError as exc:
        raise AdaptInputError(BAG_MESSAGE.format(path=path) + f" ({exc})") from None
    out = UnlabeledSet([], str(path), "bag")
    counts: Dict[str, int] = {}
    try:
        for bp in iter_bag_pairs(path, ReplayOptions(progress=False), counts):
            try:
                pose, h = validate_pose(bp.guess, bp.camera_height, max_translation_m)
                big = max(bp.anchor_rgb.shape[0] * bp.anchor_rgb.shape[1], bp.secondary_rgb.shape[0] * bp.secondary_rgb.shape[1])
                if big > max_pixels:
                    raise ValueError(f"image of {big} pixels exceeds the limit of {max_pixels}")
                a, da = _prepared(bp.anchor_rgb, height, "anchor image")
                b, db = _prepared(bp.secondary_rgb, height, "secondary image")
            except ValueError as exc:
                out.skipped.append(f"{path.name} {bp.pair_id} skipped: {exc}")
                continue
            out.pairs.append(UnlabeledPair(bp.pair_id, a, b, np.array([pose[0] / h, pose[1] / h, pose[2]]), h,
                                           line_candidates=relative_yaw_candidates(da, db)))
    except ReplayError as exc:
        raise AdaptInputError(str(exc)) from None
    out.skipped.extend(f"{path.name}: {n} message(s) or triple(s) skipped ({kind})" for kind, n in counts.items())
    return out


def _zind_half_stems(folder: Path, half: str) -> set:
    """Ids (pano stems) of the panoramas of one fixed half of a ZInD tour (datasets.zind_split)."""
    from ..datasets.zind import index_tours
    from ..datasets.zind_split import HALVES, assign_rooms

    if half not in HALVES:
        raise AdaptInputError(f"--zind-half must be one of {HALVES}, got {half!r}")
    pairs = index_tours([folder]).pairs
    half_of = assign_rooms(pairs)
    return {p.stem for pr in pairs for p in (pr.a, pr.b) if half_of[(p.tour_id, p.floor, p.partial_room)] == half}


def read_tour_pairs(path: Path, height: int, pairing: PairingConfig = PairingConfig(), seed: int = 0,
                    zind_half: Optional[str] = None, max_pixels: int = DEFAULT_MAX_PIXELS) -> UnlabeledSet:
    """The pairs ``select_pairs`` chooses in a tour; ``zind_half`` (a ZInD tour folder only) keeps the pairs
    whose two panoramas are both in that fixed half (``datasets.zind_split``)."""
    tour = read_tour(path, seed=seed)
    out = UnlabeledSet([], str(path), "tour", list(tour.skipped))
    keep = None
    if zind_half is not None:
        if not path.is_dir():
            raise AdaptInputError(f"{path}: --zind-half needs a ZInD tour folder")
        keep = _zind_half_stems(path, zind_half)
    images: Dict[int, Optional[Tuple[torch.Tensor, Any]]] = {}

    def image(i: int) -> Optional[Tuple[torch.Tensor, Any]]:
        if i not in images:
            p = tour.panos[i]
            try:
                images[i] = _image(p.image, height, f"image of {p.id}", max_pixels)
            except (ImageDecodeError, ValueError, OSError) as exc:
                out.skipped.append(f"panorama {p.id} skipped: {exc}")
                images[i] = None
        return images[i]

    for a, b in select_pairs(tour, pairing):
        pa, pb = tour.panos[a], tour.panos[b]
        if keep is not None and not (pa.id in keep and pb.id in keep):
            continue
        ia, ib = image(a), image(b)
        if ia is None or ib is None:
            continue
        (ia, da), (ib, db) = ia, ib
        h = float(pa.camera_height)
        g = relative_guess(tour, a, b)
        true = None
        if pa.pose_true is not None and pb.pose_true is not None:
            from ..geometry import pose2d

            t = pose2d.compose(pose2d.invert(pa.pose_true), pb.pose_true)
            true = np.array([t[0] / h, t[1] / h, t[2]])
        out.pairs.append(UnlabeledPair(f"{pa.id}/{pb.id}", ia, ib, np.array([g[0] / h, g[1] / h, g[2]]), h, true,
                                       relative_yaw_candidates(da, db)))
    return out


def _jsonl_kind(path: Path) -> str:
    """"pairs" (lines with anchor_image) or "tour" (lines with image), from the first line that parses."""
    for raw in split_jsonl(path.read_bytes()):
        try:
            rec = loads_line(decode_line(raw))
        except ValueError:
            continue
        if isinstance(rec, dict):
            if "anchor_image" in rec or "secondary_image" in rec:
                return "pairs"
            if "image" in rec:
                return "tour"
    raise AdaptInputError(f"{path}: no line is a pair (anchor_image, secondary_image: CONVENTIONS 7) "
                          "or a tour panorama (image: CONVENTIONS 8)")


def read_input(path: Path | str, height: int, pairing: PairingConfig = PairingConfig(), seed: int = 0,
               zind_half: Optional[str] = None, max_pixels: int = DEFAULT_MAX_PIXELS) -> UnlabeledSet:
    """Whatever INPUT is: a pairs JSONL, a tour JSONL, a ZInD tour folder or a rosbag2 (AdaptInputError for a
    missing path, or an input that holds no usable pair)."""
    path = Path(path)
    if not path.exists():
        raise AdaptInputError(f"input {path} does not exist")
    if is_bag(path):
        if zind_half is not None:
            raise AdaptInputError(f"{path}: --zind-half needs a ZInD tour folder, not a bag")
        data = read_bag_pairs(path, height, max_pixels)
        if not data.pairs:
            raise AdaptInputError(f"{path}: no usable pair ({'; '.join(data.skipped[:3]) or 'no synchronised triple'})")
        return data
    if path.is_dir():
        if not (path / "zind_data.json").is_file():
            raise AdaptInputError(f"{path} is a folder without zind_data.json (nor a rosbag2 metadata.yaml): give a "
                                  "pairs JSONL, a tour JSONL or a ZInD tour folder")
        kind = "tour"
    else:
        kind = _jsonl_kind(path)
    if kind == "pairs":
        if zind_half is not None:
            raise AdaptInputError(f"{path}: --zind-half needs a ZInD tour folder, not a pairs JSONL")
        data = read_pairs_jsonl(path, height, max_pixels)
    else:
        try:
            data = read_tour_pairs(path, height, pairing, seed, zind_half, max_pixels)
        except AdaptInputError:
            raise
        except ValueError as exc:
            raise AdaptInputError(str(exc)) from None
    if not data.pairs:
        why = "; ".join(data.skipped[:3]) or ("no two panoramas are close enough to pair" if kind == "tour" else "empty")
        raise AdaptInputError(f"{path}: no usable pair ({why})")
    return data


__all__: Tuple[str, ...] = ("AdaptInputError", "UnlabeledPair", "UnlabeledSet", "read_input", "read_pairs_jsonl",
                            "read_tour_pairs", "read_bag_pairs", "is_bag", "BAG_MESSAGE")
