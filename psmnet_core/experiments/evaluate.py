"""``psmnet-eval``: the paper's Table 1 on our data, pose errors, the pose-noise sweep, post-processing.

    psmnet-eval --checkpoint PSMNET.pt --single-view-checkpoint SV.pt --data DIR --out OUT

DIR is a synthetic set (``psmnet-synth --format jsonl``), a ZInD tour or folder of
tours, a folder of Zillow pair files (with ``--zind-root``) or a pair cache.

Rows: PSMNet, and the single-view union baseline: the single-view model predicts
each panorama's top-down floor probability in its own frame; B's map is warped into
A's top-down grid through the pose (the same pose PSMNet gets: true or noisy, no
refinement), the two maps are merged by a per-pixel maximum (the union of the
thresholded masks) and the union is post-processed once (Mostly Manhattan).
With the true pose, PSMNet's layout rows keep the pose as given: the paper removes
pose refinement when the pose is known (``--true-pose-refinement`` changes this);
the pose table's true-pose row still reports what refinement does to a true pose,
and the sweep refines at every level, its first included. ``--two-way on`` also runs
PSMNet with B as the anchor, through the pose its layout uses, and takes its layouts from a
top-down canvas twice as wide as A's view (psmnet_core.layout.two_way; on by default, as in the
estimator; ``--two-way off`` for A's view alone); the union is then merged on the same canvas, so that
both rows see as far.
Columns: Overall, Overlap-High (> 0.9), Medium (0.5-0.9), Low (< 0.5); figures:
2D IoU (%) and delta_1 (psmnet_core.layout.metrics). The noisy pose draws per pair a
translation of uniform length in [0, 1 m] in a uniform direction and a rotation
uniform in [-40, 40] degrees (seeded by the pair's position, so every row and run
sees the same noise). The sweep (paper Fig. 5) uses fixed sizes k x (0.1 m, 4 deg),
k = 0..10, in a random direction with a random sign.

PSMNet's row is the estimator's layout: with ``--single-view-blend`` above 0 (0.5 by default, as the
estimator) its floor map is PSMNet's joint map blended with the single-view model's two maps merged
through PSMNet's refined pose (psmnet_core.layout.view_fusion); ``--single-view-blend 0`` is PSMNet's
map alone; with ``--mirror-tta`` (on by default, as the estimator) PSMNet and the blended single views also
run on the mirrored pair and the maps are averaged (psmnet_core.layout.mirror). The union row is the
baseline above, through the guess, whatever the blend, without the mirrored pass.

Every table thresholds the top-down maps at ``--mask-threshold`` (0.6, as the estimator), but one:
the threshold table gives the overall IoU at several thresholds (``--threshold-table``), with the true
and the noisy pose, for PSMNet, the union baseline, two other ways to merge the single views (the
paper's: per-view polygons, their union, then Mostly Manhattan; and plain per-view Mostly Manhattan
polygons merged) and the single view alone against each panorama's own layout, so that a comparison
at one threshold can be checked against each method at its best.

``--oracle`` replaces both models by the ground truth (the joint layout and the true
pose; the union of the true single-view layouts through the given pose) to check
the pipeline: its 2D IoU with the true pose is 1. ``--pictures N`` draws the N pairs PSMNet
scores worst with the noisy pose into ``worst_pairs.png`` and one file each in ``worst_pairs/``, and
writes every pair's layouts and poses to ``layouts.json`` (psmnet_core.experiments.eval_pictures).
``--zind-half select|report|across`` evaluates one fixed part of a ZInD tour's pairs, split by room
(psmnet_core.datasets.zind_split: choose on ``select``, report on ``report``); each pair keeps the
noisy guess it gets in the whole tour.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from ..layout import metrics
from .curves import line_chart
from ..atomic_io import atomic_write_text
from ..cli_io import OutputPathError, check_writable_dir, int_in, refuse_inputs
from ..viz import write_png
from ..datasets import build_dataset, collate_pairs, detect_kind, overlap_group
from ..datasets.augment import fixed_pose_noise, sample_pose_noise, units_per_metre_at
from ..datasets.common import batch_to_device, polygon_union
from ..datasets.zind_split import PARTS, part_indices
from ..geometry import pose2d
from ..estimator_options import EstimatorOptions
from ..pose.boundary_snap import EDGE_HEIGHT, pair_edge_maps
from ..inference import (DEFAULT_POSE_REFINEMENT, LINE_YAW_MAX_HEIGHT, POSE_REFINEMENTS, layout_probs,
                         line_yaw_from_images, run_stages)
from ..layout.two_way import canvas_grid, embed_in_canvas, two_way_probs, warp_topdown
from ..layout.view_fusion import single_view_outputs
from ..geometry.topdown import TopDownGrid
from ..layout.postprocess import mask_to_polygon, polygon_to_mostly_manhattan

log = logging.getLogger("psmnet.eval")

GROUPS = ("overall", "high", "medium", "low")
GROUP_TITLES = {"overall": "Overall", "high": "Overlap-High", "medium": "Overlap-Medium", "low": "Overlap-Low"}
METHODS = ("mostly_manhattan", "douglas_peucker")
MAX_PICTURES = 50  # rows of worst_pairs.png (each 1024 x 2048 pixels: eval_pictures.PANO_WIDTH)
SWEEP_LEVELS = 11  # 0 .. 10 x (0.1 m, 4 deg)
THRESHOLDS = (0.5, 0.6, 0.7, 0.8)  # the threshold table's columns (the shipped estimator uses 0.5)
THRESHOLD_VARIANTS = {
    "psmnet": "PSMNet",
    "union": "Single-view union (Table 1: maps merged, then Mostly Manhattan)",
    "union_paper": "Single-view union, the paper's procedure (per view Douglas-Peucker, shapes merged, then Mostly Manhattan)",
    "union_polygons": "Single-view union of per-view Mostly Manhattan polygons (nothing after)",
    "single_view": "Single view alone, each panorama against its own layout",
}


@dataclass
class Prediction:
    """One pair's prediction: the refined (or passed-through) pose in camera-height units, and either a
    top-down floor probability (S, S) to post-process or a ready polygon (used for every method);
    the union baseline also keeps its two per-view maps for the threshold table."""

    pose: np.ndarray
    prob: Optional[np.ndarray] = None
    polygon: Optional[np.ndarray] = None
    views: Optional[Tuple[np.ndarray, np.ndarray]] = None  # the union's per-view maps (A, B), each in its own frame
    grid: Optional[TopDownGrid] = None  # the grid ``prob`` lives on, when not the model's (the two-way canvas)


Predictor = Callable[[Dict[str, Any]], List[Prediction]]


# ---- predictors ------------------------------------------------------------------------------------


def load_model(path: str, device: str, single_view: Optional[bool] = None) -> torch.nn.Module:
    from ..checkpoint import build_model_from_checkpoint

    model = build_model_from_checkpoint(path, map_location=device)
    if single_view is not None and bool(model.cfg.single_view) != single_view:
        kind = "single-view" if single_view else "two-view PSMNet"
        raise ValueError(f"checkpoint {path}: expected a {kind} model, its config says single_view={model.cfg.single_view}")
    return model.eval()


def check_same_grid(psmnet_cfg, single_view_cfg) -> None:
    """Refuse a single-view model whose top-down view differs from PSMNet's (their maps are compared pixel for pixel)."""
    if (single_view_cfg.topdown_size, single_view_cfg.topdown_fov_deg) != (psmnet_cfg.topdown_size, psmnet_cfg.topdown_fov_deg):
        raise ValueError("the single-view and PSMNet checkpoints use different top-down grids")


