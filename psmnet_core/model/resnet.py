"""ResNet-18 encoder in plain PyTorch, shared by every branch of PSMNet.

Parameter names follow torchvision's ``resnet18`` (``conv1``, ``bn1``,
``layer1.0.conv1``, ``layer2.0.downsample.0`` ...; no ``fc``) so ImageNet weights
saved as a local state-dict file load with :meth:`ResNet18Encoder.load_resnet18_weights`.
A width multiplier shrinks every channel count for the fast default model;
torchvision weights fit only the full-width (1.0) encoder.
"""
from __future__ import annotations

import os
from typing import Iterable, List, Optional, Sequence

import torch
import torch.nn as nn

from .edges import EDGE_CHANNELS, EdgeOrientation

# ImageNet statistics: inputs in [0, 1] are normalised inside the encoder so pretrained weights fit
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class EncoderChannels(tuple):
    """The five encoder widths, plus whether the encoder's input carries the edge channels.

    ``PSMNetConfig.encoder_channels`` returns one; the network builder hands it to
    :class:`ResNet18Encoder` as is, so an input switch of the config reaches the encoder
    without the builder knowing about it. It is a plain tuple in every other respect.
    """

    edge_channels: bool
    edge_gain: float

    def __new__(cls, widths: Iterable[int], edge_channels: bool = False, edge_gain: float = 1.0) -> "EncoderChannels":
        obj = super().__new__(cls, tuple(int(v) for v in widths))
        obj.edge_channels = bool(edge_channels)
        obj.edge_gain = float(edge_gain)
        return obj


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + idt)


class ResNet18Encoder(nn.Module):
    """Images (N, 3, H, W) in [0, 1] -> features at strides 2, 4, 8, 16, 32.

    ``channels`` = (conv1, layer1, layer2, layer3, layer4) widths; torchvision's
    ResNet-18 is (64, 64, 128, 256, 512). ``edge_channels``: the fixed edge-orientation
    map of the image (:class:`.edges.EdgeOrientation`) goes into ``conv1`` beside the
    normalised RGB, which widens ``conv1`` from 3 to 6 input channels.
    """

    TORCHVISION_CHANNELS = (64, 64, 128, 256, 512)

    def __init__(self, channels: Sequence[int] = TORCHVISION_CHANNELS, edge_channels: Optional[bool] = None,
                 edge_gain: Optional[float] = None) -> None:
        super().__init__()
        if edge_channels is None:  # not given: what the channel spec says (EncoderChannels), else plain RGB
            edge_channels = bool(getattr(channels, "edge_channels", False))
        if edge_gain is None:
            edge_gain = float(getattr(channels, "edge_gain", 1.0))
        self.edge_gain = float(edge_gain)
        c = tuple(int(v) for v in channels)
        if len(c) != 5:
            raise ValueError(f"ResNet-18 needs 5 channel counts, got {c}")
        self.channels = c
        self.edges = EdgeOrientation() if edge_channels else None
        self.conv1 = nn.Conv2d(3 + (EDGE_CHANNELS if edge_channels else 0), c[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(c[0], c[1]), BasicBlock(c[1], c[1]))
        self.layer2 = nn.Sequential(BasicBlock(c[1], c[2], 2), BasicBlock(c[2], c[2]))
        self.layer3 = nn.Sequential(BasicBlock(c[2], c[3], 2), BasicBlock(c[3], c[3]))
        self.layer4 = nn.Sequential(BasicBlock(c[3], c[4], 2), BasicBlock(c[4], c[4]))
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        edges = self.edges(x) if self.edges is not None else None  # from the [0, 1] image, before normalising
        x = (x - self.mean) / self.std
        if edges is not None:
            x = torch.cat([x, edges * self.edge_gain if self.edge_gain != 1.0 else edges], 1)
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]

    def load_resnet18_weights(self, path: str | os.PathLike) -> None:
        """Load torchvision-layout ResNet-18 weights from a local state-dict file (never downloads).

        ``fc.*`` keys are ignored; any other missing or unexpected key, or a shape
        mismatch, is an error naming the keys.
        """
        path = os.fspath(path)
        if tuple(self.channels) != self.TORCHVISION_CHANNELS or self.edges is not None:
            raise ValueError(
                f"ResNet-18 weights from {path} fit only the full-width RGB encoder (encoder_width=1.0, channels "
                f"{self.TORCHVISION_CHANNELS}, no edge_channels); this encoder has channels {self.channels}"
                f"{' and edge channels' if self.edges is not None else ''}"
            )
        if not os.path.isfile(path):
            raise FileNotFoundError(f"ResNet-18 weights file not found: {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any failure here means "not a usable state dict"
            raise ValueError(f"cannot read ResNet-18 weights from {path}: {exc}") from exc
        if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise ValueError(f"{path} does not hold a state dict (got {type(state).__name__})")
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        shapes = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
        if missing or unexpected or shapes:
            raise ValueError(
                f"{path} is not a torchvision ResNet-18 state dict: missing {missing[:8]}"
                f"{'...' if len(missing) > 8 else ''}, unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}, "
                f"shape mismatch {shapes[:8]}"
            )
        self.load_state_dict(state, strict=True)
