"""LoFTR-style transformer for SP2: interleaved self and cross attention with linear attention.

Linear attention (Katharopoulos et al.) uses the feature map elu(x) + 1, so the
cost is linear in the number of tokens. It is written with ``matmul`` only (no
einsum), which exports cleanly to ONNX / TensorRT.
"""
from __future__ import annotations

from typing import Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F


def linear_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """q (N, H, L, D), k and v (N, H, S, D) -> (N, H, L, D).

    Computed in float32 even under autocast: the normaliser sums over all tokens
    and overflows float16 for large maps.
    """
    dtype = q.dtype
    with torch.autocast(device_type=q.device.type, enabled=False):
        q = F.elu(q.float()) + 1.0
        k = F.elu(k.float()) + 1.0
        v = v.float()
        s = v.shape[-2]
        v = v / s  # keeps the key-value products in range; undone below
        kv = torch.matmul(k.transpose(-1, -2), v)                          # (N, H, D, D)
        z = 1.0 / (torch.matmul(q, k.sum(dim=-2, keepdim=True).transpose(-1, -2)) + eps)  # (N, H, L, 1)
        out = torch.matmul(q, kv) * z * s
    return out.to(dtype)


class AttentionLayer(nn.Module):
    """One attention layer: message from ``source`` to ``x``, merged through an MLP, residual."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim, bias=False), nn.ReLU(inplace=True), nn.Linear(2 * dim, dim, bias=False))
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)

    def _split(self, t: torch.Tensor) -> torch.Tensor:
        n, l, d = t.shape
        return t.reshape(n, l, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        n, l, d = x.shape
        msg = linear_attention(self._split(self.q_proj(x)), self._split(self.k_proj(source)), self._split(self.v_proj(source)))
        msg = self.norm1(self.merge(msg.transpose(1, 2).reshape(n, l, d)))
        msg = self.norm2(self.mlp(torch.cat([x, msg], -1)))
        return x + msg


class LocalFeatureTransformer(nn.Module):
    """``layers`` repetitions of [self, cross]; both views go through the same weights."""

    def __init__(self, dim: int, heads: int, layers: int) -> None:
        super().__init__()
        self.self_layers = nn.ModuleList(AttentionLayer(dim, heads) for _ in range(layers))
        self.cross_layers = nn.ModuleList(AttentionLayer(dim, heads) for _ in range(layers))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """a (N, L, dim), b (N, S, dim) tokens -> transformed (a, b)."""
        for self_layer, cross_layer in zip(self.self_layers, self.cross_layers):
            a, b = self_layer(a, a), self_layer(b, b)
            a, b = cross_layer(a, b), cross_layer(b, a)
        return a, b