class PSMNetPredictor:
    """PSMNet as the estimator runs it: ``pose_refinement`` "none", "sp2" or "sp2+align" (psmnet_core.inference);
    with ``single_views`` (the union baseline's predictor, for its per-view maps) and ``single_view_blend`` > 0,
    the floor map blended with the single views through the refined pose, and with ``mirror_tta`` averaged
    with the mirrored pair's, as the estimator's."""

    def __init__(self, model: torch.nn.Module, device: str = "cpu", pose_refinement: str = DEFAULT_POSE_REFINEMENT,
                 two_way: bool = False, yaw_from_lines: bool = True,
                 line_source: Optional[Callable[[str], Optional[np.ndarray]]] = None,
                 single_views: Optional["SingleViewUnionPredictor"] = None, single_view_blend: float = 0.0,
                 mirror_tta: bool = False,
                 edge_source: Optional[Callable[[str], Optional[Tuple[np.ndarray, np.ndarray]]]] = None):
        if not 0.0 <= single_view_blend <= 1.0:
            raise ValueError(f"single_view_blend must be in [0, 1], got {single_view_blend}")
        if single_view_blend > 0.0 and single_views is None:
            raise ValueError("single_view_blend > 0 needs the single-view model (single_views)")
        self.single_views = single_views if single_view_blend > 0.0 else None
        self.single_view_blend = float(single_view_blend) if self.single_views is not None else 0.0
        self.mirror_tta = bool(mirror_tta)
        if pose_refinement not in POSE_REFINEMENTS:
            raise ValueError(f"pose_refinement must be one of {POSE_REFINEMENTS}, got {pose_refinement!r}")
        self.model, self.device, self.pose_refinement = model, device, pose_refinement
        self.two_way = bool(two_way)
        self.yaw_from_lines = bool(yaw_from_lines)
        # pair id -> line-yaw candidates from the source images, as the estimator takes them from its input
        # (None: from the network-size images of the batch)
        self.line_source = line_source
        self._lines: Dict[str, Optional[np.ndarray]] = {}
        # pair id -> both source images' edge maps (pose.boundary_snap), for the registration's boundaries
        # (None: the boundaries as the network gives them)
        self.edge_source = edge_source
        self.grid = model.cfg.grid
        self.canvas = canvas_grid(self.grid) if self.two_way else None  # the grid two-way maps live on

    @torch.no_grad()
    def __call__(self, batch: Dict[str, Any]) -> List[Prediction]:
        b = batch_to_device(batch, self.device)
        lines = None
        if self.yaw_from_lines and self.line_source is not None:
            for k in b["id"]:
                if k not in self._lines:
                    self._lines[k] = self.line_source(k)
            lines = [self._lines[k] for k in b["id"]]
        views = self.single_views.view_outputs(batch, self.mirror_tta) if self.single_views is not None else None
        equi = None if views is None else tuple(torch.stack([v[k] for v in views]).to(self.device) for k in (2, 3))
        edges = None
        if self.edge_source is not None and self.pose_refinement == "sp2+align":
            edges = [self.edge_source(k) for k in b["id"]]
        out, _ = run_stages(self.model, b["anchor"], b["secondary"], b["pose_guess"], self.pose_refinement,
                            yaw_from_lines=self.yaw_from_lines, line_candidates=lines,
                            single_view_equi=equi, single_view_share=self.single_view_blend,
                            boundary_edges=edges)
        maps = None if views is None else ([v[0] for v in views], [v[1] for v in views])
        prob, _ = layout_probs(self.model, b["anchor"], b["secondary"], out, self.grid, maps,
                               self.single_view_blend, self.mirror_tta)
        pose = out["pose"].double().cpu().numpy()
        if self.two_way:
            prob = two_way_probs(self.model, b["anchor"], b["secondary"], out["pose"], prob, self.grid, out["stage"])
        return [Prediction(pose=pose[i], prob=prob[i], grid=self.canvas) for i in range(len(prob))]


def source_panoramas(dataset) -> Optional[Callable[[str, int], Tuple[np.ndarray, np.ndarray]]]:
    """(pair id, rows) -> the pair's source panoramas (RGB uint8) at that many rows, or as stored where they are
    smaller, for datasets that keep their images (``source_images`` and ``source_ids``); else None."""
    base, _ = base_item(dataset, None)
    if not hasattr(base, "source_images") or not hasattr(base, "source_ids"):
        return None
    where = {k: i for i, k in enumerate(base.source_ids())}
    return lambda pair_id, rows: base.source_images(where[pair_id], rows)


