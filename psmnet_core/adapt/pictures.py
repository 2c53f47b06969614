"""The before/after picture of an adaptation run: a few pairs as the starting model and the adapted model
see them, drawn with the project's drawing functions (``viz``, ``eval_pictures``' colours and legend).

One row per pair: a top-down plot in metres (both layouts; camera B at the guess, where each model put it,
and at the truth when the source knows it) beside both panoramas, each layout drawn on A and, through the
pose that model refined, on B.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Mapping, Sequence

import cv2
import numpy as np
import torch

from ..experiments.eval_pictures import BLUE, MAGENTA, _legend
from ..geometry import pose2d
from ..geometry.polygons import signed_area
from ..inference import PSMNetEstimator
from ..model import PSMNet, PSMNetConfig
from ..viz import draw_layout_on_pano, label, plot_topdown, write_png
from .data import UnlabeledSet

PANO_WIDTH = 768


def _rgb(t: torch.Tensor) -> np.ndarray:
    img = t.permute(1, 2, 0).numpy()
    return cv2.resize(img, (PANO_WIDTH, PANO_WIDTH // 2), interpolation=cv2.INTER_LINEAR)


def _estimator(cfg: PSMNetConfig, state: Mapping[str, torch.Tensor]) -> PSMNetEstimator:
    m = PSMNet(cfg)
    m.load_state_dict(state)
    return PSMNetEstimator(model=m.eval())


def before_after_picture(path: Path, data: UnlabeledSet, indices: Sequence[int], before: Mapping[str, torch.Tensor],
                         after: Mapping[str, torch.Tensor], cfg: PSMNetConfig, rows: int = 3) -> Path:
    """Write the picture of the first ``rows`` pairs of ``indices`` to ``path`` (PNG, atomic); returns it."""
    ests = {"before": _estimator(cfg, before), "after": _estimator(cfg, after)}
    colours = {"before": MAGENTA, "after": BLUE}
    out: List[np.ndarray] = []
    for i in list(indices)[:rows]:
        p = data.pairs[i]
        h = p.camera_height
        metres = np.array([h, h, 1.0])
        guess_m = p.pose_guess * metres
        a, b = _rgb(p.anchor), _rgb(p.secondary)
        res = {k: e.estimate(a, b, guess_m, h) for k, e in ests.items()}
        layers, cams = [], [("A", np.zeros(3)), ("B guess", guess_m)]
        if p.pose_true is not None:
            cams.append(("B true", p.pose_true * metres))
        for k, r in res.items():
            a = draw_layout_on_pano(a, r.layout, h, None, color=colours[k], thickness=2)
            if len(r.layout):
                b = draw_layout_on_pano(b, pose2d.apply_inverse(r.pose, r.layout), h, None, color=colours[k], thickness=2)
            area = abs(float(signed_area(r.layout))) if len(r.layout) >= 3 else 0.0
            layers.append((f"{k} adaptation, {area:.1f} m2", r.layout, colours[k]))
            cams.append((f"B {k}", r.pose))
        label(a, f"anchor A  {p.id}")
        label(b, "secondary B (each layout through its own refined pose)")
        _legend(a, [("before adaptation", MAGENTA), ("after adaptation", BLUE)], top=30)
        top = plot_topdown(None, layers, cams, size=a.shape[0] + b.shape[0], title=f"pair {p.id}")
        out.append(np.concatenate([top, np.concatenate([a, b], 0)], 1))
    if not out:
        raise ValueError("no pair to draw")
    write_png(path, np.concatenate(out, 0))
    return Path(path)


__all__ = ["before_after_picture"]
