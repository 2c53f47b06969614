"""Fixed edge-orientation channels computed from the image inside the network.

Real panoramas differ from the synthetic training rooms mostly in appearance (sunlit carpet, glass,
textures, white balance), much less in where their wall-floor and wall-wall edges run. A map of
image-gradient magnitude and orientation, normalised per image, keeps the edges and drops most of the
appearance, so the encoder gets a view of the room that looks alike in both domains.

:class:`EdgeOrientation` maps images (N, 3, H, W) in [0, 1] to three channels (N, 3, H, W):

- ``strength`` = m / (m + mean(m) + 0.01), m the Sobel gradient magnitude of the luminance, mean(m)
  its mean over the image: in [0, 1), about 0.5 at an image's average gradient, and almost unchanged
  when the image's contrast is scaled (a dim or a bright room gives nearly the same map);
- ``strength * cos 2θ`` and ``strength * sin 2θ``, θ the gradient direction (x to the right, y down the
  rows): in [-1, 1]. The doubled angle makes a dark-to-light edge equal a light-to-dark one, so only
  the edge's orientation counts: a vertical edge (wall corner) gives cos 2θ = +1, a horizontal one
  (-1), edges at 45 degrees give sin 2θ = +1 (intensity rising down-right) or -1 (rising up-right).

It holds no learned weights and no state-dict entries (its kernels are non-persistent buffers), so a
model with the channels has the same keys as one without, plus a wider first convolution. Plain
convolutions and element-wise operations only, so it exports to ONNX with the rest of the network.
"""
from __future__ import annotations

from typing import Dict

import torch
import torch.nn as nn
import torch.nn.functional as F

EDGE_CHANNELS = 3  # strength, strength * cos 2θ, strength * sin 2θ
LUMA = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma weights
_EPS = 1e-8  # keeps flat regions (m = 0) finite; far below one grey level's Sobel response squared (~2.5e-4)
# added to the image's mean gradient: an almost flat image (a dark frame, a blank wall filling the view)
# keeps its faint noise faint instead of having it blown up to full strength
_MEAN_FLOOR = 0.01

# the first convolution of a model with the channels, whose extra inputs a warm start zero-fills
ENCODER_FIRST_CONV = "encoder.conv1.weight"


class EdgeOrientation(nn.Module):
    """Images (N, 3, H, W) in [0, 1] -> (N, 3, H, W) edge strength and doubled-angle orientation."""

    def __init__(self) -> None:
        super().__init__()
        sobel_x = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])
        kernel = torch.stack([sobel_x, sobel_x.t()])[:, None]  # (2, 1, 3, 3): d/dx (columns), d/dy (rows, down)
        self.register_buffer("kernel", kernel, persistent=False)
        self.register_buffer("luma", torch.tensor(LUMA).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"EdgeOrientation needs images of shape (N, 3, H, W), got {tuple(x.shape)}")
        # float32 even under autocast: squared gradients of single grey levels underflow in float16
        with torch.autocast(device_type=x.device.type, enabled=False):
            y = (x.float() * self.luma).sum(1, keepdim=True)
            # replicate padding: the encoder also sees top-down views, which do not wrap around like a panorama
            g = F.conv2d(F.pad(y, (1, 1, 1, 1), mode="replicate"), self.kernel)
            gx, gy = g[:, :1], g[:, 1:]
            m2 = gx * gx + gy * gy
            m = torch.sqrt(m2 + _EPS) - _EPS ** 0.5  # exactly 0 where the image is flat
            strength = m / (m + m.mean(dim=(2, 3), keepdim=True) + _MEAN_FLOOR)
            # cos 2θ = (gx² - gy²) / m², sin 2θ = 2 gx gy / m²; zero where there is no gradient
            inv = strength / (m2 + _EPS)
            out = torch.cat([strength, (gx * gx - gy * gy) * inv, 2.0 * gx * gy * inv], 1)
        return out.to(x.dtype)


def widen_first_conv(state: Dict[str, torch.Tensor], target: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """A state dict of a model without edge channels, made to fit ``target`` (one with them).

    Every tensor is kept; the first convolution's weight gets the extra input channels, zero-initialised,
    so the widened model computes exactly what the original did until training moves those weights.
    """
    if ENCODER_FIRST_CONV not in state or ENCODER_FIRST_CONV not in target:
        raise ValueError(f"no {ENCODER_FIRST_CONV} in the state dict to widen")
    old, new = state[ENCODER_FIRST_CONV], target[ENCODER_FIRST_CONV]
    if old.dim() != 4 or new.dim() != 4 or old.shape[0] != new.shape[0] or old.shape[2:] != new.shape[2:] or \
            old.shape[1] >= new.shape[1]:
        raise ValueError(f"cannot widen {ENCODER_FIRST_CONV} from {tuple(old.shape)} to {tuple(new.shape)}")
    wide = torch.zeros_like(new, dtype=old.dtype)
    wide[:, : old.shape[1]] = old
    out = dict(state)
    out[ENCODER_FIRST_CONV] = wide
    return out