def source_lines(dataset) -> Optional[Callable[[str], Optional[np.ndarray]]]:
    """Pair id -> line-yaw candidates from the dataset's source panoramas (up to the estimator's
    LINE_YAW_MAX_HEIGHT rows), for datasets that keep larger images than the network's (ZInD, whose
    ``panoramas`` read them at any size); else None (the lines from the batch's images)."""
    if not hasattr(base_item(dataset, None)[0], "panoramas"):
        return None
    panoramas = source_panoramas(dataset)
    return lambda pair_id: line_yaw_from_images(*panoramas(pair_id, LINE_YAW_MAX_HEIGHT))


def source_edges(dataset) -> Optional[Callable[[str], Tuple[np.ndarray, np.ndarray]]]:
    """Pair id -> the edge maps of its source panoramas at up to ``boundary_snap.EDGE_HEIGHT`` rows, as the
    estimator makes them from its input images; None for datasets that do not keep their images."""
    panoramas = source_panoramas(dataset)
    if panoramas is None:
        return None
    return lambda pair_id: pair_edge_maps(*panoramas(pair_id, EDGE_HEIGHT))


class SingleViewUnionPredictor:
    """The single-view baseline of the paper: per-view layouts merged through the given pose.

    ``extend``: merge on the two-way canvas (twice as wide as A's view, B's map reaching past A's grid),
    for comparison with two-way PSMNet, which sees as far."""

    def __init__(self, model: torch.nn.Module, device: str = "cpu", extend: bool = False):
        self.model, self.device = model, device
        self.grid = model.cfg.grid
        self.canvas = canvas_grid(self.grid) if extend else None  # the grid the merged maps live on when extended
        self._cache: Dict[str, tuple] = {}

    @torch.no_grad()
    def view_outputs(self, batch: Dict[str, Any], mirror: bool = False) -> List[tuple]:
        """(top-down prob A, prob B, equirect floor logits A, logits B) per pair, cached by pair id (they do
        not depend on the pose); ``mirror``: each the mean with the mirrored pass (psmnet_core.layout.mirror)."""
        ids = batch["id"]
        todo = [i for i, k in enumerate(ids) if (k, mirror) not in self._cache]
        if todo:
            a = batch["anchor"][todo].to(self.device)
            b = batch["secondary"][todo].to(self.device)
            out = single_view_outputs(self.model, a, b, mirror=mirror)
            (pa, pb), (ea, eb) = out["topdown_prob"], out["equi_logits"]
            for j, i in enumerate(todo):
                self._cache[(ids[i], mirror)] = (pa[j], pb[j], ea[j].cpu(), eb[j].cpu())
        return [self._cache[(k, mirror)] for k in ids]

    def view_probs(self, batch: Dict[str, Any]) -> List[tuple]:
        """(prob A, prob B) per pair."""
        return [v[:2] for v in self.view_outputs(batch)]

    def __call__(self, batch: Dict[str, Any]) -> List[Prediction]:
        guesses = batch["pose_guess"].double().numpy()
        out = []
        for (pa, pb), g in zip(self.view_probs(batch), guesses):
            if self.canvas is None:
                merged = np.maximum(pa, warp_topdown(pb, g, self.grid))
            else:
                merged = np.maximum(embed_in_canvas(pa, self.grid), warp_topdown(pb, g, self.grid, self.canvas))
            out.append(Prediction(pose=g, prob=merged, views=(pa, pb), grid=self.canvas))
        return out


def oracle_psmnet(batch: Dict[str, Any]) -> List[Prediction]:
    """Ground truth in place of PSMNet: the joint layout and the true pose."""
    return [Prediction(pose=p.double().numpy(), polygon=np.asarray(j)) for p, j in zip(batch["pose_true"], batch["joint_layout"])]


def oracle_union(batch: Dict[str, Any]) -> List[Prediction]:
    """Ground truth in place of the single-view model: true single-view layouts, merged through the given pose."""
    out = []
    for g, la, lb in zip(batch["pose_guess"].double().numpy(), batch["layout_anchor"], batch["layout_secondary"]):
        out.append(Prediction(pose=g, polygon=polygon_union(np.asarray(la), pose2d.apply(g, np.asarray(lb)))))
    return out


# ---- noise -----------------------------------------------------------------------------------------


def noisy_guess(pose_true: np.ndarray, camera_height: float, index: int, seed: int,
                max_t_m: float = 1.0, max_r_deg: float = 40.0) -> np.ndarray:
    rng = np.random.default_rng([seed, index, 5])
    n = sample_pose_noise(rng, max_t_m, math.radians(max_r_deg))
    s = units_per_metre_at(camera_height)
    return pose2d.add_delta(pose_true, n * np.array([s, s, 1.0]))


def sweep_guess(pose_true: np.ndarray, camera_height: float, index: int, seed: int, level: int) -> np.ndarray:
    rng = np.random.default_rng([seed, index, 11])
    n = fixed_pose_noise(rng, 0.1 * level, math.radians(4.0 * level))
    s = units_per_metre_at(camera_height)
    return pose2d.add_delta(pose_true, n * np.array([s, s, 1.0]))


# ---- scoring ---------------------------------------------------------------------------------------


def score(pred_poly: np.ndarray, batch: Dict[str, Any], i: int, with_delta: bool = True) -> Dict[str, float]:
    gt = np.asarray(batch["joint_layout"][i])
    res = {"iou": metrics.iou_2d(pred_poly, gt)}
    ceiling = float(batch["ceiling_height"][i])
    if with_delta:
        if math.isfinite(ceiling) and ceiling > 1.0 and len(pred_poly) >= 3:
            res["delta1"] = float(metrics.delta_i(pred_poly, gt, 1.0, ceiling)[0])
        elif math.isfinite(ceiling) and ceiling > 1.0:
            res["delta1"] = 0.0
        else:
            res["delta1"] = float("nan")  # no ceiling height: delta_1 undefined
    return res


