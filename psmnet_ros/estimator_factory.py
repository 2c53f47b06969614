"""Building the estimator the node and the replay run (no ROS import here)."""
from __future__ import annotations

from typing import Any, Dict, Optional, Tuple


def resolve_device(device: str) -> Tuple[str, Optional[str]]:
    """(device to use, warning or None): CUDA falls back to CPU when it is not available."""
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            return "cpu", f"device {device!r} requested but CUDA is not available; running on cpu"
        index = int(device.split(":")[1]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            return "cpu", f"device {device!r} does not exist ({torch.cuda.device_count()} CUDA devices); running on cpu"
    return device, None


def default_estimator_factory(checkpoint: Optional[str], device: str, options: Dict[str, Any]) -> Any:
    """The PSMNet estimator; ``checkpoint=None`` loads the shipped default model."""
    from psmnet_core.inference import PSMNetEstimator

    return PSMNetEstimator(checkpoint=checkpoint, device=device, **options)


def pose_refinements() -> Optional[Tuple[str, ...]]:
    """The estimator's pose-refinement choices, or None when this version of it has none."""
    try:
        from psmnet_core.inference import POSE_REFINEMENTS
    except ImportError:
        return None
    return tuple(POSE_REFINEMENTS)
