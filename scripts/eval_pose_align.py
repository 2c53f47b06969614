"""Measure the geometric pose refinement (psmnet_core.pose.pose_align) before / after, per overlap stratum.

    python scripts/eval_pose_align.py --mode synth-gt --pairs 150 --width 256 --width 512
    python scripts/eval_pose_align.py --mode synth-model --pairs 100 --checkpoint runs/psmnet_default/last.pt
    python scripts/eval_pose_align.py --mode zind --checkpoint runs/psmnet_default/last.pt

synth-gt:    ground-truth floor masks (made from the scene geometry, no rendering), paper noise.
synth-model: the model's sigmoid(equi_logits_*) on rendered pairs; SP2's pose is the start.
zind:        the shared real ZInD tour: masks from layout_visible (an upper bound) and, with a
             checkpoint, the model's predictions. Evaluation only.
--probs-cache FILE.npz (synth-model) keeps the model's outputs, so that registration variants
(--set, or a changed pose_align) are compared on the same inputs without running the model again.
Seeds start at --seed-offset (default 900000, away from training seeds). Pose noise: uniform rotation
up to 40 deg, translation up to 1 m (psmnet_core.synth.export.pose_guess).
"""
from __future__ import annotations

import argparse
import ast
import io
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from psmnet_core.geometry import pose2d  # noqa: E402
from psmnet_core.pose.pose_align import AlignConfig, align_pose  # noqa: E402
from psmnet_core.synth.export import pose_guess  # noqa: E402
from psmnet_core.synth.visibility import floor_mask_among_walls  # noqa: E402


def synth_gt_masks(seed: int, width: int):
    """Ground-truth floor masks of a synthetic pair from its geometry (the renderer's floor_mask, no pixels)."""
    from psmnet_core.synth.scene import sample_pair_geometry

    geo = sample_pair_geometry(seed)
    h = geo.scene.camera_height
    walls = geo.scene.walls / h
    ma = floor_mask_among_walls(geo.pose_a[:2] / h, geo.pose_a[2], walls, width)
    mb = floor_mask_among_walls(geo.pose_b[:2] / h, geo.pose_b[2], walls, width)
    return ma, mb, geo.pose, h, geo.stratum


def _errors(pred_units: np.ndarray, true_units: np.ndarray, h: float):
    t, r = pose2d.pose_error(np.asarray(pred_units), np.asarray(true_units))
    return float(t) * h, float(r)


