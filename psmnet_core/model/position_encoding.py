"""2D sine positional encoding for the SP2 transformer (as in LoFTR / DETR).

Channels come in groups of four: sin and cos of the column index, then sin and
cos of the row index, each at a geometric series of frequencies.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn


def sine_position_encoding(dim: int, height: int, width: int) -> torch.Tensor:
    """Encoding (dim, height, width); ``dim`` must be divisible by 4."""
    if dim % 4:
        raise ValueError(f"positional encoding dim must be divisible by 4, got {dim}")
    n_freq = dim // 4
    freqs = torch.exp(torch.arange(n_freq, dtype=torch.float32) * (-math.log(10000.0) / n_freq))
    ys = torch.arange(1, height + 1, dtype=torch.float32)[:, None].expand(height, width)
    xs = torch.arange(1, width + 1, dtype=torch.float32)[None, :].expand(height, width)
    ax = xs[None] * freqs[:, None, None]
    ay = ys[None] * freqs[:, None, None]
    pe = torch.stack([torch.sin(ax), torch.cos(ax), torch.sin(ay), torch.cos(ay)], 1)  # (F, 4, H, W)
    return pe.reshape(dim, height, width)


class PositionEncodingSine(nn.Module):
    """Adds the fixed sine encoding to a (N, dim, H, W) feature map of a fixed size."""

    def __init__(self, dim: int, height: int, width: int) -> None:
        super().__init__()
        self.register_buffer("pe", sine_position_encoding(dim, height, width)[None], persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2:] != self.pe.shape[-2:]:
            raise ValueError(f"feature map {tuple(x.shape[-2:])} does not match the encoding {tuple(self.pe.shape[-2:])}")
        return x + self.pe
