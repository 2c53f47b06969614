"""PSMNet's joint floor map blended with the single-view model's two floors, merged through PSMNet's pose.

Why: on real panoramas the single-view model's floors, merged through a pose, carry over better than
PSMNet's joint map (the real sample tour with the true pose: the union at a threshold of 0.8 scores
73.1 % against PSMNet's 69.3 %), while on our synthetic rooms PSMNet's map is the better one, and only
PSMNet refines the pose. Their mean keeps both: where PSMNet drops the floor one camera sees (the tour's
second largest failure kind) the two single views still hold it, and where a single view calls floor
through a door PSMNet's map pulls it back. Measured and chosen in docs/results.md ("Blending in the
single views").

    fused = (1 - share) * joint + share * max(view_A, view_B warped into A through the pose)

``share`` (the estimator's ``single_view_blend``) 0 is PSMNet's map alone. The union takes the maximum,
as the single-view baseline does, and over-covers; the blend is read at a mask threshold of 0.6
(the estimator's default), which suits PSMNet's map alone as well as 0.5 does.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import numpy as np
import torch

from ..geometry.topdown import TopDownGrid
from .mirror import mirror_panoramas, unmirror_equirect, unmirror_topdown
from .two_way import warp_topdown

DEFAULT_SINGLE_VIEW_SHARE = 0.5  # chosen on the synthetic validation pairs and the tour's select half


def single_view_union(view_a: np.ndarray, view_b: np.ndarray, pose: np.ndarray, grid: TopDownGrid) -> np.ndarray:
    """The two single-view (S, S) floor maps merged in A's grid: the per-pixel maximum of A's map and B's
    warped through the pose of B in A (camera heights)."""
    return np.maximum(np.asarray(view_a, np.float32), warp_topdown(view_b, pose, grid))


def blend_with_single_views(joint: np.ndarray, view_a: np.ndarray, view_b: np.ndarray, pose: np.ndarray,
                            grid: TopDownGrid, share: float = DEFAULT_SINGLE_VIEW_SHARE) -> np.ndarray:
    """(1 - ``share``) x PSMNet's joint (S, S) map + ``share`` x the single views' union through ``pose``."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"the single views' share must be in [0, 1], got {share}")
    joint = np.asarray(joint, np.float32)
    if joint.shape != (grid.size, grid.size) or np.shape(view_a) != joint.shape or np.shape(view_b) != joint.shape:
        raise ValueError(f"the maps must all be {grid.size} x {grid.size} (the top-down grid), got "
                         f"{joint.shape}, {np.shape(view_a)} and {np.shape(view_b)}")
    if share == 0.0:
        return joint
    union = single_view_union(view_a, view_b, pose, grid)
    return ((1.0 - share) * joint + share * union).astype(np.float32)


def single_view_outputs(model: torch.nn.Module, anchor: torch.Tensor, secondary: Optional[torch.Tensor] = None,
                        mirror: bool = False) -> Dict[str, Tuple]:
    """The single-view model on both views of N pairs, in one batch: ``topdown_prob`` (anchors, secondaries),
    each (N, S, S) numpy, and ``equi_logits`` (anchors, secondaries), each (N, 1, H, W), the registration's
    boundaries, and ``equi_passes`` (anchors', secondaries'), each a tuple of every pass's equirect logits (the
    plain pass, and with ``mirror`` the mirrored one turned back), whose disagreement the registration's
    covariance uses (pose_align.boundary_spread); ``secondary`` None: the anchors alone (the second entries
    None). ``mirror``: also on the mirrored panoramas, each output the mean of both passes
    (psmnet_core.layout.mirror)."""
    views = [anchor] if secondary is None else [anchor, secondary]
    k = len(views) * anchor.shape[0]
    if mirror:
        views += [mirror_panoramas(v) for v in views]
    out = model(torch.cat(views, 0))
    prob = torch.sigmoid(out["topdown_logits"].float())[:, 0].cpu().numpy()
    equi = out["equi_logits_anchor"]
    passes = (equi,)
    if mirror:
        prob = 0.5 * (prob[:k] + unmirror_topdown(prob[k:]))
        passes = (equi[:k], unmirror_equirect(equi[k:]))
        equi = 0.5 * (passes[0] + passes[1])
    n = anchor.shape[0]
    if secondary is None:
        return {"topdown_prob": (prob, None), "equi_logits": (equi, None), "equi_passes": (passes, None)}
    return {"topdown_prob": (prob[:n], prob[n:]), "equi_logits": (equi[:n], equi[n:]),
            "equi_passes": (tuple(p[:n] for p in passes), tuple(p[n:] for p in passes))}
