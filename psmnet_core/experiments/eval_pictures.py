"""Pictures of the pairs an evaluation scores worst (``psmnet-eval --pictures N``).

One row per pair, readable at full size: a top-down plot in metres (ground truth, PSMNet with the true
and with the noisy pose, the single-view union with the true pose; camera B where it is and where PSMNet
put it; A's top-down view when the room reaches past it) beside both panoramas, one above the other,
:data:`PANO_WIDTH` pixels wide, with the ground-truth joint layout and PSMNet's layouts with the true and
the noisy pose drawn on them (floor and ceiling lines), each through the true pose. Panoramas are read
again at that size when the dataset can (``panoramas(index, height)``, as ZInD tours do), else the
model's input is enlarged. Failures are easier to see than to read from a table: floor called beyond a
doorway, a sunlit floor patch called wall, a pose refined into the wrong room corner.

``write_pictures`` writes ``worst_pairs.png`` (the rows stacked, worst first), one file per row in
``worst_pairs/`` (``NN_<pair id>.png``) and ``layouts.json`` (every pair's layouts and poses in camera
heights, A's frame, for scripts such as ``scripts/diagnose_real.py``).
"""
from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path
from typing import Any, List, Mapping, Optional, Sequence

import cv2
import numpy as np

from ..atomic_io import atomic_write_text
from ..datasets.augment import units_per_metre_at
from ..geometry import pose2d
from ..viz import draw_layout_on_pano, label, plot_topdown, write_png

GREEN, BLUE, MAGENTA, ORANGE, GREY = (30, 170, 30), (40, 90, 230), (220, 30, 200), (240, 140, 0), (150, 150, 150)
WORST_BY = "psmnet/noisy/mostly_manhattan/iou"  # the product's case: a rough pose guess
PANO_WIDTH = 1024  # panoramas are drawn this wide (2:1), large enough to see the room
TEXT_SCALE = 0.8  # panorama labels at PANO_WIDTH
PICTURE_DIR = "worst_pairs"  # one file per row
LAYOUTS_FILE = "layouts.json"


def worst_pairs(per_pair: Sequence[Mapping[str, Any]], n: int, key: str = WORST_BY) -> List[int]:
    """Indices of the ``n`` pairs with the lowest ``key`` (pairs without a finite value are left out)."""
    scored = [(float(r[key]), i) for i, r in enumerate(per_pair) if key in r and math.isfinite(float(r[key]))]
    return [i for _, i in sorted(scored)[: max(0, int(n))]]


