"""psmnet-synth: write synthetic panorama pairs as batch-inference JSONL or as a ZInD-format tour."""
from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
from typing import List, Optional

import yaml
from tqdm import tqdm

from ..cli_io import OutputPathError, check_writable_dir, float_in, int_in, refuse_inputs
from .config import SynthConfig
from .export import JsonlWriter, ZindWriter
from .pair import make_pair


def _render(job):
    seed, width, cfg = job
    try:
        return seed, make_pair(seed, width, cfg), None
    except Exception as e:  # reported by the caller, which goes on with the next seed
        return seed, None, f"{type(e).__name__}: {e}"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="psmnet-synth", description=__doc__)
    p.add_argument("--out", required=True,
                   help="output folder (created if missing; one that already holds a set is refused)")
    p.add_argument("--pairs", type=int_in(1, 10_000_000), required=True,
                   help="number of pairs; pair i uses seed SEED + i")
    p.add_argument("--seed", type=int_in(0, 2 ** 63 - 1), default=0)
    p.add_argument("--width", type=int_in(16, 16384), default=1024,
                   help="panorama width in pixels, even (height = width / 2)")
    p.add_argument("--format", choices=("jsonl", "zind"), default="jsonl")
    p.add_argument("--pose-noise-m", type=float_in(0.0, 100.0), default=1.0,
                   help="largest translation error of the pose guess, metres in [0, 100]")
    p.add_argument("--pose-noise-deg", type=float_in(0.0, 180.0), default=40.0,
                   help="largest rotation error of the pose guess, degrees in [0, 180]")
    p.add_argument("--jpeg-quality", type=int_in(1, 100), default=95)
    p.add_argument("--config", help="YAML file with SynthConfig fields")
    p.add_argument("--workers", type=int_in(1, 256), default=1,
                   help="processes rendering in parallel (output order is kept)")
    return p


# what a set written by psmnet-synth holds (either format): a folder with any of them already holds a set
SET_FILES = ("pairs.jsonl", "ground_truth.jsonl", "images", "zind_data.json", "synth_pairs.jsonl", "panos")


def check_output_folder(out: str, config: Optional[str]) -> None:
    """The output folder holds no earlier set (never overwritten), is not the config, and can be written."""
    refuse_inputs([("--out", out)], [config] if config else [])
    check_writable_dir("--out", out)
    found = [name for name in SET_FILES if os.path.exists(os.path.join(out, name))]
    if found:
        raise OutputPathError(f"--out {out} already holds a synthetic set ({', '.join(found)}); "
                              "choose a new folder (sets are never overwritten)")


def main(argv: Optional[List[str]] = None) -> int:
    args = _parser().parse_args(argv)
    try:
        check_output_folder(args.out, args.config)
    except OutputPathError as e:
        print(f"psmnet-synth: error: {e}", file=sys.stderr)
        return 2
    if args.width % 2:
        print(f"psmnet-synth: --width must be an even number >= 16, got {args.width}", file=sys.stderr)
        return 2
    cfg = SynthConfig()
    if args.config:
        try:
            with open(args.config) as f:
                cfg = SynthConfig.from_dict(yaml.safe_load(f) or {})
        except (OSError, ValueError, TypeError, yaml.YAMLError) as e:
            print(f"psmnet-synth: bad config {args.config}: {e}", file=sys.stderr)
            return 2
    writer_cls = JsonlWriter if args.format == "jsonl" else ZindWriter
    writer = writer_cls(args.out, args.pose_noise_m, args.pose_noise_deg, args.jpeg_quality)
    failed = 0
    jobs = [(args.seed + i, args.width, cfg) for i in range(args.pairs)]
    pool = multiprocessing.get_context("spawn").Pool(args.workers) if args.workers > 1 else None
    try:
        results = pool.imap(_render, jobs) if pool else map(_render, jobs)
        for seed, pair, err in tqdm(results, total=len(jobs), desc="psmnet-synth", unit="pair"):
            try:
                if err is None:
                    writer.add(pair)
            except OSError as e:
                err = f"{type(e).__name__}: {e}"
            if err is not None:  # one bad scene must not stop a long export
                failed += 1
                tqdm.write(f"psmnet-synth: seed {seed} failed and was skipped: {err}")
    finally:
        if pool:
            pool.close()
            pool.join()
    writer.close()
    print(f"psmnet-synth: wrote {args.pairs - failed} pairs ({args.format}) to {args.out}"
          + (f"; {failed} failed" if failed else ""))
    return 0 if failed < args.pairs else 1


if __name__ == "__main__":
    sys.exit(main())
