"""PSMNet: joint two-view room layout and relative pose refinement (CVPR 2022), our implementation.

Data flow of one pair (all in the anchor's top-down view, camera-height units):

1. Both panoramas go through the shared ResNet-18 and the equirect Up-Conv decoder
   (floor logits per panorama, multi-scale decoder features).
2. SP2: the anchor is projected by E2P and the secondary by CP2 through the pose
   guess; their encoder features feed the transformer pose head, whose delta is
   added to the guess (``pose2d.add_delta``).
3. Layout: the secondary image and equirect features are warped by CP2 through the
   refined pose (detached by default, as in Zillow's demo; ``detach_refined_pose``)
   and fused with the anchor's by SE attention in the top-down Up-Conv decoder.

Ablations: ``use_cp2`` (False: secondary warped by pose-free E2P), ``use_sp2``
(False: refined = guess, a learned constant scale), ``use_se``. ``single_view``:
one panorama in, its own visible layout out.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

import torch
import torch.nn as nn

from ..geometry import pose2d
from ..geometry.projections import cp2, e2p
from ..geometry.topdown import TopDownGrid
from .config import ENCODER_STRIDES, PSMNetConfig
from .equi_branch import EquiDecoder
from .pose_head import INITIAL_LOG_SCALE, PoseHead
from .resnet import ResNet18Encoder
from .topdown_branch import TopDownDecoder


@dataclass
class PoseStageOutput:
    """What the pose stage hands the layout stage: SP2's pose, both views' floor logits, and the features
    the layout branch reuses (so the layout stage never runs the panorama encoder again)."""

    equi_logits_anchor: torch.Tensor  # (N, 1, H, W)
    equi_logits_secondary: torch.Tensor  # (N, 1, H, W)
    pose: torch.Tensor  # (N, 3) SP2's refined pose (the guess when SP2 is off), camera heights
    pose_log_scale: torch.Tensor  # (N, 3) log Laplace scale of the pose
    pose_guess: torch.Tensor  # (N, 3) the guess the secondary's top-down view was rendered through
    equi_features: List[torch.Tensor]  # equirect decoder features, anchor then secondary along the batch (2N)
    anchor_topdown: torch.Tensor  # (N, 3, S, S) E2P of the anchor
    anchor_topdown_features: List[torch.Tensor]  # its encoder features
    secondary_topdown_guess: torch.Tensor  # (N, 3, S, S) CP2 of the secondary through the guess (E2P without CP2)
    secondary_topdown_guess_features: List[torch.Tensor]


class PSMNet(nn.Module):
    def __init__(self, cfg: Optional[PSMNetConfig] = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or PSMNetConfig()
        views = 1 if cfg.single_view else 2
        self.encoder = ResNet18Encoder(cfg.encoder_channels)
        ch = self.encoder.channels
        self.equi_decoder = EquiDecoder(ch, cfg.equi_decoder_channels)
        self.topdown_decoder = TopDownDecoder(
            views, ch, self.equi_decoder.feature_channels, cfg.topdown_decoder_channels, cfg.se_reduction, cfg.use_se, cfg.fusion_weight
        )
        self.pose_head: Optional[PoseHead] = None
        if not cfg.single_view:
            if cfg.use_sp2:
                self.pose_head = PoseHead(
                    ch[cfg.sp2_layer], cfg.topdown_size // ENCODER_STRIDES[cfg.sp2_layer], cfg.transformer_dim,
                    cfg.transformer_heads, cfg.transformer_layers, cfg.pose_head_channels,
                )
            else:
                # without SP2 the pose is the guess; its uncertainty is one learned scale per axis
                self.log_scale = nn.Parameter(torch.full((3,), INITIAL_LOG_SCALE))
        S = cfg.topdown_size
        # top-down grids of the six fused scales, 1/32 .. 1/1
        self.grids: List[TopDownGrid] = [TopDownGrid(S // s, cfg.topdown_fov_deg) for s in (32, 16, 8, 4, 2, 1)]

    # ------------------------------------------------------------------------------------------
    def _check(self, name: str, x: torch.Tensor) -> None:
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"{name} must have shape (N, 3, H, W), got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if w != 2 * h or h % 32:
            raise ValueError(f"{name} must be equirectangular with W = 2H and H a multiple of 32, got {h}x{w}")

    def _warp(self, feature: torch.Tensor, grid: TopDownGrid, pose: Optional[torch.Tensor]) -> torch.Tensor:
        """E2P when ``pose`` is None, else CP2 through ``pose``."""
        return e2p(feature, grid) if pose is None else cp2(feature, pose, grid)

    def forward(self, anchor: torch.Tensor, secondary: Optional[torch.Tensor] = None,
                pose_guess: Optional[torch.Tensor] = None, layout_pose: Optional[torch.Tensor] = None
                ) -> Dict[str, torch.Tensor]:
        """Pose stage, then layout stage through SP2's pose (training, and a plain forward).

        ``layout_pose`` (N, 3) (training, ``train.layout_pose``): the pose the layout branch uses in place of
        SP2's, always detached; the output's ``pose`` stays SP2's, so the pose loss is unchanged. At test
        time the estimator runs the two stages itself with a refinement between them
        (psmnet_core.inference.run_stages)."""
        if self.cfg.single_view:
            self._check("anchor", anchor)
            if secondary is not None or pose_guess is not None:
                raise ValueError("a single-view model takes one panorama (anchor) only")
            return self._forward_single(anchor)
        stage = self.pose_stage(anchor, secondary, pose_guess)
        n = anchor.shape[0]
        if layout_pose is not None:
            if layout_pose.shape != (n, 3):
                raise ValueError(f"layout_pose must have shape ({n}, 3), got {tuple(layout_pose.shape)}")
            layout_pose = layout_pose.detach().to(anchor.dtype)
        else:
            layout_pose = stage.pose.detach() if self.cfg.detach_refined_pose else stage.pose
        return {
            "equi_logits_anchor": stage.equi_logits_anchor,
            "equi_logits_secondary": stage.equi_logits_secondary,
            "topdown_logits": self.layout_stage(stage, secondary, layout_pose),
            "pose": stage.pose,
            "pose_log_scale": stage.pose_log_scale,
        }

    def pose_stage(self, anchor: torch.Tensor, secondary: Optional[torch.Tensor],
                   pose_guess: Optional[torch.Tensor]) -> PoseStageOutput:
        """Both panoramas through the encoder and the equirect decoder, and SP2's pose from the top-down
        views rendered through the guess."""
        cfg = self.cfg
        if cfg.single_view:
            raise ValueError("a single-view model has no pose stage")
        self._check("anchor", anchor)
        if secondary is None or pose_guess is None:
            raise ValueError("a two-view model needs anchor, secondary and pose_guess")
        self._check("secondary", secondary)
        if secondary.shape != anchor.shape:
            raise ValueError(f"anchor {tuple(anchor.shape)} and secondary {tuple(secondary.shape)} differ in shape")
        n = anchor.shape[0]
        if pose_guess.shape != (n, 3):
            raise ValueError(f"pose_guess must have shape ({n}, 3), got {tuple(pose_guess.shape)}")
        pose_guess = pose_guess.to(anchor.dtype)

        both = torch.cat([anchor, secondary], 0)
        equi_logits, multi = self.equi_decoder(self.encoder(both), both)
        td_a, td_b_guess, ta, tb = self._topdown_views(anchor, secondary, pose_guess)
        if self.pose_head is not None:
            delta, log_scale = self.pose_head(ta[cfg.sp2_layer], tb[cfg.sp2_layer])
            pose = pose2d.add_delta(pose_guess, delta)
        else:
            pose = pose_guess
            log_scale = self.log_scale[None].expand(n, 3)
        return PoseStageOutput(equi_logits[:n], equi_logits[n:], pose, log_scale, pose_guess, multi, td_a, ta,
                               td_b_guess, tb)

    def layout_stage(self, stage: PoseStageOutput, secondary: torch.Tensor, layout_pose: torch.Tensor) -> torch.Tensor:
        """Top-down floor logits (N, 1, S, S): the secondary's image and features warped through
        ``layout_pose`` (N, 3) and fused with the anchor's."""
        td_b, tb = stage.secondary_topdown_guess, stage.secondary_topdown_guess_features
        if self.cfg.use_cp2 and self.pose_head is not None:
            # re-render the secondary view through the layout's pose
            td_b = cp2(secondary, layout_pose, self.grids[-1])
            tb = self.encoder(td_b)
        return self._decode_layout(stage.equi_features, stage.anchor_topdown, td_b, stage.anchor_topdown_features, tb,
                                   layout_pose)

    def layout_given_pose(self, anchor: torch.Tensor, secondary: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """Top-down floor logits through a pose that is given, not refined (test-time passes: the mirror):
        ``layout_stage(pose_stage(anchor, secondary, pose), secondary, pose)`` without SP2, and with each
        top-down view encoded once (the two stages encode the secondary's twice when the poses differ)."""
        both = torch.cat([anchor, secondary], 0)
        _, multi = self.equi_decoder(self.encoder(both), both)
        pose = pose.to(anchor.dtype)
        return self._decode_layout(multi, *self._topdown_views(anchor, secondary, pose), pose)

    def reverse_layout(self, stage: PoseStageOutput, anchor: torch.Tensor, secondary: torch.Tensor,
                       pose: torch.Tensor) -> torch.Tensor:
        """Top-down floor logits in B's grid with B as the anchor through the inverse of ``pose`` (two-way
        fusion), reusing ``stage``'s equirect features (``stage`` from ``pose_stage(anchor, secondary, .)``):
        ``layout_stage(pose_stage(secondary, anchor, inv), anchor, inv)`` without running the panoramas
        through the encoder again."""
        n = anchor.shape[0]
        inv = pose2d.invert(pose.detach().to(torch.float64)).to(anchor.dtype)
        swapped = [torch.cat([m[n:], m[:n]], 0) for m in stage.equi_features]
        return self._decode_layout(swapped, *self._topdown_views(secondary, anchor, inv), inv)

    def _topdown_views(self, anchor: torch.Tensor, secondary: torch.Tensor, pose: torch.Tensor):
        """The anchor's E2P view and the secondary's view through ``pose`` (CP2; E2P without ``use_cp2``),
        encoded in one call: (td_a, td_b, features_a, features_b)."""
        n = anchor.shape[0]
        full = self.grids[-1]
        td_a, td_b = e2p(anchor, full), self._warp(secondary, full, pose if self.cfg.use_cp2 else None)
        feats = self.encoder(torch.cat([td_a, td_b], 0))
        return td_a, td_b, [f[:n] for f in feats], [f[n:] for f in feats]

    def _decode_layout(self, multi: List[torch.Tensor], td_a: torch.Tensor, td_b: torch.Tensor,
                       ta: List[torch.Tensor], tb: List[torch.Tensor], pose: torch.Tensor) -> torch.Tensor:
        """Top-down floor logits from the equirect decoder's features ``multi`` (anchor then secondary along
        the batch), projected into the top-down grids (the secondary's through ``pose`` with ``use_cp2``),
        and both top-down views with their features."""
        n = td_a.shape[0]
        warp_pose = pose if self.cfg.use_cp2 else None
        proj_a = [e2p(m[:n], g) for m, g in zip(multi, self.grids)]
        proj_b = [self._warp(m[n:], g, warp_pose) for m, g in zip(multi, self.grids)]
        return self.topdown_decoder([ta, tb], [proj_a, proj_b], [td_a, td_b])

    def _forward_single(self, anchor: torch.Tensor) -> Dict[str, torch.Tensor]:
        full = self.grids[-1]
        equi_logits, multi = self.equi_decoder(self.encoder(anchor), anchor)
        td_a = e2p(anchor, full)
        ta = self.encoder(td_a)
        proj_a = [e2p(m, g) for m, g in zip(multi, self.grids)]
        return {"equi_logits_anchor": equi_logits, "topdown_logits": self.topdown_decoder([ta], [proj_a], [td_a])}


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