def _enlarged(tensor) -> np.ndarray:
    img = (np.clip(tensor.permute(1, 2, 0).numpy(), 0.0, 1.0) * 255.0).round().astype(np.uint8)
    return cv2.resize(img, (PANO_WIDTH, PANO_WIDTH // 2), interpolation=cv2.INTER_CUBIC)


def source_panoramas(dataset, index: int, item: Mapping[str, Any]) -> tuple:
    """Anchor and secondary panorama (RGB uint8, PANO_WIDTH x PANO_WIDTH / 2) of pair ``index``: read again at
    that size when the dataset under any ``Subset`` offers ``panoramas(index, height)``, else the item's tensors enlarged."""
    from .evaluate import base_item

    base, at = base_item(dataset, index)
    if hasattr(base, "panoramas"):
        a, b = base.panoramas(at, PANO_WIDTH // 2)
        return np.ascontiguousarray(a), np.ascontiguousarray(b)
    return _enlarged(item["anchor"]), _enlarged(item["secondary"])


def _legend(img: np.ndarray, entries: Sequence[tuple], top: int) -> None:
    """Coloured line samples with their names, on a dark box, below ``top`` (in place)."""
    rows = 30
    width = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1)[0][0] for t, _ in entries) + 60
    cv2.rectangle(img, (6, top), (6 + width, top + 8 + rows * len(entries)), (20, 20, 20), -1)
    for k, (text, colour) in enumerate(entries):
        y = top + 22 + rows * k
        cv2.line(img, (14, y - 6), (44, y - 6), tuple(int(v) for v in colour), 3, cv2.LINE_AA)
        cv2.putText(img, text, (52, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)


def pair_picture(item: Mapping[str, Any], layouts: Mapping[str, Any], scores: Mapping[str, Any],
                 panoramas: Optional[tuple] = None, grid=None) -> np.ndarray:
    """The picture row (RGB) of one pair: ``item`` is the dataset's item, ``layouts`` the pair's entry of
    ``evaluate(..., keep_layouts=True)["layouts"]`` (camera-height units, A's frame), ``scores`` its per-pair row;
    ``panoramas`` (anchor, secondary) RGB at PANO_WIDTH (default: the item's tensors enlarged); ``grid`` the
    model's top-down grid, drawn when the true layout reaches past it."""
    a, b = panoramas if panoramas is not None else (_enlarged(item["anchor"]), _enlarged(item["secondary"]))
    if a.shape != (PANO_WIDTH // 2, PANO_WIDTH, 3) or b.shape != a.shape:
        raise ValueError(f"pair_picture: panoramas must be {PANO_WIDTH // 2} x {PANO_WIDTH} RGB, got {a.shape} and {b.shape}")
    h_m = 1.0 / units_per_metre_at(float(item["camera_height"]))  # metres per camera height, as psmnet-eval's pose errors
    ceiling = float(item["ceiling_height"])
    ceiling = ceiling if math.isfinite(ceiling) and ceiling > 1.0 else None
    true = np.asarray(layouts["pose_true"], np.float64)
    empty = np.zeros((0, 2))

    def get(key: str) -> np.ndarray:
        return np.asarray(layouts.get(key, empty), np.float64).reshape(-1, 2)

    def in_b(poly: np.ndarray) -> np.ndarray:
        return pose2d.apply_inverse(true, poly) if len(poly) else poly

    gt, known, noisy = get("joint"), get("psmnet/gt"), get("psmnet/noisy")
    # the truth first, the noisy-pose layout (the product's case) last, on top
    for poly, colour in ((gt, GREEN), (known, BLUE), (noisy, MAGENTA)):
        a = draw_layout_on_pano(a, poly, 1.0, ceiling, color=colour, thickness=2)
        b = draw_layout_on_pano(b, in_b(poly), 1.0, ceiling, color=colour, thickness=2)

    def pct(key: str) -> str:
        v = scores.get(key, float("nan"))
        return "-" if not math.isfinite(float(v)) else f"{100.0 * float(v):.0f}%"

    label(a, f"anchor A  {item['id']}", scale=TEXT_SCALE)
    label(b, "secondary B (every layout drawn through the true pose)", scale=TEXT_SCALE)
    _legend(a, [("ground truth (joint visible layout)", GREEN),
                (f"PSMNet, true pose  IoU {pct('psmnet/gt/mostly_manhattan/iou')}", BLUE),
                (f"PSMNet, noisy pose  IoU {pct('psmnet/noisy/mostly_manhattan/iou')}", MAGENTA)], top=40)

    metres = np.array([h_m, h_m, 1.0])
    cams = [("A", np.zeros(3)), ("B", true * metres)]
    if "pose_refined/noisy" in layouts:
        cams.append(("B refined", np.asarray(layouts["pose_refined/noisy"], np.float64) * metres))
    layers = [
        ("ground truth", gt * h_m, GREEN),
        (f"PSMNet, true pose {pct('psmnet/gt/mostly_manhattan/iou')}", known * h_m, BLUE),
        (f"PSMNet, noisy pose {pct('psmnet/noisy/mostly_manhattan/iou')}", noisy * h_m, MAGENTA),
        (f"union, true pose {pct('union/gt/mostly_manhattan/iou')}", get("union/gt") * h_m, ORANGE),
    ]
    if grid is not None and len(gt) and np.abs(gt).max() > grid.half_extent:
        e = grid.half_extent * h_m
        # first, so that the layouts' fills are laid over its own
        layers.insert(0, ("A's top-down view (its reach)", np.array([[e, e], [-e, e], [-e, -e], [e, -e]]), GREY))
    t_err, r_err = scores.get("pose/noisy/refined_t_m", float("nan")), scores.get("pose/noisy/refined_r_deg", float("nan"))
    title = f"overlap {float(scores.get('overlap', float('nan'))):.2f}; noisy pose refined to {t_err:.2f} m, {r_err:.1f} deg off"
    top = plot_topdown(None, layers, cams, size=a.shape[0] + b.shape[0], title=title)
    return np.concatenate([top, np.concatenate([a, b], 0)], 1)


def _rows(dataset, res: Mapping[str, Any], n: int, grid=None):
    layouts = res.get("layouts")
    if layouts is None:
        raise ValueError("worst_pairs_picture needs evaluate(..., keep_layouts=True)")
    picks = worst_pairs(res["per_pair"], n)
    if not picks:
        raise ValueError("no pair has a PSMNet noisy-pose IoU to rank by")
    for i in picks:
        item = dataset[i]
        yield i, pair_picture(item, layouts[i], res["per_pair"][i], source_panoramas(dataset, i, item), grid)


def worst_pairs_picture(dataset, res: Mapping[str, Any], n: int, grid=None) -> np.ndarray:
    """The rows of the ``n`` pairs PSMNet scores worst with the noisy pose, stacked (RGB)."""
    return np.concatenate([row for _, row in _rows(dataset, res, n, grid)], 0)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def clear_pictures(out: Path) -> None:
    """Remove what :func:`write_pictures` wrote into ``out`` before (it would not belong to new tables)."""
    out = Path(out)
    (out / "worst_pairs.png").unlink(missing_ok=True)
    (out / LAYOUTS_FILE).unlink(missing_ok=True)
    if (out / PICTURE_DIR).is_dir():
        shutil.rmtree(out / PICTURE_DIR)


def write_pictures(dataset, res: Mapping[str, Any], n: int, out: Path, grid=None) -> List[Path]:
    """``layouts.json`` (every pair, with its id), then one PNG per worst pair in ``worst_pairs/`` and the rows
    stacked into ``worst_pairs.png``; returns the per-pair files, worst first."""
    out = Path(out)
    layouts = res.get("layouts")
    if layouts is None:
        raise ValueError("write_pictures needs evaluate(..., keep_layouts=True)")
    rows_json = [{"id": r["id"], **_jsonable(dict(lay))} for r, lay in zip(res["per_pair"], layouts)]
    atomic_write_text(out / LAYOUTS_FILE, json.dumps(rows_json))
    (out / PICTURE_DIR).mkdir(parents=True, exist_ok=True)
    files, rows = [], []
    for rank, (i, row) in enumerate(_rows(dataset, res, n, grid)):
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", str(res["per_pair"][i]["id"]))
        path = out / PICTURE_DIR / f"{rank + 1:02d}_{safe}.png"
        write_png(path, row)
        files.append(path)
        rows.append(row)
    write_png(out / "worst_pairs.png", np.concatenate(rows, 0))
    return files


__all__ = ["worst_pairs", "pair_picture", "worst_pairs_picture", "source_panoramas", "write_pictures",
           "clear_pictures", "WORST_BY", "PANO_WIDTH"]