def polygons_of(pred: Prediction, grid: TopDownGrid, methods: Sequence[str], threshold: float = 0.5) -> Dict[str, np.ndarray]:
    out = {}
    for m in methods:
        if pred.polygon is not None:
            out[m] = np.asarray(pred.polygon)
        else:
            out[m] = mask_to_polygon(pred.prob, pred.grid or grid, method=m, threshold=threshold).polygon
    return out


def _shape_union(a: np.ndarray, b_in_a: np.ndarray) -> np.ndarray:
    if len(a) >= 3 and len(b_in_a) >= 3:
        return polygon_union(a, b_in_a)
    return a if len(a) >= 3 else b_in_a


def threshold_scores(pred: Prediction, row: str, batch: Dict[str, Any], i: int, grid: TopDownGrid,
                     thresholds: Sequence[float], cond: str = "gt",
                     known: Optional[Dict[float, np.ndarray]] = None) -> Dict[str, float]:
    """2D IoU at each mask threshold, for the threshold table of pose condition ``cond`` (see ``THRESHOLD_VARIANTS``).

    PSMNet's row gives ``psmnet``; the union row gives ``union`` (the baseline as in Table 1) and, from its
    per-view maps, ``union_paper`` (each view post-processed without Manhattan snapping, Douglas-Peucker as
    AtlantaNet's, the shapes merged, Mostly Manhattan on the merged shape: the paper's procedure),
    ``union_polygons`` (each view Mostly Manhattan, the shapes merged, nothing after) and ``single_view``
    (each view's polygon against its own true layout, mean of the two views; true-pose condition only).
    ``known``: the row's Mostly Manhattan polygons already made at some thresholds (reused, not redone)."""
    out: Dict[str, float] = {}
    known = known or {}
    if pred.prob is None:
        return out
    gt = batch["joint_layout"][i]
    for t in thresholds:
        key = f"thr/{cond}/{t:g}"
        poly = known[t] if t in known else mask_to_polygon(pred.prob, pred.grid or grid, threshold=t).polygon
        out[f"{key}/{row}"] = metrics.iou_2d(poly, gt)
        if row != "union" or pred.views is None:
            continue
        pa, pb = pred.views
        dp = [mask_to_polygon(v, grid, "douglas_peucker", threshold=t).polygon for v in (pa, pb)]
        mm = [mask_to_polygon(v, grid, threshold=t).polygon for v in (pa, pb)]
        merged = _shape_union(dp[0], pose2d.apply(pred.pose, dp[1]))
        out[f"{key}/union_paper"] = metrics.iou_2d(polygon_to_mostly_manhattan(merged, pred.grid or grid).polygon, gt)
        out[f"{key}/union_polygons"] = metrics.iou_2d(_shape_union(mm[0], pose2d.apply(pred.pose, mm[1])), gt)
        if cond == "gt":  # the single view alone does not depend on the pose: one row is enough
            out[f"{key}/single_view"] = 0.5 * (metrics.iou_2d(mm[0], batch["layout_anchor"][i])
                                               + metrics.iou_2d(mm[1], batch["layout_secondary"][i]))
    return out


def _agg(rows: List[Dict[str, Any]], key: str, group_of: Callable[[Dict[str, Any]], str]) -> Dict[str, Any]:
    out = {}
    for g in GROUPS:
        vals = [r[key] for r in rows if (g == "overall" or group_of(r) == g) and key in r]
        vals = [v for v in vals if math.isfinite(v)]
        out[g] = {"mean": float(np.mean(vals)) if vals else float("nan"), "n": len(vals)}
    return out


def _median(vals: List[float]) -> float:
    vals = [v for v in vals if math.isfinite(v)]
    return float(np.median(vals)) if vals else float("nan")


# ---- the evaluation --------------------------------------------------------------------------------


def base_positions(dataset) -> List[int]:
    """Each item's position in the dataset under any nesting of ``torch.utils.data.Subset``."""
    if isinstance(dataset, Subset):
        inner = base_positions(dataset.dataset)
        return [inner[int(i)] for i in dataset.indices]
    return list(range(len(dataset)))


def base_item(dataset, index: Optional[int]) -> Tuple[Any, Optional[int]]:
    """The dataset under any nesting of ``Subset`` and the position there of item ``index`` (None: the dataset
    alone)."""
    while isinstance(dataset, Subset):
        dataset, index = dataset.dataset, None if index is None else int(dataset.indices[index])
    return dataset, index


