"""Pair datasets for training and evaluation (synthetic, ZInD tours, Zillow pair files).

Every source yields the same item: a dict with tensors ``anchor``, ``secondary``
(3, H, W) in [0, 1], ``pose_guess``, ``pose_true`` (3,) in camera-height units,
``equi_mask_anchor``, ``equi_mask_secondary`` (1, H, W), ``topdown_mask``
(1, S, S) of the joint layout, and metadata (``joint_layout``, ``layout_anchor``,
``layout_secondary`` in camera-height units, ``camera_height`` in metres per unit,
``ceiling_height`` in units, ``overlap``, ``covisibility``, ``id``);
:func:`collate_pairs` stacks the tensors and keeps metadata as lists.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional

from ..geometry.topdown import TopDownGrid
from .augment import AugmentConfig
from .base import PairDataset
from .common import PairRecord, collate_pairs, equirect_floor_mask, overlap_group, record_to_item

__all__ = [
    "AugmentConfig",
    "PairDataset",
    "PairRecord",
    "build_dataset",
    "collate_pairs",
    "detect_kind",
    "equirect_floor_mask",
    "overlap_group",
    "record_to_item",
]

KINDS = ("toy", "synthetic", "synthetic_set", "cache", "zind", "pair_files")


def detect_kind(path: Path | str) -> str:
    """What a data folder holds: a synthetic set, a pair cache, a ZInD tour (or folder of tours), or pair files."""
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"data folder {p} not found")
    from .synthetic import SyntheticSetDataset

    # a ZInD-format synthetic tour has both zind_data.json and synth_pairs.jsonl: read it as ZInD
    if (p / "zind_data.json").is_file() or any((d / "zind_data.json").is_file() for d in p.iterdir() if d.is_dir()):
        return "zind"
    if any((p / n).is_file() for n in SyntheticSetDataset.TRUTH_NAMES):
        return "synthetic_set"
    if next(p.glob("pair_*.npz"), None) is not None:
        return "cache"
    if next(p.glob("home_*.json"), None) is not None:
        return "pair_files"
    raise ValueError(
        f"data folder {p}: not a synthetic set (ground_truth.jsonl), pair cache (pair_*.npz), "
        "ZInD tour (zind_data.json) or folder of pair files (home_*.json)"
    )


def build_dataset(
    spec: Mapping[str, Any],
    height: int,
    grid: TopDownGrid,
    augment: Optional[AugmentConfig] = None,
    seed: int = 0,
) -> PairDataset:
    """A dataset from a config mapping: ``kind`` plus that kind's options (see docs/training.md)."""
    spec = dict(spec)
    kind = spec.pop("kind", None) or detect_kind(spec.get("path", ""))
    limit = spec.pop("limit", None)
    if kind == "synthetic":
        from .synthetic import SEEDS, VIRTUAL_LENGTH, SyntheticPairDataset

        return SyntheticPairDataset(
            height, grid, base_seed=int(spec.pop("base_seed", SEEDS["train"])),
            length=int(limit or spec.pop("length", VIRTUAL_LENGTH)), synth=spec.pop("synth", None),
            augment=augment, seed=seed,
        )
    if kind == "toy":
        from .toy import ToyPairDataset

        return ToyPairDataset(height, grid, length=min(int(limit or 10**9), int(spec.pop("length", 64))),
                              base_seed=int(spec.pop("base_seed", 0)), augment=augment, seed=seed)
    if kind == "synthetic_set":
        from .synthetic import SyntheticSetDataset

        return SyntheticSetDataset(spec["path"], height, grid, augment=augment, seed=seed, limit=limit)
    if kind == "cache":
        from .synthetic import CachedPairDataset

        return CachedPairDataset(spec["path"], height, grid, augment=augment, seed=seed, limit=limit)
    if kind == "zind":
        from .zind import ZindPairDataset

        return ZindPairDataset(spec.get("root", spec.get("path")), height, grid, split=spec.get("split"),
                               augment=augment, seed=seed)
    if kind == "pair_files":
        from .pair_files import PairFileDataset

        return PairFileDataset(spec["path"], spec.get("zind_root", spec["path"]), height, grid,
                               augment=augment, seed=seed)
    raise ValueError(f"data kind '{kind}' unknown; expected one of {KINDS}")
