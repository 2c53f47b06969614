"""Equirectangular branch: encoder features -> Up-Conv decoder -> floor logits and multi-scale features."""
from __future__ import annotations

from typing import List, Sequence, Tuple

import torch
import torch.nn as nn

from .blocks import UpConv


class EquiDecoder(nn.Module):
    """Decodes ResNet features (strides 2..32) of a panorama into floor-segmentation logits.

    Returns the logits (N, 1, H, W) and the decoder features at six scales,
    coarsest first: [1/32 (encoder layer4), 1/16, 1/8, 1/4, 1/2, 1/1]; these are
    warped into the top-down view by E2P / CP2.
    """

    def __init__(self, encoder_channels: Sequence[int], decoder_channels: Sequence[int]) -> None:
        super().__init__()
        c0, c1, c2, c3, c4 = encoder_channels
        d = list(decoder_channels)
        skips = [c3, c2, c1, c0, 3]  # the last stage sees the image itself for sharp boundaries
        ins = [c4] + d[:-1]
        # the two finest stages (1/2, 1/1) use one convolution: they hold most of the pixels
        self.ups = nn.ModuleList(
            UpConv(ci, cs, co, convs=2 if k < 3 else 1) for k, (ci, cs, co) in enumerate(zip(ins, skips, d))
        )
        self.head = nn.Conv2d(d[-1], 1, 1)
        self.feature_channels = [c4] + d

    def forward(self, feats: List[torch.Tensor], image: torch.Tensor) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        f0, f1, f2, f3, f4 = feats
        x = f4
        multi = [x]
        for up, skip in zip(self.ups, [f3, f2, f1, f0, image]):
            x = up(x, skip)
            multi.append(x)
        return self.head(x), multi
