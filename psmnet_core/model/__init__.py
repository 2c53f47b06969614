"""PSMNet: shared ResNet-18, equirect and top-down branches, CP2 warping, SP2 pose refinement, losses."""
from .config import PSMNetConfig  # noqa: F401
from .losses import psmnet_loss  # noqa: F401
from .psmnet import PSMNet, count_parameters  # noqa: F401
from .resnet import ResNet18Encoder  # noqa: F401

__all__ = ["PSMNetConfig", "PSMNet", "ResNet18Encoder", "psmnet_loss", "count_parameters"]
