"""SP2 (stereo panorama pose) head: top-down features of both views -> pose delta and its uncertainty.

Sine positional encoding, LoFTR-style transformer, concatenation of the two
views, three convolutions, flatten, a fully connected layer for
(dx, dy, dyaw) and one for the log Laplace scale of each component.
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch
import torch.nn as nn

from .position_encoding import PositionEncodingSine
from .transformer import LocalFeatureTransformer

# initial log Laplace scale of (x, y, yaw): about 0.2 camera heights and 0.2 rad, the size of typical guess errors
INITIAL_LOG_SCALE = -1.6
LOG_SCALE_RANGE = (-7.0, 3.0)


class PoseHead(nn.Module):
    def __init__(self, in_channels: int, feat_size: int, dim: int, heads: int, layers: int, channels: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, 1)
        self.pos = PositionEncodingSine(dim, feat_size, feat_size)
        self.transformer = LocalFeatureTransformer(dim, heads, layers)
        # plain conv + ReLU (no BN): pose regression from small batches is steadier without batch statistics
        self.convs = nn.Sequential(
            nn.Conv2d(2 * dim, channels, 3, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, 2, 1), nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels // 2, 3, 2, 1), nn.ReLU(inplace=True),
        )
        out_size = (feat_size + 3) // 4
        flat = (channels // 2) * out_size * out_size
        self.fc_delta = nn.Linear(flat, 3)
        self.fc_log_scale = nn.Linear(flat, 3)
        # start at "no correction, typical uncertainty"
        nn.init.normal_(self.fc_delta.weight, std=1e-3)
        nn.init.zeros_(self.fc_delta.bias)
        nn.init.zeros_(self.fc_log_scale.weight)
        nn.init.constant_(self.fc_log_scale.bias, INITIAL_LOG_SCALE)

    def forward(self, feat_a: torch.Tensor, feat_b: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Top-down features (N, C, s, s) of A and of B (warped through the guess) -> delta (N, 3), log scale (N, 3)."""
        a = self.pos(self.proj(feat_a))
        b = self.pos(self.proj(feat_b))
        n, d, h, w = a.shape
        ta, tb = self.transformer(a.flatten(2).transpose(1, 2), b.flatten(2).transpose(1, 2))
        ta = ta.transpose(1, 2).reshape(n, d, h, w)
        tb = tb.transpose(1, 2).reshape(n, d, h, w)
        x = self.convs(torch.cat([ta, tb], 1)).flatten(1)
        log_scale = self.fc_log_scale(x).clamp(*LOG_SCALE_RANGE)
        return self.fc_delta(x), log_scale


FLAT_LAYERS = ("fc_delta.weight", "fc_log_scale.weight")  # the only weights whose shape follows the grid's size


def resize_flat_layers(state: Dict[str, torch.Tensor], target: Dict[str, torch.Tensor],
                       prefix: str = "pose_head.") -> Dict[str, torch.Tensor]:
    """A state dict whose pose head saw a smaller top-down grid, made to fit ``target``'s (a grid ``f`` times
    as wide, ``f`` a whole number).

    The fully connected layers read the flattened (C, s, s) output of the last convolution; each weight of
    the old s x s grid is spread over its f x f cells of the new grid and divided by f^2, so the new head
    computes on the (C, S, S) features exactly what the old one did on their f x f average pool."""
    out = dict(state)
    for name in FLAT_LAYERS:
        key = prefix + name
        if key not in state or key not in target or state[key].shape == target[key].shape:
            continue
        old, new = state[key], target[key]
        channels = target[prefix + "convs.4.weight"].shape[0]
        s2, big2 = old.shape[1] / channels, new.shape[1] / channels
        s, big = round(s2 ** 0.5), round(big2 ** 0.5)
        if old.shape[0] != new.shape[0] or s * s != s2 or big * big != big2 or big % s:
            raise ValueError(f"cannot resize {key} from {tuple(old.shape)} to {tuple(new.shape)}: the grids "
                             f"({channels} channels) must be square and the new one a whole multiple of the old")
        f = big // s
        w = old.reshape(old.shape[0], channels, s, s).repeat_interleave(f, 2).repeat_interleave(f, 3) / (f * f)
        out[key] = w.reshape(new.shape).to(new.dtype).contiguous()
    return out
