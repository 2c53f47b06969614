"""Line charts drawn with OpenCV (training curves, the pose-noise sweep); PNG written atomically."""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

Series = Tuple[str, Sequence[float], Sequence[float]]  # label, xs, ys

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # RGB


def _nice_ticks(lo: float, hi: float, n: int = 5) -> List[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
    start = math.ceil(lo / step) * step
    ticks, t = [], start
    while t <= hi + 1e-9 * step:
        ticks.append(t)
        t += step
    return ticks


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 1000 or abs(v) < 0.01:
        return f"{v:.1e}"
    return f"{v:.3g}"


def line_chart(
    panels: Sequence[Tuple[str, List[Series]]],
    x_label: str = "",
    y_labels: Optional[Sequence[str]] = None,
    log_y: Sequence[bool] = (),
    size: Tuple[int, int] = (640, 360),
) -> np.ndarray:
    """Panels side by side, each (title, series); returns an RGB image."""
    w, h = size
    images = []
    for p, (title, series) in enumerate(panels):
        img = np.full((h, w, 3), 255, np.uint8)
        left, right, top, bottom = 70, 15, 30, 45
        logp = p < len(log_y) and log_y[p]
        pts = [(np.asarray(xs, float), np.asarray(ys, float)) for _, xs, ys in series]
        allx = np.concatenate([x for x, _ in pts]) if pts else np.zeros(0)
        ally = np.concatenate([y for _, y in pts]) if pts else np.zeros(0)
        ok = np.isfinite(ally) & (ally > 0 if logp else True)
        cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        if ok.sum() == 0:
            cv2.putText(img, "no data yet", (w // 3, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (90, 90, 90), 1, cv2.LINE_AA)
            images.append(img)
            continue
        tf = (lambda v: np.log10(v)) if logp else (lambda v: v)
        x0, x1 = float(allx[ok].min()), float(allx[ok].max())
        y0, y1 = float(tf(ally[ok]).min()), float(tf(ally[ok]).max())
        if x1 <= x0:
            x1 = x0 + 1.0
        if y1 <= y0:
            y0, y1 = y0 - 0.5, y1 + 0.5
        pad = 0.05 * (y1 - y0)
        y0, y1 = y0 - pad, y1 + pad

        def to_px(x, y):
            px = left + (x - x0) / (x1 - x0) * (w - left - right)
            py = h - bottom - (y - y0) / (y1 - y0) * (h - top - bottom)
            return px, py

        cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
        for t in _nice_ticks(x0, x1):
            px, _ = to_px(t, y0)
            cv2.line(img, (int(px), h - bottom), (int(px), h - bottom + 4), (0, 0, 0), 1)
            cv2.putText(img, _fmt(t), (int(px) - 15, h - bottom + 17), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        for t in _nice_ticks(y0, y1):
            _, py = to_px(x0, t)
            cv2.line(img, (left - 4, int(py)), (left, int(py)), (0, 0, 0), 1)
            cv2.line(img, (left + 1, int(py)), (w - right - 1, int(py)), (230, 230, 230), 1)
            label = _fmt(10 ** t) if logp else _fmt(t)
            cv2.putText(img, label, (4, int(py) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        if x_label:
            cv2.putText(img, x_label, (w // 2 - 30, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        if y_labels and p < len(y_labels) and y_labels[p]:
            cv2.putText(img, y_labels[p], (left + 5, top + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
        for s, ((label, _, _), (xs, ys)) in enumerate(zip(series, pts)):
            colour = PALETTE[s % len(PALETTE)]
            good = np.isfinite(ys) & (ys > 0 if logp else True)
            poly = [to_px(x, tf(y)) for x, y in zip(xs[good], ys[good])]
            arr = np.round(np.asarray(poly)).astype(np.int32).reshape(-1, 1, 2)
            if len(arr) > 1:
                cv2.polylines(img, [arr], False, colour, 2, cv2.LINE_AA)
            if len(arr) <= 12:
                for q in arr[:, 0]:
                    cv2.circle(img, (int(q[0]), int(q[1])), 3, colour, -1, cv2.LINE_AA)
            ly = top + 15 + 16 * s
            cv2.line(img, (w - right - 150, ly - 4), (w - right - 130, ly - 4), colour, 2)
            cv2.putText(img, label[:22], (w - right - 125, ly), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        images.append(img)
    return np.concatenate(images, 1) if images else np.full((h, w, 3), 255, np.uint8)


def curves_from_log(records: Sequence[Dict], keys: Sequence[str], x_key: str = "step") -> List[Series]:
    """Series of ``keys`` over ``x_key`` from JSON-lines records (the last record per x wins)."""
    out = []
    for k in keys:
        by_x: Dict[float, float] = {}
        for r in records:
            if k in r and x_key in r and r[k] is not None:
                by_x[float(r[x_key])] = float(r[k])
        xs = sorted(by_x)
        out.append((k, xs, [by_x[x] for x in xs]))
    return out
