"""Where the predicted floor goes wrong: floor called beyond the true walls, and floor missed.

For every pair of a set (synthetic set, pair cache, ZInD tour, ...) the single-view model's layout of
each panorama is compared with that panorama's visible layout, and PSMNet's layout with the true pose
(kept as given) and the single-view union's (Table 1's: maps merged through the true pose, then Mostly
Manhattan) with the joint layout. Per prediction: its area over the true area, the area it claims
outside the truth ("excess") and the true area it misses ("missed"), both as shares of the true
area; for the two-view rows also the share missed of the floor only B sees (the joint layout outside
A's visible layout), where merging the second view has to add what A cannot see, both for the layout
polygon and for the top-down map before post-processing (its pixels above the threshold), both over
the pairs where that floor covers at least 10 top-down pixels (their number in brackets). Medians and means over the set are printed as a Markdown table (docs/results.md quotes
them for the synthetic validation pairs and the ZInD sample tour).

    python scripts/floor_errors.py --data ../shared/data/zind_sample_000
    python scripts/floor_errors.py --data runs/val_128_v2
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch
from shapely.geometry import Polygon
from shapely.validation import make_valid
from torch.utils.data import DataLoader
from tqdm import tqdm

import psmnet_core
from psmnet_core.datasets import build_dataset, collate_pairs, detect_kind
from psmnet_core.experiments.evaluate import PSMNetPredictor, SingleViewUnionPredictor, check_same_grid, load_model
from psmnet_core.layout.postprocess import mask_to_polygon

WEIGHTS = Path(psmnet_core.__file__).resolve().parent / "weights"  # the shipped models, from any folder


def _shape(poly: np.ndarray) -> Polygon:
    poly = np.asarray(poly, np.float64).reshape(-1, 2)
    return make_valid(Polygon(poly)) if len(poly) >= 3 else Polygon()


def errors(pred: np.ndarray, true: np.ndarray, seen_by_a: Optional[np.ndarray] = None) -> Dict[str, float]:
    """Area ratio, excess and missed shares of one predicted polygon against the true one (NaN without a true area);
    with ``seen_by_a`` (A's visible layout) also ``missed_b``: the share missed of the true floor outside it."""
    p, t = _shape(pred), _shape(true)
    a = t.area
    out = {"area": float("nan"), "excess": float("nan"), "missed": float("nan"), "missed_b": float("nan")}
    if a > 0:
        out.update(area=p.area / a, excess=p.difference(t).area / a, missed=t.difference(p).area / a)
    if a > 0 and seen_by_a is not None:
        only_b = t.difference(_shape(seen_by_a))
        if only_b.area > 1e-3 * a:
            out["missed_b"] = only_b.difference(p).area / only_b.area
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", default=str(WEIGHTS / "psmnet_default.pt"))
    ap.add_argument("--single-view-checkpoint", default=str(WEIGHTS / "single_view_default.pt"))
    ap.add_argument("--mask-threshold", type=float, default=0.5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    psm = load_model(args.checkpoint, "cpu", single_view=False)
    sv_model = load_model(args.single_view_checkpoint, "cpu", single_view=True)
    try:
        check_same_grid(psm.cfg, sv_model.cfg)
    except ValueError as exc:
        raise SystemExit(f"floor_errors: {exc}")
    sv = SingleViewUnionPredictor(sv_model)
    known = PSMNetPredictor(psm, "cpu", "none")
    grid = psm.cfg.grid
    ds = build_dataset({"kind": detect_kind(args.data), "path": args.data, "root": args.data}, psm.cfg.equi_height, grid,
                       augment=None)
    rows: Dict[str, List[Dict[str, float]]] = {"single view, each panorama": [], "PSMNet, true pose": [],
                                               "single-view union, true pose": []}
    seen = set()  # a panorama in several pairs (ZInD) counts once for the single view
    for batch in tqdm(DataLoader(ds, batch_size=4, collate_fn=collate_pairs), desc="pairs"):
        batch["pose_guess"] = batch["pose_true"].float()
        for i, (pa, pb) in enumerate(sv.view_probs(batch)):
            for prob, layout in ((pa, batch["layout_anchor"][i]), (pb, batch["layout_secondary"][i])):
                key = np.round(np.asarray(layout, np.float64), 6).tobytes()  # its layout, in its own frame, names it
                if key in seen:
                    continue
                seen.add(key)
                poly = mask_to_polygon(prob, grid, threshold=args.mask_threshold).polygon
                rows["single view, each panorama"].append(errors(poly, layout))
        for name, predict in (("PSMNet, true pose", known), ("single-view union, true pose", sv)):
            for i, p in enumerate(predict(batch)):
                poly = mask_to_polygon(p.prob, grid, threshold=args.mask_threshold).polygon
                r = errors(poly, batch["joint_layout"][i], batch["layout_anchor"][i])
                only_b = grid.rasterize(np.asarray(batch["joint_layout"][i])) & ~grid.rasterize(np.asarray(batch["layout_anchor"][i]))
                n_b = int(only_b.sum())
                if n_b >= 10 and np.isfinite(r["missed_b"]):
                    r["missed_b_map"] = float((only_b & ~(p.prob > args.mask_threshold)).sum() / n_b)
                else:  # both columns over the same pairs
                    r["missed_b"] = r["missed_b_map"] = float("nan")
                rows[name].append(r)
    print(f"\n{args.data}: {len(ds)} pairs, shares of the true area (median / mean)\n")
    print("| prediction | n | area / true area | excess: floor beyond the true walls | missed: true floor not called "
          "| missed of the floor only B sees | ... in the map |")
    print("|---|---|---|---|---|---|---|")
    for name, rs in rows.items():
        cells = []
        for k in ("area", "excess", "missed", "missed_b", "missed_b_map"):
            v = [r[k] for r in rs if np.isfinite(r.get(k, np.nan))]
            n = f" ({len(v)})" if k.startswith("missed_b") and v else ""  # only pairs where B adds floor
            cells.append(f"{np.median(v):.2f} / {np.mean(v):.2f}{n}" if v else "-")
        print(f"| {name} | {len(rs)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
