"""Top-down branch: fuse the views' top-down features and decode the joint visible layout.

Two kinds of features meet in the anchor's top-down view (CONVENTIONS 5):
- *persp-seg*: the shared encoder's features of the top-down images (E2P of the
  anchor panorama, CP2 of the secondary one), concatenated over the views and
  weighted by SE attention; they are the skips of an Up-Conv decoder;
- *proj-seg*: the equirect decoder's six feature scales warped into the top-down
  view (E2P / CP2), concatenated over the views, SE-weighted, convolved and
  added into the decoder at the matching scale with a gain initialised to
  ``fusion_weight * (1/3)^i`` (i = 0 at full resolution, growing to the coarsest).
"""
from __future__ import annotations

from typing import List, Sequence

import torch
import torch.nn as nn

from .blocks import UpConv, conv_bn_relu
from .se import make_se


class TopDownDecoder(nn.Module):
    def __init__(
        self,
        views: int,
        encoder_channels: Sequence[int],
        equi_feature_channels: Sequence[int],
        decoder_channels: Sequence[int],
        se_reduction: int,
        use_se: bool,
        fusion_weight: float,
    ) -> None:
        super().__init__()
        enc = [views * c for c in encoder_channels]                 # strides 2, 4, 8, 16, 32
        self.persp_se = nn.ModuleList(make_se(c, se_reduction, use_se) for c in enc)
        d = list(decoder_channels)
        stage_out = [d[0]] + d                                       # decoder channels at 1/32 .. 1/1
        self.bottleneck = conv_bn_relu(enc[4], d[0], k=1)
        skips = [enc[3], enc[2], enc[1], enc[0], 3 * views]
        # the two finest stages (1/2, 1/1) use one convolution: they hold most of the pixels
        self.ups = nn.ModuleList(
            UpConv(ci, cs, co, convs=2 if k < 3 else 1) for k, (ci, cs, co) in enumerate(zip(stage_out[:-1], skips, d))
        )
        proj_in = [views * c for c in equi_feature_channels]         # 1/32 .. 1/1
        self.proj_se = nn.ModuleList(make_se(c, se_reduction, use_se) for c in proj_in)
        # 1x1 at the coarsest scale, where the map is only a few pixels wide and the channels are many
        self.proj_conv = nn.ModuleList(
            conv_bn_relu(ci, co, k=1 if j == 0 else 3) for j, (ci, co) in enumerate(zip(proj_in, stage_out))
        )
        n = len(stage_out)
        gains = [fusion_weight * (1.0 / 3.0) ** (n - 1 - j) for j in range(n)]
        self.fusion_gain = nn.Parameter(torch.tensor(gains, dtype=torch.float32))
        self.head = nn.Conv2d(d[-1], 1, 1)

    def forward(
        self,
        persp: List[List[torch.Tensor]],
        proj: List[List[torch.Tensor]],
        images: List[torch.Tensor],
    ) -> torch.Tensor:
        """persp[v][k]: encoder features of view v's top-down image at strides 2..32;
        proj[v][j]: view v's equirect decoder features warped to the top-down scale j (1/32 .. 1/1);
        images[v]: view v's top-down image (N, 3, S, S). Returns the logits (N, 1, S, S)."""
        p = [se(torch.cat([f[k] for f in persp], 1)) for k, se in enumerate(self.persp_se)]
        q = [conv(se(torch.cat([f[j] for f in proj], 1))) for j, (se, conv) in enumerate(zip(self.proj_se, self.proj_conv))]
        x = self.bottleneck(p[4]) + self.fusion_gain[0] * q[0]
        for j, (up, skip) in enumerate(zip(self.ups, [p[3], p[2], p[1], p[0], torch.cat(images, 1)]), start=1):
            x = up(x, skip) + self.fusion_gain[j] * q[j]
        return self.head(x)
