"""PSMNet's training loss (paper eqs. 1-3) plus a Laplace NLL that trains the pose uncertainty.

    L_p = mu L1(rot) + (1 - mu) L1(trans)        rotation residual wrapped to (-pi, pi]
    L_l = CE(equirect, both panoramas) + CE(top-down, joint layout)
          (top-down pixels of the joint floor that A's own layout lacks weighted ``b``, 1 in the paper)
    L   = (1 - lambda) L_p + lambda L_l + w_nll NLL

The NLL uses the detached residuals, so it shapes only the predicted scales
(``pose_log_scale``) and leaves the pose itself to the paper's L1.
All poses are in camera-height units.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional, Union

import torch
import torch.nn.functional as F

from ..geometry import pose2d
from .config import PSMNetConfig


@dataclass(frozen=True)
class LossWeights:
    mu: float = 0.5
    lam: float = 0.5
    nll: float = 0.1
    b: float = 1.0  # top-down CE weight of the floor only the secondary view adds (needs topdown_mask_anchor)

    def __post_init__(self) -> None:
        if not self.b > 0:
            raise ValueError(f"loss weight b (loss_secondary_only_weight) must be positive, got {self.b}")

    @classmethod
    def of(cls, cfg_or_weights: Union["LossWeights", PSMNetConfig, Mapping[str, Any], None]) -> "LossWeights":
        if cfg_or_weights is None:
            return cls()
        if isinstance(cfg_or_weights, LossWeights):
            return cfg_or_weights
        if isinstance(cfg_or_weights, PSMNetConfig):
            return cls(cfg_or_weights.loss_mu, cfg_or_weights.loss_lambda, cfg_or_weights.loss_nll_weight,
                       cfg_or_weights.loss_secondary_only_weight)
        if isinstance(cfg_or_weights, Mapping):
            d = dict(cfg_or_weights)
            aliases = {"loss_mu": "mu", "loss_lambda": "lam", "lambda": "lam", "loss_nll_weight": "nll", "nll_weight": "nll",
                       "loss_secondary_only_weight": "b"}
            d = {aliases.get(k, k): v for k, v in d.items()}
            unknown = set(d) - {"mu", "lam", "nll", "b"}
            if unknown:
                raise ValueError(f"unknown loss weight(s): {sorted(unknown)} (expected mu, lam, nll, b)")
            return cls(**{k: float(v) for k, v in d.items()})
        raise TypeError(f"loss weights must be a PSMNetConfig, LossWeights or dict, got {type(cfg_or_weights).__name__}")


def pose_residual(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """(dx, dy, wrapped dyaw) of predicted minus true poses (N, 3)."""
    d = pred - true
    return torch.cat([d[:, :2], pose2d.wrap_angle(d[:, 2:3])], 1)


def laplace_nll(residual: torch.Tensor, log_scale: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood of residuals under Laplace(0, b), b = exp(log_scale); log 2 dropped."""
    return (residual.abs() * torch.exp(-log_scale) + log_scale).mean()


def _bce(logits: torch.Tensor, target: torch.Tensor, name: str, weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    if logits.shape != target.shape:
        raise ValueError(f"batch[{name!r}] has shape {tuple(target.shape)}, the model output {tuple(logits.shape)}")
    return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), weight=weight)


def secondary_only_weight(batch: Mapping[str, torch.Tensor], b: float) -> Optional[torch.Tensor]:
    """Per-pixel top-down CE weight: ``b`` on the joint floor outside A's own visible layout, 1 elsewhere.

    That floor is what merging the second view must add; the union of two single views already
    covers it, so a two-view model that learns it weakly loses to the union there."""
    if b == 1.0:
        return None
    if "topdown_mask_anchor" not in batch:
        raise KeyError("loss batch lacks 'topdown_mask_anchor' (needed by loss_secondary_only_weight != 1)")
    joint, own = batch["topdown_mask"].float(), batch["topdown_mask_anchor"].float()
    if own.shape != joint.shape:
        raise ValueError(f"batch['topdown_mask_anchor'] has shape {tuple(own.shape)}, topdown_mask {tuple(joint.shape)}")
    return 1.0 + (b - 1.0) * joint * (1.0 - own)


def psmnet_loss(
    out: Mapping[str, torch.Tensor],
    batch: Mapping[str, torch.Tensor],
    cfg_or_weights: Union[LossWeights, PSMNetConfig, Mapping[str, Any], None] = None,
) -> Dict[str, torch.Tensor]:
    """All loss terms (scalar tensors) and their weighted sum ``total``.

    Two-view outputs need batch keys ``pose_true``, ``equi_mask_anchor``,
    ``equi_mask_secondary``, ``topdown_mask``; single-view outputs (no ``pose``)
    need ``equi_mask_anchor`` and ``topdown_mask`` and are trained on L_l alone.
    """
    w = LossWeights.of(cfg_or_weights)
    for key in ("equi_mask_anchor", "topdown_mask"):
        if key not in batch:
            raise KeyError(f"loss batch lacks {key!r}")
    if "pose" not in out:  # single view
        topdown = _bce(out["topdown_logits"], batch["topdown_mask"], "topdown_mask")
        equi = _bce(out["equi_logits_anchor"], batch["equi_mask_anchor"], "equi_mask_anchor")
        layout = equi + topdown
        return {"total": layout, "layout": layout, "equi_ce": equi, "topdown_ce": topdown}
    weight = secondary_only_weight(batch, w.b)
    topdown = _bce(out["topdown_logits"], batch["topdown_mask"], "topdown_mask",
                   None if weight is None else weight.to(out["topdown_logits"].dtype))
    for key in ("equi_mask_secondary", "pose_true"):
        if key not in batch:
            raise KeyError(f"loss batch lacks {key!r}")
    equi = _bce(
        torch.cat([out["equi_logits_anchor"], out["equi_logits_secondary"]], 0),
        torch.cat([batch["equi_mask_anchor"], batch["equi_mask_secondary"]], 0),
        "equi_mask_anchor/secondary",
    )
    layout = equi + topdown
    res = pose_residual(out["pose"], batch["pose_true"].to(out["pose"].dtype))
    rot = res[:, 2].abs().mean()
    trans = res[:, :2].abs().mean()
    pose = w.mu * rot + (1.0 - w.mu) * trans
    nll = laplace_nll(res.detach(), out["pose_log_scale"])
    total = (1.0 - w.lam) * pose + w.lam * layout + w.nll * nll
    return {
        "total": total, "pose": pose, "rot_l1": rot, "trans_l1": trans, "layout": layout,
        "equi_ce": equi, "topdown_ce": topdown, "nll": nll,
    }
