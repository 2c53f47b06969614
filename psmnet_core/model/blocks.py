"""Small convolution blocks shared by the decoders."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class UpConv(nn.Module):
    """x2 bilinear upsampling, concatenation with a skip feature, ``convs`` 3x3 conv-BN-ReLU."""

    def __init__(self, cin: int, cskip: int, cout: int, convs: int = 2) -> None:
        super().__init__()
        layers = [conv_bn_relu(cin + cskip, cout)] + [conv_bn_relu(cout, cout) for _ in range(convs - 1)]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, skip: Optional[torch.Tensor]) -> torch.Tensor:
        size = skip.shape[-2:] if skip is not None else (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        if skip is not None:
            x = torch.cat([x, skip], 1)
        return self.conv(x)
