"""Registration variants on the estimator's own inputs: the pose error each AlignConfig gives.

    python scripts/sweep_registration.py --data runs/val_128_v6 --data ../shared/data/zind_sample_000 \
        --cache runs/registration_inputs --variant "three-dof:fix_yaw=False,yaw_offsets_deg=(-3.0,0.0,3.0),max_change_yaw_deg=6.0" \
        --variant "translation only:"

Each set's pairs go once through the shipped models as the estimator runs them by default (the single
views with their mirrored pass, SP2, the yaw from the wall lines), with the noisy guesses of psmnet-eval
(same seed rule); the start pose and the blended floor logits the registration aligns are cached in
--cache, so variants are compared on the same inputs without running the networks again. A variant is
``NAME:FIELD=VALUE,...`` over the configuration of the line-yaw pairs (``AlignConfig()`` with
``inference.LINE_YAW_ALIGN``); pairs without a line yaw keep ``AlignConfig()`` with the same fields, the yaw
free; with ``--boundary-snap on`` the boundaries are placed on the source images' edges as the estimator's
option places them.
Printed per set (and per part of a ZInD tour): median and mean translation error (m), median
rotation error (deg) and the share of pairs whose registration was reliable. Pose only: the layouts'
IoU comes from psmnet-eval.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import hashlib
import sys
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from psmnet_core.estimator_options import EstimatorOptions  # noqa: E402
from psmnet_core.pose.pose_align import AlignConfig, align_pose  # noqa: E402

WEIGHTS = Path(__file__).resolve().parents[1] / "psmnet_core" / "weights"
FIELDS = {f.name for f in dataclasses.fields(AlignConfig)}


def parse_variant(text: str) -> Tuple[str, Dict[str, object]]:
    """``NAME:FIELD=VALUE,...`` -> (name, overrides); values are Python literals (tuples in brackets)."""
    name, sep, rest = text.partition(":")
    if not sep or not name.strip():
        raise ValueError(f"--variant {text!r}: expected NAME:FIELD=VALUE,... (the fields may be empty)")
    out: Dict[str, object] = {}
    # split on commas outside brackets
    parts, depth, cur = [], 0, ""
    for ch in rest:
        depth += ch in "(["
        depth -= ch in ")]"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    for item in (p.strip() for p in parts):
        if not item:
            continue
        field, eq, value = item.partition("=")
        if not eq or field.strip() not in FIELDS:
            raise ValueError(f"--variant {name}: {item!r} is not FIELD=VALUE with a field of AlignConfig ({', '.join(sorted(FIELDS))})")
        try:
            out[field.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError) as exc:
            raise ValueError(f"--variant {name}: the value of {field.strip()} ({value.strip()!r}) is not a Python literal") from exc
    return name.strip(), out


def cache_file(cache: Path, data: str) -> Path:
    key = hashlib.sha1(str(Path(data).resolve()).encode()).hexdigest()[:10]
    return cache / f"{Path(data).name}_{key}.npz"


def build_inputs(data: str, threads: int) -> Dict[str, np.ndarray]:
    """Per pair: true pose, guess, camera height, the start pose, whether the line yaw was used and the
    blended equirect floor logits of both views (the registration's inputs), as the estimator makes them."""
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from psmnet_core.datasets import build_dataset, collate_pairs, detect_kind
    from psmnet_core.estimator_options import EstimatorOptions
    from psmnet_core.experiments import evaluate as E
    from psmnet_core.inference import registration_logits, run_stages

    torch.set_num_threads(threads)
    opts = EstimatorOptions()
    model = E.load_model(str(WEIGHTS / "psmnet_default.pt"), "cpu", single_view=False)
    sv = E.SingleViewUnionPredictor(E.load_model(str(WEIGHTS / "single_view_default.pt"), "cpu", single_view=True), "cpu")
    kind = detect_kind(data)
    ds = build_dataset({"kind": kind, "path": data, "root": data}, model.cfg.equi_height, model.cfg.grid, augment=None)
    lines = E.source_lines(ds)
    positions = E.base_positions(ds)
    rec: Dict[str, list] = {k: [] for k in ("id", "true", "guess", "h", "start", "line_yaw", "logits_a", "logits_b")}
    index = 0
    loader = DataLoader(ds, batch_size=4, shuffle=False, num_workers=0, collate_fn=collate_pairs)
    for batch in tqdm(loader, desc=Path(data).name, dynamic_ncols=True, file=sys.stderr):
        n = batch["anchor"].shape[0]
        true = batch["pose_true"].double().numpy()
        hs = [float(h) for h in batch["camera_height"]]
        guess = np.stack([E.noisy_guess(true[i], hs[i], positions[index + i], 0) for i in range(n)])
        index += n
        with torch.inference_mode():
            views = sv.view_outputs(batch, opts.mirror_tta)
            equi = tuple(torch.stack([v[k] for v in views]) for k in (2, 3))
            cand = [lines(k) for k in batch["id"]] if lines is not None else None
            out, _ = run_stages(model, batch["anchor"], batch["secondary"], torch.as_tensor(guess, dtype=torch.float32),
                                "sp2", yaw_from_lines=opts.yaw_from_lines, line_candidates=cand)
            la, lb = registration_logits(out["stage"], equi, opts.single_view_blend)
        rec["id"] += list(batch["id"])
        rec["true"] += list(true)
        rec["guess"] += list(guess)
        rec["h"] += hs
        rec["start"] += list(out["pose"].double().numpy())
        rec["line_yaw"] += list(out["line_yaw"])
        rec["logits_a"] += list(la[:, 0].float().numpy())
        rec["logits_b"] += list(lb[:, 0].float().numpy())
    return {k: np.asarray(v) for k, v in rec.items()}


def evaluate_variant(d: Dict[str, np.ndarray], overrides: Dict[str, object], edges=None) -> Dict[str, np.ndarray]:
    """Per pair translation error (m), rotation error (deg) and reliability of one variant. ``edges``: pair id ->
    both images' edge maps (the boundaries placed on them, as the estimator's ``boundary_snap``), or None."""
    from psmnet_core.datasets.augment import units_per_metre_at
    from psmnet_core.geometry import pose2d
    from psmnet_core.inference import LINE_YAW_ALIGN

    narrow = dataclasses.replace(AlignConfig(), **{**LINE_YAW_ALIGN, **overrides})
    free = dataclasses.replace(AlignConfig(), **{**overrides, "fix_yaw": False})
    prob = lambda x: 1.0 / (1.0 + np.exp(-x.astype(np.float64)))
    t, r, rel = [], [], []
    for i in range(len(d["h"])):
        res = align_pose(prob(d["logits_a"][i]), prob(d["logits_b"][i]), d["start"][i],
                         narrow if d["line_yaw"][i] else free, edges=None if edges is None else edges(str(d["id"][i])))
        pose = res.pose if res.reliable else d["start"][i]
        te, re = pose2d.pose_error(pose, d["true"][i])
        t.append(te / units_per_metre_at(float(d["h"][i])))
        r.append(re)
        rel.append(res.reliable)
    return {"t": np.array(t), "r": np.array(r), "reliable": np.array(rel)}


def edges_of(data: str):
    """Pair id -> the edge maps of its source images (``evaluate.source_edges``), each pair's made once for
    every variant, or None for data that keep no images of their own."""
    from functools import lru_cache

    from psmnet_core.datasets import build_dataset, detect_kind
    from psmnet_core.experiments.evaluate import source_edges
    from psmnet_core.geometry.topdown import TopDownGrid

    edges = source_edges(build_dataset({"kind": detect_kind(data), "path": data, "root": data}, 128,
                                       TopDownGrid(128, 160.0)))
    return None if edges is None else lru_cache(maxsize=None)(edges)


def parts_of(data: str) -> Optional[Dict[str, List[int]]]:
    """The tour's fixed parts (psmnet_core.datasets.zind_split) by pair position, for a ZInD tour."""
    from psmnet_core.datasets import build_dataset, detect_kind
    from psmnet_core.datasets.zind_split import split_pairs
    from psmnet_core.geometry.topdown import TopDownGrid

    if detect_kind(data) != "zind":
        return None
    ds = build_dataset({"kind": "zind", "path": data, "root": data}, 128, TopDownGrid(128, 160.0))
    return split_pairs(ds.pairs)


def summary(e: Dict[str, np.ndarray], idx=None) -> str:
    sel = slice(None) if idx is None else np.asarray(idx)
    t, r, rel = e["t"][sel], e["r"][sel], e["reliable"][sel]
    return f"{np.median(t):.3f} m (mean {t.mean():.3f}), {np.median(r):.2f} deg, reliable {rel.mean():.2f}"


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", action="append", required=True, help="a pair set or ZInD tour (repeatable)")
    ap.add_argument("--cache", required=True, type=Path, help="folder for the cached registration inputs")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:FIELD=VALUE,...",
                    help="an AlignConfig variant (repeatable; default: the shipped line-yaw configuration)")
    ap.add_argument("--num-threads", type=int, default=1)
    ap.add_argument("--boundary-snap", choices=("on", "off"), default="on" if EstimatorOptions().boundary_snap else "off",
                    help="the boundaries placed on the source images' edges, as the estimator's option (default as "
                         "in the estimator)")
    args = ap.parse_args(argv)
    try:
        variants = [parse_variant(v) for v in args.variant] or [("shipped", {})]
    except ValueError as exc:
        print(f"sweep_registration: {exc}", file=sys.stderr)
        return 2
    args.cache.mkdir(parents=True, exist_ok=True)
    for data in args.data:
        if not Path(data).exists():
            print(f"sweep_registration: --data {data}: no such file or folder; skipped", file=sys.stderr)
            continue
        f = cache_file(args.cache, data)
        if f.is_file():
            d = dict(np.load(f))
        else:
            d = build_inputs(data, args.num_threads)
            tmp = f.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, **d)
            tmp.replace(f)  # atomic: an interrupted run leaves no half-written cache
        parts = parts_of(data)
        edges = edges_of(data) if args.boundary_snap == "on" else None
        print(f"## {data} ({len(d['h'])} pairs)")
        for name, overrides in variants:
            e = evaluate_variant(d, overrides, edges)
            print(f"  {name}: {summary(e)}")
            for p, idx in (parts or {}).items():
                print(f"    {p}: {summary(e, idx)}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
