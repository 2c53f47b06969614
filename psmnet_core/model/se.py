"""Squeeze-and-excitation channel attention (Hu et al.): per-channel weights from global context.

PSMNet uses it on the concatenation of the two views' features so that each
view's contribution to the fused feature can differ by content.
"""
from __future__ import annotations

import torch
import torch.nn as nn


class SEBlock(nn.Module):
    """x (N, C, H, W) -> x * sigmoid(FC(ReLU(FC(avgpool(x)))))."""

    def __init__(self, channels: int, reduction: int = 8) -> None:
        super().__init__()
        hidden = max(8, channels // reduction)
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = x.mean(dim=(2, 3))
        w = torch.sigmoid(self.fc2(torch.relu(self.fc1(w))))
        return x * w[:, :, None, None]


def make_se(channels: int, reduction: int, enabled: bool) -> nn.Module:
    """An SE block, or an identity when the ablation switch turns SE off."""
    return SEBlock(channels, reduction) if enabled else nn.Identity()