def evaluate(
    dataset,
    psmnet: Predictor,
    union: Optional[Predictor],
    grid: TopDownGrid,
    seed: int = 0,
    sweep_levels: int = SWEEP_LEVELS,
    batch_size: int = 4,
    delta: bool = True,
    progress: bool = True,
    psmnet_true: Optional[Predictor] = None,
    mask_threshold: float = 0.5,
    thresholds: Sequence[float] = THRESHOLDS,
    keep_layouts: bool = False,
) -> Dict[str, Any]:
    """All tables as a JSON-ready dict (see module doc).

    ``psmnet_true``: PSMNet for the layout rows with the true pose (the paper removes pose refinement
    there); None uses ``psmnet``. The pose-error row of the true pose always comes from ``psmnet``.
    ``mask_threshold``: the probability above which a top-down pixel is floor, for every table but the
    threshold table, whose columns are ``thresholds`` (both poses; empty: no table).
    ``keep_layouts``: also return ``layouts``, per pair the polygons (Mostly Manhattan, camera heights, A's
    frame) of each row and pose and the poses (true, and PSMNet's guess and refinement per pose
    condition), for pictures (``eval_pictures``); not written to results.json."""
    if not 0.0 < mask_threshold < 1.0 or not all(0.0 < t < 1.0 for t in thresholds):
        raise ValueError(f"mask thresholds must lie in (0, 1), got {mask_threshold} and {list(thresholds)}")
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0, collate_fn=collate_pairs)
    pairs: List[Dict[str, Any]] = []
    layouts: List[Dict[str, Any]] = []
    sweep: List[Dict[str, Any]] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(dataset), desc="eval", dynamic_ncols=True, file=sys.stderr)
    index = 0
    # the noise of a pair is seeded by its position in the full set, so a part of a set (--zind-half,
    # --max-pairs) gives every pair the same guess as the whole set does
    positions = base_positions(dataset)
    for batch in loader:
        n = batch["anchor"].shape[0]
        true = batch["pose_true"].double().numpy()
        heights = [float(h) for h in batch["camera_height"]]
        rows = [{"id": batch["id"][i], "overlap": float(batch["overlap"][i]), "covisibility": float(batch["covisibility"][i]),
                 "camera_height_m": heights[i]} for i in range(n)]
        lay = [{"joint": np.asarray(batch["joint_layout"][i]), "pose_true": true[i]} for i in range(n)]
        for cond in ("gt", "noisy"):
            if cond == "gt":
                guesses = true.copy()
            else:
                guesses = np.stack([noisy_guess(true[i], heights[i], positions[index + i], seed) for i in range(n)])
            batch["pose_guess"] = torch.as_tensor(guesses, dtype=torch.float32)
            for row_name, pred_fn, methods in (("psmnet", psmnet, METHODS), ("union", union, METHODS[:1])):
                if pred_fn is None:
                    continue
                true_pose_run = row_name == "psmnet" and cond == "gt" and psmnet_true is not None
                preds = (psmnet_true if true_pose_run else pred_fn)(batch)
                for i, p in enumerate(preds):
                    polys = polygons_of(p, grid, methods, mask_threshold)
                    lay[i][f"{row_name}/{cond}"] = polys["mostly_manhattan"]
                    if thresholds:
                        rows[i].update(threshold_scores(p, row_name, batch, i, grid, thresholds, cond,
                                                        known={mask_threshold: polys["mostly_manhattan"]} if p.polygon is None else None))
                    for m, poly in polys.items():
                        s = score(poly, batch, i, with_delta=delta and m == "mostly_manhattan")
                        for k, v in s.items():
                            rows[i][f"{row_name}/{cond}/{m}/{k}"] = v
                if row_name == "psmnet":
                    # what refinement does to this guess, also when the layout rows kept the true pose
                    refined = pred_fn(batch) if true_pose_run else preds
                    for i, p in enumerate(refined):
                        h = 1.0 / units_per_metre_at(heights[i])  # metres per camera height
                        tg, rg = metrics.pose_errors(guesses[i], true[i])
                        tr, rr = metrics.pose_errors(p.pose, true[i])
                        rows[i].update({f"pose/{cond}/guess_t_m": tg * h, f"pose/{cond}/guess_r_deg": rg,
                                        f"pose/{cond}/refined_t_m": tr * h, f"pose/{cond}/refined_r_deg": rr})
                        lay[i].update({f"pose_guess/{cond}": guesses[i], f"pose_refined/{cond}": np.asarray(p.pose)})
        for level in range(sweep_levels):
            guesses = np.stack([sweep_guess(true[i], heights[i], positions[index + i], seed, level) for i in range(n)])
            batch["pose_guess"] = torch.as_tensor(guesses, dtype=torch.float32)
            for row_name, pred_fn in (("psmnet", psmnet), ("union", union)):
                if pred_fn is None:
                    continue
                for i, p in enumerate(pred_fn(batch)):
                    poly = polygons_of(p, grid, METHODS[:1], mask_threshold)["mostly_manhattan"]
                    sweep.append({"level": level, "row": row_name, "overlap": rows[i]["overlap"],
                                  **score(poly, batch, i, with_delta=False)})
        pairs.extend(rows)
        if keep_layouts:
            layouts.extend(lay)
        index += n
        if bar is not None:
            bar.update(n)
    if bar is not None:
        bar.close()
    res = summarise(pairs, sweep, sweep_levels)
    res["mask_threshold"] = float(mask_threshold)
    res["threshold_table"] = {
        f"{cond}/{v}": {f"{t:g}": float(np.mean([r[f"thr/{cond}/{t:g}/{v}"] for r in pairs])) for t in thresholds}
        for cond in ("gt", "noisy") for v in THRESHOLD_VARIANTS
        if pairs and thresholds and all(f"thr/{cond}/{t:g}/{v}" in r for r in pairs for t in thresholds)}
    if keep_layouts:
        res["layouts"] = layouts
    return res


def summarise(pairs: List[Dict[str, Any]], sweep: List[Dict[str, Any]], sweep_levels: int) -> Dict[str, Any]:
    by_overlap = lambda r: overlap_group(r["overlap"])  # noqa: E731
    by_covis = lambda r: overlap_group(r["covisibility"])  # noqa: E731
    table1, covis, post = {}, {}, {}
    for cond in ("gt", "noisy"):
        for row in ("psmnet", "union"):
            key = f"{row}/{cond}/mostly_manhattan"
            if not any(f"{key}/iou" in r for r in pairs):
                continue
            table1[f"{row}/{cond}"] = {"iou": _agg(pairs, f"{key}/iou", by_overlap), "delta1": _agg(pairs, f"{key}/delta1", by_overlap)}
            covis[f"{row}/{cond}"] = {"iou": _agg(pairs, f"{key}/iou", by_covis), "delta1": _agg(pairs, f"{key}/delta1", by_covis)}
        for m in METHODS:
            key = f"psmnet/{cond}/{m}/iou"
            if any(key in r for r in pairs):
                post[f"{cond}/{m}"] = _agg(pairs, key, by_overlap)
    pose = {}
    for cond in ("gt", "noisy"):
        if any(f"pose/{cond}/guess_t_m" in r for r in pairs):
            pose[cond] = {k: _median([r[f"pose/{cond}/{k}"] for r in pairs])
                          for k in ("guess_t_m", "guess_r_deg", "refined_t_m", "refined_r_deg")}
    sweep_out: Dict[str, Any] = {}
    for row in ("psmnet", "union"):
        rs = [s for s in sweep if s["row"] == row]
        if not rs:
            continue
        sweep_out[row] = {g: [] for g in GROUPS}
        for level in range(sweep_levels):
            at = [s for s in rs if s["level"] == level]
            for g in GROUPS:
                vals = [s["iou"] for s in at if g == "overall" or overlap_group(s["overlap"]) == g]
                sweep_out[row][g].append(float(np.mean(vals)) if vals else float("nan"))
    counts = {g: sum(1 for r in pairs if g == "overall" or by_overlap(r) == g) for g in GROUPS}
    return {"pairs": len(pairs), "counts": counts, "table1": table1, "covisibility_table": covis,
            "postprocessing": post, "pose": pose, "sweep": {"levels_m_deg": [[0.1 * k, 4.0 * k] for k in range(sweep_levels)],
                                                               **sweep_out}, "per_pair": pairs}


