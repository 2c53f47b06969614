"""Pre-render synthetic training pairs into a cache folder (one ``pair_<seed>.npz`` per pair).

    python -m psmnet_core.datasets.cache --out runs/cache_128 --pairs 3000 --height 128 --workers 2

Training from the cache (data kind ``cache``) costs no rendering per step; the
augmentations (swap, mirror, yaw rolls, pose noise, photometric) make each pair
look different every epoch. Existing files are kept, so an interrupted run
resumes; a bad seed is reported and skipped.
"""
from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import List, Optional, Tuple

from .synthetic import SEEDS, cache_path, synth_pair_to_record, write_cached_record


def _render_one(args: Tuple[str, int, int]) -> Tuple[int, Optional[str]]:
    folder, seed, height = args
    try:
        import torch

        torch.set_num_threads(1)
        from ..synth import make_pair

        rec = synth_pair_to_record(make_pair(seed, width=2 * height))
        write_cached_record(cache_path(Path(folder), seed), rec)
        return seed, None
    except Exception as exc:  # noqa: BLE001 - one bad scene must not stop the batch
        return seed, f"{type(exc).__name__}: {exc}"


def render_cache(folder: Path, pairs: int, base_seed: int, height: int, workers: int = 1, progress: bool = True) -> List[str]:
    """Render the missing pairs of seeds base_seed .. base_seed + pairs - 1; returns the errors."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    todo = [(str(folder), base_seed + i, height) for i in range(pairs) if not cache_path(folder, base_seed + i).is_file()]
    errors: List[str] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=pairs, initial=pairs - len(todo), desc="render", dynamic_ncols=True)
    results = map(_render_one, todo) if workers <= 1 else ProcessPoolExecutor(workers).map(_render_one, todo, chunksize=4)
    for seed, err in results:
        if err:
            errors.append(f"seed {seed}: {err}")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return errors


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description="Pre-render synthetic training pairs into a cache folder.")
    p.add_argument("--out", required=True)
    p.add_argument("--pairs", type=int, required=True)
    p.add_argument("--seed", type=int, default=SEEDS["train"], help="first seed (training seeds start at 10_000_000)")
    p.add_argument("--height", type=int, default=128, help="panorama height (width = 2 x height)")
    p.add_argument("--workers", type=int, default=1)
    a = p.parse_args(argv)
    errors = render_cache(Path(a.out), a.pairs, a.seed, a.height, a.workers)
    for e in errors:
        print(f"render failed: {e}", file=sys.stderr)
    print(f"{a.pairs - len(errors)} pairs in {a.out} ({len(errors)} failed)")
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