class Table:
    """Rows of (stratum, before t/r, after t/r, reliable) -> a printed summary."""

    def __init__(self, title: str):
        self.title = title
        self.rows: List[dict] = []

    def add(self, stratum: str, before, after, reliable: bool, ms: float, raw=None):
        self.rows.append(dict(stratum=stratum, bt=before[0], br=before[1], at=after[0], ar=after[1],
                              rel=reliable, ms=ms, rt=(raw or after)[0], rr=(raw or after)[1]))

    def print(self) -> None:
        print(f"\n## {self.title}")
        print("| stratum | n | before t (m) | before rot (deg) | after t (m) | after rot (deg) | improved | reliable "
              "| t <= before/2 | rot <= before/2 | ms/pair |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        groups: Dict[str, List[dict]] = {}
        for r in self.rows:
            groups.setdefault(r["stratum"], []).append(r)
        order = [s for s in ("high", "medium", "low") if s in groups] + sorted(set(groups) - {"high", "medium", "low"})
        for name, rows in [(s, groups[s]) for s in order] + [("all", self.rows)]:
            a = {k: np.array([r[k] for r in rows], dtype=float) for k in ("bt", "br", "at", "ar", "ms")}
            rel = np.array([r["rel"] for r in rows])
            improved = (a["at"] < a["bt"]) & (a["ar"] < a["br"])
            print(f"| {name} | {len(rows)} | {np.median(a['bt']):.3f} | {np.median(a['br']):.1f} | {np.median(a['at']):.3f} "
                  f"| {np.median(a['ar']):.1f} | {improved.mean():.2f} | {rel.mean():.2f} "
                  f"| {(a['at'] <= a['bt'] / 2).mean():.2f} | {(a['ar'] <= a['br'] / 2).mean():.2f} | {np.median(a['ms']):.1f} |")
        sys.stdout.flush()


def _timed_align(pa, pb, init, cfg):
    t0 = time.perf_counter()
    res = align_pose(pa, pb, init, cfg)
    return res, (time.perf_counter() - t0) * 1e3


def run_synth_gt(args, cfg: AlignConfig) -> None:
    from tqdm import tqdm

    for width in args.width:
        tab = Table(f"synthetic, ground-truth floor masks {width // 2}x{width}, {args.pairs} pairs")
        for k in tqdm(range(args.pairs), desc=f"gt {width}", file=sys.stderr, disable=not args.progress):
            seed = args.seed_offset + k
            ma, mb, pose, h, stratum = synth_gt_masks(seed, width)
            guess = pose_guess(seed, pose)
            true_u = np.array([pose[0] / h, pose[1] / h, pose[2]])
            init_u = np.array([guess[0] / h, guess[1] / h, guess[2]])
            res, ms = _timed_align(ma.astype(np.float32), mb.astype(np.float32), init_u, cfg)
            tab.add(stratum, _errors(init_u, true_u, h), _errors(res.pose, true_u, h), res.reliable, ms)
        tab.print()


def _load_model(checkpoint: str):
    import torch

    from psmnet_core.checkpoint import build_model_from_checkpoint, load_checkpoint

    torch.set_num_threads(1)
    tmp_dir = tempfile.mkdtemp(prefix="pose_align_ckpt_")
    try:
        tmp = Path(tmp_dir) / "model.pt"
        shutil.copyfile(checkpoint, tmp)  # never read a checkpoint that a training run may replace
        ckpt = load_checkpoint(tmp)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    model = build_model_from_checkpoint(ckpt).eval()
    print(f"checkpoint {checkpoint}: step {ckpt.metadata.get('step', ckpt.metadata.get('steps', '?'))}")
    return model


def _run_model(model, rgb_a, rgb_b, init_u):
    import torch

    from psmnet_core.inference import prepare_panorama

    hgt = model.cfg.equi_height
    a = prepare_panorama(rgb_a, hgt)[None]
    b = prepare_panorama(rgb_b, hgt)[None]
    with torch.inference_mode():  # the registration needs only the pose stage's floor maps and SP2's pose
        stage = model.pose_stage(a, b, torch.tensor(init_u[None], dtype=torch.float32))
    pa = torch.sigmoid(stage.equi_logits_anchor[0, 0]).numpy()
    pb = torch.sigmoid(stage.equi_logits_secondary[0, 0]).numpy()
    return pa, pb, stage.pose[0].double().numpy()


def run_synth_model(args, cfg: AlignConfig) -> None:
    from tqdm import tqdm

    from psmnet_core.synth import make_pair

    cache = _load_probs(args.probs_cache) if args.probs_cache else None
    if cache is not None and int(cache["seed_offset"]) != args.seed_offset:
        raise SystemExit(f"--probs-cache {args.probs_cache} was made with --seed-offset {int(cache['seed_offset'])}, "
                         f"not {args.seed_offset}")
    if cache is not None and str(cache["checkpoint"]) != str(args.checkpoint):
        raise SystemExit(f"--probs-cache {args.probs_cache} holds the outputs of {cache['checkpoint']}, "
                         f"not of {args.checkpoint}")
    if cache is not None and len(cache["sp2"]) < args.pairs:
        raise SystemExit(f"--probs-cache {args.probs_cache} holds {len(cache['sp2'])} pairs, asked for {args.pairs}")
    model = _load_model(args.checkpoint) if cache is None else None
    width = 2 * model.cfg.equi_height if model is not None else int(cache["width"])
    saved: Dict[str, list] = {k: [] for k in ("pa", "pb", "sp2")}
    t_sp2 = Table(f"synthetic, model SP2 only, {args.pairs} pairs")
    t_al = Table(f"synthetic, model floor probabilities, align from SP2 (falls back), {args.pairs} pairs")
    t_gu = Table(f"synthetic, model floor probabilities, align from the guess, {args.pairs} pairs")
    for k in tqdm(range(args.pairs), desc="model", file=sys.stderr, disable=not args.progress):
        seed = args.seed_offset + k
        pair = make_pair(seed, width=width)
        h = pair.camera_height
        guess = pose_guess(seed, pair.pose)
        true_u = np.array([pair.pose[0] / h, pair.pose[1] / h, pair.pose[2]])
        init_u = np.array([guess[0] / h, guess[1] / h, guess[2]])
        if cache is not None:
            pa, pb, sp2 = cache["pa"][k].astype(np.float32), cache["pb"][k].astype(np.float32), cache["sp2"][k]
        else:
            pa, pb, sp2 = _run_model(model, pair.anchor_rgb, pair.secondary_rgb, init_u)
            for key, v in (("pa", pa), ("pb", pb), ("sp2", sp2)):
                saved[key].append(v)
        before = _errors(init_u, true_u, h)
        t_sp2.add(pair.stratum, before, _errors(sp2, true_u, h), True, 0.0)
        res, ms = _timed_align(pa, pb, sp2, cfg)
        t_al.add(pair.stratum, before, _errors(res.pose, true_u, h), res.reliable, ms)
        res, ms = _timed_align(pa, pb, init_u, cfg)
        t_gu.add(pair.stratum, before, _errors(res.pose, true_u, h), res.reliable, ms)
    if args.probs_cache and cache is None:
        from psmnet_core.atomic_io import atomic_write_bytes

        buf = io.BytesIO()
        np.savez_compressed(buf, width=width, seed_offset=args.seed_offset, checkpoint=str(args.checkpoint),
                            **{k: np.stack(v) for k, v in saved.items()})
        atomic_write_bytes(args.probs_cache, buf.getvalue())
        print(f"wrote the model's floor probabilities and SP2 poses of {args.pairs} pairs to {args.probs_cache}")
    for t in (t_sp2, t_al, t_gu):
        t.print()


def _load_probs(path: str) -> Optional[Dict[str, np.ndarray]]:
    """A --probs-cache file of an earlier run, or None when it does not exist yet."""
    if not Path(path).is_file():
        return None
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    print(f"model floor probabilities from {path} ({len(data['sp2'])} pairs, seed offset {int(data['seed_offset'])})")
    return data


def _polygon_mask(layout: np.ndarray, width: int) -> np.ndarray:
    seg = np.concatenate([layout, np.roll(layout, -1, 0)], 1)
    return floor_mask_among_walls(np.zeros(2), 0.0, seg, width)


def run_zind(args, cfg: AlignConfig) -> None:
    from psmnet_core.datasets.zind import index_tours, load_pano_image, pair_geometry
    from psmnet_core.geometry import zind_frames
    from psmnet_core.synth.scene import stratum_of
    from psmnet_core.datasets.zind import spatial_overlap

    idx = index_tours([Path(args.zind)])
    model = _load_model(args.checkpoint) if args.checkpoint else None
    width = 2 * model.cfg.equi_height if model is not None else args.width[0]
    tabs = {"gt": Table(f"ZInD sample, layout_visible floor masks {width // 2}x{width}, {len(idx.pairs)} pairs")}
    if model is not None:
        tabs["sp2"] = Table(f"ZInD sample, model SP2 only, {len(idx.pairs)} pairs")
        tabs["model"] = Table(f"ZInD sample, model floor probabilities, align from SP2, {len(idx.pairs)} pairs")
    cache: Dict[str, np.ndarray] = {}

    def image(p):
        if p.image_path not in cache:
            cache[p.image_path] = load_pano_image(p, width // 2)
        return cache[p.image_path]

    for k, pair in enumerate(idx.pairs):
        g = pair_geometry(pair)
        h = g["camera_height"]
        if not math.isfinite(h):
            continue
        true_u = g["pose"]
        guess = pose_guess(args.seed_offset + k, true_u * np.array([h, h, 1.0]))
        init_u = np.array([guess[0] / h, guess[1] / h, guess[2]])
        lay_b_own = zind_frames.zind_local_to_pano(pair.b.layout_visible)  # B's own camera heights
        ma = _polygon_mask(g["layout_anchor"], width)
        mb = _polygon_mask(lay_b_own, width)
        stratum = stratum_of(spatial_overlap(g["layout_anchor"], g["layout_secondary_in_anchor"]))
        before = _errors(init_u, true_u, h)
        res, ms = _timed_align(ma.astype(np.float32), mb.astype(np.float32), init_u, cfg)
        tabs["gt"].add(stratum, before, _errors(res.pose, true_u, h), res.reliable, ms)
        if model is not None:
            pa, pb, sp2 = _run_model(model, image(pair.a), image(pair.b), init_u)
            tabs["sp2"].add(stratum, before, _errors(sp2, true_u, h), True, 0.0)
            res, ms = _timed_align(pa, pb, sp2, cfg)
            tabs["model"].add(stratum, before, _errors(res.pose, true_u, h), res.reliable, ms)
    for t in tabs.values():
        t.print()


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=("synth-gt", "synth-model", "zind"), required=True)
    ap.add_argument("--pairs", type=int, default=150)
    ap.add_argument("--width", type=int, action="append", help="equirect width for synth-gt (repeatable)")
    ap.add_argument("--seed-offset", type=int, default=900000)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--zind", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "zind_sample_000"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override an AlignConfig field (Python literal), e.g. --set translation_offsets=0.0")
    ap.add_argument("--probs-cache", default=None, metavar="NPZ",
                    help="synth-model: save the model's floor probabilities and SP2 poses here, or reuse them when "
                         "the file exists (same --seed-offset), to compare registration variants on the same inputs")
    ap.add_argument("--no-progress", dest="progress", action="store_false")
    args = ap.parse_args(argv)
    args.width = args.width or [256]
    if args.mode == "synth-model" and not args.checkpoint:
        ap.error("--mode synth-model needs --checkpoint")
    cfg = AlignConfig()
    for item in args.set:
        key, _, value = item.partition("=")
        if not hasattr(cfg, key):
            ap.error(f"--set {item}: AlignConfig has no field {key!r}")
        setattr(cfg, key, ast.literal_eval(value))
    {"synth-gt": run_synth_gt, "synth-model": run_synth_model, "zind": run_zind}[args.mode](args, cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
