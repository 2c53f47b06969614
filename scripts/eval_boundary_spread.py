"""How well the disagreement of the registration's boundary members predicts its errors, and the covariance it gives.

    python scripts/eval_boundary_spread.py --data runs/val_128_v6 --data runs/test_synth \
        --data ../shared/data/zind_sample_000 --cache runs/registration_inputs

The registration aligns the boundaries of a blend of PSMNet's equirect floor logits and the single-view
model's (its plain and mirrored passes averaged; docs/results.md). Per pair of each set (the inputs
``scripts/sweep_registration.py`` caches in --cache, made first if missing), the three members are computed
once more and cached beside them. Printed per set:

- per column of every anchor panorama, the spread of the members' log boundary ranges
  (``pose_align.boundary_spread``) against the error of the blend's boundary (|log| of its range over the
  true visible layout's), by spread quantile, and their rank correlation;
- the squared Mahalanobis error of the reliable line-yaw registrations' translation under their covariance,
  without the spread and with it (``AlignConfig.spread_weight``; ``spread_covariance_scale`` as configured): the
  median (2 dof: 1.39) and the shares beyond 9 and 16. The registered poses are the same either way.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sweep_registration import WEIGHTS, build_inputs, cache_file  # noqa: E402

from psmnet_core.inference import LINE_YAW_ALIGN  # noqa: E402
from psmnet_core.pose.pose_align import AlignConfig, align_pose, boundary_spread, extract_boundary  # noqa: E402

MEMBERS = ("psm_a", "psm_b", "sv0_a", "sv1_a", "sv0_b", "sv1_b")


def _prob(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x.astype(np.float64)))


def build_members(data: str, ids: np.ndarray, threads: int) -> Dict[str, np.ndarray]:
    """Per pair (in the inputs' order): PSMNet's equirect floor logits of both views and the single-view model's
    plain and mirrored (turned back) passes; the layouts' true visible floor masks of the anchors."""
    import torch
    from torch.utils.data import DataLoader

    from psmnet_core.datasets import build_dataset, collate_pairs, detect_kind
    from psmnet_core.experiments import evaluate as E
    from psmnet_core.layout.mirror import mirror_panoramas, unmirror_equirect

    torch.set_num_threads(threads)
    model = E.load_model(str(WEIGHTS / "psmnet_default.pt"), "cpu", single_view=False)
    sv = E.load_model(str(WEIGHTS / "single_view_default.pt"), "cpu", single_view=True)
    ds = build_dataset({"kind": detect_kind(data), "path": data, "root": data}, model.cfg.equi_height,
                       model.cfg.grid, augment=None)
    out: Dict[str, list] = {k: [] for k in MEMBERS + ("true_mask_a",)}
    seen: List[str] = []
    for batch in DataLoader(ds, batch_size=4, shuffle=False, num_workers=0, collate_fn=collate_pairs):
        a, b = batch["anchor"], batch["secondary"]
        n = a.shape[0]
        with torch.inference_mode():
            stage = model.pose_stage(a, b, torch.zeros(n, 3))  # the equirect logits do not depend on the pose
            o = sv(torch.cat([a, b, mirror_panoramas(a), mirror_panoramas(b)], 0))["equi_logits_anchor"]
            m = unmirror_equirect(o[2 * n:])
        out["psm_a"] += list(stage.equi_logits_anchor[:, 0].numpy())
        out["psm_b"] += list(stage.equi_logits_secondary[:, 0].numpy())
        out["sv0_a"] += list(o[:n, 0].numpy())
        out["sv0_b"] += list(o[n:2 * n, 0].numpy())
        out["sv1_a"] += list(m[:n, 0].numpy())
        out["sv1_b"] += list(m[n:, 0].numpy())
        out["true_mask_a"] += list(batch["equi_mask_anchor"][:, 0].numpy())
        seen += list(batch["id"])
    if list(seen) != list(ids):
        raise SystemExit(f"{data}: the pairs are not those of the cached registration inputs; delete the cache")
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def column_table(d: Dict[str, np.ndarray], m: Dict[str, np.ndarray]) -> str:
    cfg = AlignConfig()
    spread, err = [], []
    for i in range(len(d["h"])):
        members = [_prob(m[k][i]) for k in ("psm_a", "sv0_a", "sv1_a")]
        blend = extract_boundary(_prob(d["logits_a"][i]), cfg).free_range
        truth = extract_boundary(m["true_mask_a"][i].astype(np.float64), cfg).free_range
        s = boundary_spread(members, cfg)
        ok = np.isfinite(blend) & np.isfinite(truth)
        spread.append(s[ok])
        err.append(np.abs(np.log(blend[ok] / truth[ok])))
    s, e = np.concatenate(spread), np.concatenate(err)
    rank = lambda x: np.argsort(np.argsort(x))
    rho = float(np.corrcoef(rank(s), rank(e))[0, 1])
    edges = np.quantile(s, [0.0, 0.5, 0.75, 0.9, 0.95, 1.0])
    cells = []
    for lo, hi, name in zip(edges[:-1], edges[1:], ("0-50 %", "50-75 %", "75-90 %", "90-95 %", "95-100 %")):
        sel = (s >= lo) & (s <= hi)
        cells.append(f"{name}: {np.median(e[sel]):.3f}")
    return (f"  columns {len(s)}, rank correlation of spread and error {rho:.2f}; median |log range error| by "
            f"spread quantile: " + ", ".join(cells))


def chi2_table(d: Dict[str, np.ndarray], m: Dict[str, np.ndarray], weights: List[float]) -> List[str]:
    lines = []
    for w in weights:
        cfg = dataclasses.replace(AlignConfig(), **LINE_YAW_ALIGN, spread_weight=w)
        chi = []
        for i in range(len(d["h"])):
            if not d["line_yaw"][i]:
                continue
            sa = boundary_spread([_prob(m[k][i]) for k in ("psm_a", "sv0_a", "sv1_a")], cfg)
            sb = boundary_spread([_prob(m[k][i]) for k in ("psm_b", "sv0_b", "sv1_b")], cfg)
            res = align_pose(_prob(d["logits_a"][i]), _prob(d["logits_b"][i]), d["start"][i], cfg, sa, sb)
            if res.reliable:
                e = np.asarray(res.pose)[:2] - d["true"][i][:2]
                chi.append(float(e @ np.linalg.solve(res.covariance[:2, :2], e)))
        c = np.array(chi)
        lines.append(f"  spread_weight {w:g}: {len(c)} reliable line-yaw registrations, squared Mahalanobis error median "
                     f"{np.median(c):.2f}, beyond 9 {np.mean(c > 9):.2f}, beyond 16 {np.mean(c > 16):.2f}")
    return lines


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", action="append", required=True, help="a pair set or ZInD tour (repeatable)")
    ap.add_argument("--cache", required=True, type=Path, help="the registration inputs' folder (sweep_registration.py)")
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, AlignConfig().spread_weight])
    ap.add_argument("--num-threads", type=int, default=1)
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    for data in args.data:
        f = cache_file(args.cache, data)
        if not f.is_file():
            d = build_inputs(data, args.num_threads)
            np.savez_compressed(f.with_suffix(".tmp.npz"), **d)
            f.with_suffix(".tmp.npz").replace(f)
        d = dict(np.load(f))
        mf = f.with_name("members_" + f.name)
        if mf.is_file():
            m = dict(np.load(mf))
        else:
            m = build_members(data, d["id"], args.num_threads)
            np.savez_compressed(mf.with_suffix(".tmp.npz"), **m)
            mf.with_suffix(".tmp.npz").replace(mf)
        print(f"## {data} ({len(d['h'])} pairs)")
        print(column_table(d, m))
        print("\n".join(chi2_table(d, m, args.weights)))
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