# ---- writing ---------------------------------------------------------------------------------------


def _pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100.0 * v:.2f}"


def _d(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{v:.3f}"


ROW_NAMES = {"psmnet": "PSMNet", "union": "Single-view union"}
COND_NAMES = {"gt": "true pose", "noisy": "noisy pose (U(0, 1 m), U(0, 40 deg))"}


def to_markdown(res: Mapping[str, Any], title: str = "Evaluation") -> str:
    c = res["counts"]
    lines = [f"## {title}", "", f"{res['pairs']} pairs: " + ", ".join(f"{GROUP_TITLES[g]} {c[g]}" for g in GROUPS[1:]), ""]
    for name, table, titles in (("Table 1 (stratified by spatial overlap)", res["table1"], GROUP_TITLES),
                                ("Stratified by co-visibility", res["covisibility_table"],
                                 {g: t.replace("Overlap", "Covis") for g, t in GROUP_TITLES.items()})):
        if not table:
            continue
        lines += [f"### {name}", "", "| Pose | Method | " + " | ".join(f"{titles[g]} IoU % | {titles[g]} delta_1" for g in GROUPS) + " |",
                  "|" + "---|" * (2 + 2 * len(GROUPS))]
        for key, v in table.items():
            row, cond = key.split("/")
            cells = []
            for g in GROUPS:
                cells += [_pct(v["iou"][g]["mean"]), _d(v["delta1"][g]["mean"])]
            lines.append(f"| {COND_NAMES[cond]} | {ROW_NAMES[row]} | " + " | ".join(cells) + " |")
        lines.append("")
    if res["pose"]:
        lines += ["### Pose error (medians)", "", "| Input pose | guess t (m) | guess rot (deg) | refined t (m) | refined rot (deg) |",
                  "|---|---|---|---|---|"]
        for cond, v in res["pose"].items():
            lines.append(f"| {COND_NAMES[cond]} | {v['guess_t_m']:.3f} | {v['guess_r_deg']:.2f} | {v['refined_t_m']:.3f} | {v['refined_r_deg']:.2f} |")
        lines.append("")
    if res["postprocessing"]:
        lines += ["### Post-processing (PSMNet, 2D IoU %)", "", "| Input pose | Method | " + " | ".join(GROUP_TITLES[g] for g in GROUPS) + " |",
                  "|---|---|" + "---|" * len(GROUPS)]
        for key, v in res["postprocessing"].items():
            cond, m = key.split("/")
            lines.append(f"| {COND_NAMES[cond]} | {m.replace('_', ' ')} | " + " | ".join(_pct(v[g]["mean"]) for g in GROUPS) + " |")
        lines.append("")
    tt = res.get("threshold_table") or {}
    if tt:
        ts = list(next(iter(tt.values())))
        lines += ["### Mask threshold (overall 2D IoU %)", "",
                  f"The other tables threshold the top-down maps at {res.get('mask_threshold', 0.5):g}.", "",
                  "| Pose | Method | " + " | ".join(f"threshold {t}" for t in ts) + " |", "|---|---|" + "---|" * len(ts)]
        for key, by_t in tt.items():
            cond, v = key.split("/")
            lines.append(f"| {COND_NAMES[cond]} | {THRESHOLD_VARIANTS[v]} | " + " | ".join(_pct(by_t[t]) for t in ts) + " |")
        lines.append("")
    sw = res["sweep"]
    if any(k in sw for k in ("psmnet", "union")):
        lines += ["### Pose-noise sweep (2D IoU %, Mostly Manhattan)", "",
                  "| Noise (m, deg) | " + " | ".join(f"{ROW_NAMES[r]} {GROUP_TITLES[g]}" for r in ("psmnet", "union") if r in sw for g in GROUPS) + " |",
                  "|---|" + "---|" * sum(len(GROUPS) for r in ("psmnet", "union") if r in sw)]
        for k, (tm, rd) in enumerate(sw["levels_m_deg"]):
            cells = [_pct(sw[r][g][k]) for r in ("psmnet", "union") if r in sw for g in GROUPS]
            lines.append(f"| {tm:.1f}, {rd:.0f} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_sweep(res: Mapping[str, Any], path: Path) -> None:
    sw = res["sweep"]
    xs = [k for k in range(len(sw["levels_m_deg"]))]
    panels = []
    for g in GROUPS:
        series = [(ROW_NAMES[r], xs, [100.0 * v for v in sw[r][g]]) for r in ("psmnet", "union") if r in sw]
        panels.append((f"{GROUP_TITLES[g]} ({res['counts'][g]} pairs)", series))
    img = line_chart(panels, x_label="noise level k: k x (0.1 m, 4 deg)", y_labels=["2D IoU %"] * 4, size=(420, 320))
    write_png(path, img)


def write_results(res: Mapping[str, Any], out: Path, title: str, meta: Mapping[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    full = {"meta": dict(meta), **res}
    atomic_write_text(out / "results.json", json.dumps(full, indent=1, default=float))
    md = to_markdown(res, title)
    atomic_write_text(out / "results.md", md + "\n" + "Settings: " + json.dumps(dict(meta)) + "\n")
    if any(k in res["sweep"] for k in ("psmnet", "union")):
        plot_sweep(res, out / "noise_sweep.png")


# ---- CLI -------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="psmnet-eval", description="Evaluate PSMNet and the single-view union baseline.")
    p.add_argument("--checkpoint", help="PSMNet checkpoint (default: the shipped psmnet_core/weights/psmnet_default.pt)")
    p.add_argument("--single-view-checkpoint", help="single-view checkpoint (default: the shipped single_view_default.pt)")
    p.add_argument("--data", required=True, help="synthetic set, ZInD tour(s), pair-file folder or pair cache")
    p.add_argument("--zind-root", help="ZInD tours holding the panoramas of pair files (default: --data)")
    p.add_argument("--split", help="ZInD official split (train/val/test) when --data holds many tours")
    p.add_argument("--zind-half", choices=PARTS,
                   help="ZInD only: evaluate one fixed part of the tours' pairs, split by room "
                        "(psmnet_core.datasets.zind_split): select (choose on it), report (report on it), "
                        "or across (pairs with one panorama in each half); default: every pair")
    p.add_argument("--out", required=True, help="folder for results.md, results.json, noise_sweep.png (and worst_pairs.png)")
    p.add_argument("--max-pairs", type=int_in(0), default=0, help="evaluate only the first N pairs (0: all)")
    p.add_argument("--sweep-levels", type=int_in(0, 1000), default=SWEEP_LEVELS,
                   help="noise levels of the sweep (0 to skip)")
    p.add_argument("--no-delta", action="store_true", help="skip delta_1 (faster)")
    p.add_argument("--oracle", action="store_true", help="ground truth in place of both models (pipeline check)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch-size", type=int_in(1, 1024), default=4)
    p.add_argument("--seed", type=int_in(0, 2 ** 63 - 1), default=0, help="seed of the noisy poses")
    p.add_argument("--pose-refinement", choices=POSE_REFINEMENTS, default=DEFAULT_POSE_REFINEMENT,
                   help=f"PSMNet's pose with the noisy guess: sp2 (the network), sp2+align (then the boundary registration; default {DEFAULT_POSE_REFINEMENT}) or none")
    p.add_argument("--true-pose-refinement", choices=POSE_REFINEMENTS, default="none",
                   help="PSMNet's pose in the true-pose rows (default none: the paper removes refinement when the pose is known)")
    p.add_argument("--two-way", nargs="?", const="on", choices=("on", "off"),
                   default="on" if EstimatorOptions().two_way else "off",
                   help="a flag, as on psmnet-infer and psmnet-replay (on/off also accepted): PSMNet also run with B "
                        "as the anchor, layouts from a canvas twice as wide as A's view, the union merged on it too "
                        "(psmnet_core.layout.two_way; default on, as in the estimator)")
    p.add_argument("--yaw-from-lines", nargs="?", const="on", choices=("on", "off"),
                   default="on" if EstimatorOptions().yaw_from_lines else "off",
                   help="the yaw from both images' wall lines before the refinement, as the estimator's option "
                        "(psmnet_core.pose.manhattan; default as in the estimator)")
    p.add_argument("--boundary-snap", nargs="?", const="on", choices=("on", "off"),
                   default="on" if EstimatorOptions().boundary_snap else "off",
                   help="the registration's floor boundaries placed on the source images' edges (at up to 512 "
                        "rows), as the estimator's option (psmnet_core.pose.boundary_snap; default as in the "
                        "estimator; ZInD tours, pair caches and psmnet-synth sets, whose source images it reads)")
    p.add_argument("--mirror-tta", nargs="?", const="on", choices=("on", "off"),
                   default="on" if EstimatorOptions().mirror_tta else "off",
                   help="PSMNet's row also from the mirrored panoramas, the floor maps averaged, as the estimator's "
                        "option (psmnet_core.layout.mirror; default as in the estimator)")
    p.add_argument("--mask-threshold", type=float, default=EstimatorOptions().mask_threshold,  # range checked below
                   help=f"probability above which a top-down pixel is floor, both rows (default "
                        f"{EstimatorOptions().mask_threshold:g}, as the estimator)")
    p.add_argument("--single-view-blend", type=float, default=EstimatorOptions().single_view_blend,
                   help="share of the single-view model's floors in PSMNet's row, merged through PSMNet's refined "
                        "pose (psmnet_core.layout.view_fusion; 0: PSMNet's map alone; default "
                        f"{EstimatorOptions().single_view_blend:g}, as the estimator)")
    p.add_argument("--threshold-table", default=",".join(f"{t:g}" for t in THRESHOLDS),
                   help="comma-separated thresholds of the threshold table (empty: skip it)")
    p.add_argument("--pictures", type=int_in(0, MAX_PICTURES), default=0,
                   help="draw the N pairs PSMNet scores worst with the noisy pose into OUT/worst_pairs.png (0: none)")
    p.add_argument("--num-threads", "--threads", dest="threads", type=int_in(0, 1024), default=0,
                   help="torch CPU threads, as on psmnet-infer (0: torch's choice; --threads is the same)")
    p.add_argument("--title", help="heading of results.md")
    return p


def main(argv: Optional[List[str]] = None) -> int:
    p = build_parser()
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:  # a range error of argparse, already printed: an exit code, as for other errors
        return int(exc.code or 0)
    try:  # before any model loads: the results never land in an input, and the folder can be written
        inputs = [args.data, args.checkpoint, args.single_view_checkpoint, args.zind_root]
        refuse_inputs([("--out", args.out)], [i for i in inputs if i])
        check_writable_dir("--out", args.out)
    except OutputPathError as exc:
        print(f"psmnet-eval: error: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.time()
    try:
        try:
            thresholds = [float(t) for t in args.threshold_table.split(",") if t.strip()]
        except ValueError:
            thresholds = [math.nan]  # refused just below, with the same message as a value out of range
        if not all(0.0 < t < 1.0 for t in thresholds):
            raise ValueError(f"--threshold-table: expected comma-separated numbers in (0, 1), got {args.threshold_table!r}")
        if not 0.0 < args.mask_threshold < 1.0:
            raise ValueError(f"--mask-threshold: expected a number in (0, 1), got {args.mask_threshold}")
        if not 0.0 <= args.single_view_blend <= 1.0:
            raise ValueError(f"--single-view-blend: expected a number in [0, 1], got {args.single_view_blend}")
        if not 0 <= args.pictures <= MAX_PICTURES:
            raise ValueError(f"--pictures: expected a number of pairs from 0 to {MAX_PICTURES}, got {args.pictures}")
        weights = Path(__file__).resolve().parents[1] / "weights"
        if args.oracle:
            from ..model import PSMNetConfig

            cfg = PSMNetConfig()
            psm: Predictor = oracle_psmnet
            psm_true: Optional[Predictor] = None
            uni: Optional[Predictor] = oracle_union
        else:
            ck = args.checkpoint or str(weights / "psmnet_default.pt")
            model = load_model(ck, args.device, single_view=False)
            cfg = model.cfg
            two_way = args.two_way == "on"
            lines = args.yaw_from_lines == "on"
            sv = args.single_view_checkpoint or str(weights / "single_view_default.pt")
            uni = None
            if sv and Path(sv).is_file() or args.single_view_checkpoint:
                sv_model = load_model(sv, args.device, single_view=True)
                check_same_grid(cfg, sv_model.cfg)
                uni = SingleViewUnionPredictor(sv_model, args.device, extend=two_way)
            elif args.single_view_blend > 0:
                raise FileNotFoundError(f"no single-view checkpoint ({sv}) for --single-view-blend "
                                        f"{args.single_view_blend:g}; pass --single-view-checkpoint or --single-view-blend 0")
            else:
                log.warning("no single-view checkpoint (%s): the union baseline row is left out", sv)
            blend = {"single_views": uni, "single_view_blend": args.single_view_blend,
                     "mirror_tta": args.mirror_tta == "on"}
            psm = PSMNetPredictor(model, args.device, args.pose_refinement, two_way, lines, **blend)
            psm_true = PSMNetPredictor(model, args.device, args.true_pose_refinement, two_way, lines, **blend)
        kind = detect_kind(args.data)
        spec: Dict[str, Any] = {"kind": kind, "path": args.data, "root": args.data}
        if kind == "pair_files":
            spec["zind_root"] = args.zind_root or args.data
        if args.split:
            spec["split"] = args.split
        ds = build_dataset(spec, cfg.equi_height, cfg.grid, augment=None)
        if args.zind_half:
            if kind != "zind":
                raise ValueError(f"--zind-half needs a ZInD tour or folder of tours, {args.data} holds {kind} data")
            part = part_indices(ds.pairs, args.zind_half)
            if not part:
                raise ValueError(f"--zind-half {args.zind_half}: no pair of {args.data} falls in that part")
            ds = Subset(ds, part)
        if args.max_pairs:
            ds = Subset(ds, range(min(args.max_pairs, len(ds))))
        if not args.oracle and psm.yaw_from_lines:
            psm.line_source = psm_true.line_source = source_lines(ds)
        if not args.oracle and args.boundary_snap == "on":
            psm.edge_source = psm_true.edge_source = source_edges(ds)
            if psm.edge_source is None:
                log.warning("--boundary-snap on: %s keeps no images of its own (source_images); the registration "
                            "uses the boundaries as the network gives them", args.data)
    except (FileNotFoundError, ValueError, TypeError, RuntimeError) as exc:
        print(f"psmnet-eval: {exc}", file=sys.stderr)
        return 2
    res = evaluate(ds, psm, uni, cfg.grid, seed=args.seed, sweep_levels=args.sweep_levels,
                   batch_size=args.batch_size, delta=not args.no_delta,
                   psmnet_true=None if args.oracle or args.true_pose_refinement == args.pose_refinement else psm_true,
                   mask_threshold=args.mask_threshold, thresholds=thresholds, keep_layouts=args.pictures > 0)
    layouts = res.pop("layouts", None)
    meta = {"data": str(args.data), "kind": kind, "zind_half": args.zind_half, "pairs": res["pairs"], "oracle": bool(args.oracle), "pose_refinement": None if args.oracle else args.pose_refinement,
            "true_pose_refinement": None if args.oracle else args.true_pose_refinement,
            "two_way": None if args.oracle else psm.two_way,
            "yaw_from_lines": None if args.oracle else psm.yaw_from_lines,
            "single_view_blend": None if args.oracle else psm.single_view_blend,
            "mirror_tta": None if args.oracle else psm.mirror_tta,
            "boundary_snap": None if args.oracle else psm.edge_source is not None,
            "checkpoint": None if args.oracle else (args.checkpoint or "shipped default"),
            "single_view_checkpoint": None if args.oracle else (args.single_view_checkpoint or "shipped default"),
            "mask_threshold": args.mask_threshold, "seed": args.seed, "seconds": round(time.time() - t0, 1)}
    write_results(res, Path(args.out), args.title or f"Evaluation on {Path(args.data).name}", meta)
    from .eval_pictures import clear_pictures, write_pictures

    clear_pictures(Path(args.out))  # pictures left by an earlier run would not belong to these tables
    if layouts is not None:
        import cv2

        try:
            write_pictures(ds, {**res, "layouts": layouts}, args.pictures, Path(args.out), grid=cfg.grid)
        except (ValueError, OSError, MemoryError, cv2.error) as exc:  # the tables are written all the same
            log.warning("no worst_pairs.png: %s", exc)
    print(to_markdown(res, args.title or f"Evaluation on {Path(args.data).name}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
