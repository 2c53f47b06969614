"""The one Dataset shape every pair source shares: records in, augmented tensor items out."""
from __future__ import annotations

from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
from torch.utils.data import Dataset

from ..geometry.topdown import TopDownGrid
from .augment import AugmentConfig, augment_record
from .common import PairRecord, record_to_item

Key = Union[int, Tuple[int, int]]


class PairDataset(Dataset):
    """Base class: subclasses implement ``__len__`` and ``record(index)``.

    An item is asked for either by a plain index (no augmentation randomness
    beyond the index) or by ``(index, sample_key)``: the training sampler passes
    the global sample number as ``sample_key`` so that the augmentation of every
    sample follows from the step index alone (exact resume, same data on any
    number of processes).
    """

    def __init__(self, height: int, grid: TopDownGrid, augment: Optional[AugmentConfig] = None, seed: int = 0):
        if height <= 0 or height % 2:
            raise ValueError(f"panorama height must be a positive even number, got {height}")
        self.height = int(height)
        self.grid = grid
        self.augment = augment
        self.seed = int(seed)

    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def record(self, index: int) -> PairRecord:  # pragma: no cover - abstract
        raise NotImplementedError

    def _split_key(self, key: Key) -> Tuple[int, int]:
        if isinstance(key, tuple):
            return int(key[0]), int(key[1])
        return int(key), int(key)

    def __getitem__(self, key: Key) -> Dict[str, Any]:
        index, sample_key = self._split_key(key)
        if not 0 <= index < len(self):
            raise IndexError(f"{type(self).__name__}: index {index} out of range (length {len(self)})")
        rec = self.record(index)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, sample_key])
            rec = augment_record(rec, self.augment, rng)
        return record_to_item(rec, self.grid, self.height)
