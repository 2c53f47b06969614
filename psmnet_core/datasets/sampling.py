"""Which samples each training step reads, as a pure function of the step index.

Sample ``g`` of the run (g = step * global_batch + k) maps to dataset index
``perm_e[g mod N]`` with ``e = g div N`` and ``perm_e`` a permutation seeded by
(seed, e), so the data order needs no iterator state: resuming at step s, or
splitting a step across processes (rank r takes its contiguous share of the k),
reads exactly the samples an uninterrupted single-process run would.
"""
from __future__ import annotations

import functools
from typing import Iterator, List, Optional, Tuple

import numpy as np
from torch.utils.data import Sampler


@functools.lru_cache(maxsize=4)
def _permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch, 7919]).permutation(n)


def sample_key(g: int, length: int, seed: int, shuffle: bool = True) -> Tuple[int, int]:
    """(dataset index, sample key) of global sample ``g``; the key seeds the sample's augmentation."""
    if length <= 0:
        raise ValueError("the training dataset is empty")
    epoch, pos = divmod(int(g), int(length))
    index = int(_permutation(int(length), int(seed), epoch)[pos]) if shuffle else pos
    return index, int(g)


def rank_slice(global_batch: int, world_size: int, rank: int) -> range:
    """The positions k in [0, global_batch) that process ``rank`` handles."""
    if global_batch % world_size:
        raise ValueError(f"batch size {global_batch} is not divisible by the number of processes {world_size}")
    per = global_batch // world_size
    return range(rank * per, (rank + 1) * per)


class StepBatchSampler(Sampler[List[Tuple[int, int]]]):
    """Yields, for each step from ``start_step`` to ``steps``, this process's micro-batches of keys."""

    def __init__(
        self,
        length: int,
        global_batch: int,
        start_step: int,
        steps: int,
        seed: int,
        world_size: int = 1,
        rank: int = 0,
        micro_batches: int = 1,
        shuffle: bool = True,
    ):
        self.length, self.global_batch = int(length), int(global_batch)
        self.start_step, self.steps = int(start_step), int(steps)
        self.seed, self.shuffle = int(seed), shuffle
        self.positions = list(rank_slice(self.global_batch, world_size, rank))
        if len(self.positions) % micro_batches:
            raise ValueError(
                f"per-process batch {len(self.positions)} is not divisible into {micro_batches} micro-batches"
            )
        self.micro_batches = int(micro_batches)

    def __len__(self) -> int:
        return max(0, self.steps - self.start_step) * self.micro_batches

    def keys_for_step(self, step: int) -> List[List[Tuple[int, int]]]:
        keys = [sample_key(step * self.global_batch + k, self.length, self.seed, self.shuffle) for k in self.positions]
        m = len(keys) // self.micro_batches
        return [keys[i * m:(i + 1) * m] for i in range(self.micro_batches)]

    def __iter__(self) -> Iterator[List[Tuple[int, int]]]:
        for step in range(self.start_step, self.steps):
            yield from self.keys_for_step(step)


def limited(length: int, limit: Optional[int]) -> int:
    return length if not limit else min(length, int(limit))
