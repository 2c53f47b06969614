"""Sizes, switches and loss weights of PSMNet, as one serialisable dataclass."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, Tuple

from ..geometry.topdown import TopDownGrid
from .resnet import EncoderChannels

# the encoder's stride at each of its outputs: conv1, layer1, layer2, layer3, layer4
ENCODER_STRIDES = (2, 4, 8, 16, 32)


@dataclass
class PSMNetConfig:
    """Everything that fixes the network's shape; saved in every checkpoint.

    The default is a small, CPU-friendly model (see docs/model.md); the paper's
    setting is ``PSMNetConfig.paper()``.
    """

    equi_height: int = 128                      # equirect input H (W = 2H); panoramas are resized to it
    topdown_size: int = 128                     # S of the S x S top-down view
    topdown_fov_deg: float = 160.0              # field of view of the top-down view
    encoder_width: float = 0.5                  # ResNet-18 width multiplier (1.0 = torchvision ResNet-18)
    equi_decoder_channels: Tuple[int, ...] = (128, 64, 32, 16, 8)    # Up-Conv at 1/16 .. 1/1
    topdown_decoder_channels: Tuple[int, ...] = (128, 64, 32, 32, 16)  # Up-Conv at 1/16 .. 1/1
    se_reduction: int = 8
    fusion_weight: float = 0.3                  # projected equirect features at scale i weighted w * (1/3)^i
    sp2_layer: int = 2                          # encoder layer (2 = 1/8, 3 = 1/16) feeding SP2
    transformer_dim: int = 128
    transformer_heads: int = 4
    transformer_layers: int = 2                 # number of [self, cross] pairs
    pose_head_channels: int = 64
    use_cp2: bool = True                        # False: secondary projected by plain E2P (no pose)
    use_sp2: bool = True                        # False: refined pose = guess
    use_se: bool = True                         # False: SE blocks are identities
    single_view: bool = False                   # one panorama in, its own visible layout out
    detach_refined_pose: bool = True            # the layout branch warps through refined.detach()
    edge_channels: bool = False                 # fixed edge-orientation map beside RGB at the encoder input (model/edges.py)
    # the edge channels enter conv1 times this; under Adam it also multiplies the pace of their weights, which a
    # warm start begins at zero and Adam moves by about lr a step (500 steps at 5e-5 left them at 3 % of RGB's)
    edge_gain: float = 1.0
    loss_mu: float = 0.5                        # L_p = mu L1(rot) + (1 - mu) L1(trans)
    loss_lambda: float = 0.5                    # L = (1 - lambda) L_p + lambda L_l
    loss_nll_weight: float = 0.1                # weight of the Laplace NLL of the pose scale
    loss_secondary_only_weight: float = 1.0     # top-down CE weight of the joint floor A does not see (two-view)

    def __post_init__(self) -> None:
        self.equi_decoder_channels = tuple(int(c) for c in self.equi_decoder_channels)
        self.topdown_decoder_channels = tuple(int(c) for c in self.topdown_decoder_channels)
        if self.equi_height <= 0 or self.equi_height % 32:
            raise ValueError(f"equi_height must be a positive multiple of 32, got {self.equi_height}")
        if self.topdown_size <= 0 or self.topdown_size % 32:
            raise ValueError(f"topdown_size must be a positive multiple of 32, got {self.topdown_size}")
        TopDownGrid(self.topdown_size, self.topdown_fov_deg)  # validates the field of view
        if not self.encoder_width > 0:
            raise ValueError(f"encoder_width must be positive, got {self.encoder_width}")
        for name in ("equi_decoder_channels", "topdown_decoder_channels"):
            chans = getattr(self, name)
            if len(chans) != 5 or min(chans) <= 0:
                raise ValueError(f"{name} must be 5 positive channel counts (1/16 .. 1/1), got {chans}")
        if self.sp2_layer not in (2, 3):
            raise ValueError(f"sp2_layer must be 2 (1/8) or 3 (1/16), got {self.sp2_layer}")
        if self.transformer_heads < 1:
            raise ValueError(f"transformer_heads must be >= 1, got {self.transformer_heads}")
        if self.transformer_dim % self.transformer_heads or self.transformer_dim % 4:
            raise ValueError(
                f"transformer_dim ({self.transformer_dim}) must be divisible by 4 and by transformer_heads ({self.transformer_heads})"
            )
        if self.transformer_layers < 0:
            raise ValueError(f"transformer_layers must be >= 0, got {self.transformer_layers}")
        if self.se_reduction <= 0 or self.pose_head_channels < 4:
            raise ValueError("se_reduction must be positive and pose_head_channels >= 4")
        for name in ("loss_mu", "loss_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not isinstance(self.edge_channels, bool):  # a YAML "yes"/"no" string or a 0/1 would hide a typo
            raise ValueError(f"edge_channels must be true or false, got {self.edge_channels!r}")
        if not (isinstance(self.edge_gain, (int, float)) and not isinstance(self.edge_gain, bool) and self.edge_gain > 0):
            raise ValueError(f"edge_gain must be a positive number, got {self.edge_gain!r}")
        if not self.loss_secondary_only_weight > 0:
            raise ValueError(f"loss_secondary_only_weight must be positive, got {self.loss_secondary_only_weight}")

    # ---- derived sizes -------------------------------------------------------------------
    @property
    def equi_width(self) -> int:
        return 2 * self.equi_height

    @property
    def grid(self) -> TopDownGrid:
        return TopDownGrid(self.topdown_size, self.topdown_fov_deg)

    @property
    def encoder_channels(self) -> Tuple[int, int, int, int, int]:
        """Channels of conv1, layer1, layer2, layer3, layer4 (an EncoderChannels, which also carries
        ``edge_channels`` to the encoder)."""
        base = (64, 64, 128, 256, 512)
        return EncoderChannels((max(8, int(round(c * self.encoder_width))) for c in base), self.edge_channels,
                               self.edge_gain)  # type: ignore[return-value]

    # ---- (de)serialisation ---------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["equi_decoder_channels"] = list(self.equi_decoder_channels)
        d["topdown_decoder_channels"] = list(self.topdown_decoder_channels)
        return d

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "PSMNetConfig":
        """Build from a dict; unknown keys are an error (they mean another model version)."""
        if not isinstance(d, dict):
            raise TypeError(f"model config must be a dict, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config field(s): {', '.join(unknown)}")
        return cls(**d)

    def network_dict(self) -> Dict[str, Any]:
        """``to_dict`` without the loss weights: what fixes the weights' meaning (a fine-tune may change the loss)."""
        return {k: v for k, v in self.to_dict().items() if not k.startswith("loss_")}

    @classmethod
    def paper(cls, **overrides: Any) -> "PSMNetConfig":
        """The paper's sizes: 512 x 1024 panoramas, 512 x 512 top-down, full ResNet-18, d=256 x 8 heads x 4."""
        base = dict(
            equi_height=512,
            topdown_size=512,
            encoder_width=1.0,
            equi_decoder_channels=(256, 128, 64, 32, 16),
            topdown_decoder_channels=(256, 128, 64, 32, 16),
            sp2_layer=3,
            transformer_dim=256,
            transformer_heads=8,
            transformer_layers=4,
            pose_head_channels=128,
        )
        base.update(overrides)
        return cls(**base)

    @classmethod
    def tiny(cls, **overrides: Any) -> "PSMNetConfig":
        """A very small model for tests."""
        base = dict(
            equi_height=64,
            topdown_size=64,
            encoder_width=0.25,
            equi_decoder_channels=(32, 16, 16, 8, 8),
            topdown_decoder_channels=(32, 16, 16, 8, 8),
            transformer_dim=32,
            transformer_heads=2,
            transformer_layers=1,
            pose_head_channels=16,
        )
        base.update(overrides)
        return cls(**base)


