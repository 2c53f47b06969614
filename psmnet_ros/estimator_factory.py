"""Building the estimator the node and the replay run (no ROS import here)."""
from __future__ import annotations

from typing import Any, Dict, Optional, Tuple


def resolve_device(device: str) -> Tuple[str, Optional[str]]:
    """(device to use, warning or None): psmnet_core.inference.resolve_device's answer (the one owner of device
    choice: CUDA falls back to the CPU when it is not available), its warning returned instead of emitted."""
    import warnings

    from psmnet_core.inference import resolve_device as core_resolve

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dev = core_resolve(device)
    warning = next((str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)), None)
    return str(dev), warning


def default_estimator_factory(checkpoint: Optional[str], device: str, options: Dict[str, Any]) -> Any:
    """The PSMNet estimator; ``checkpoint=None`` loads the shipped default model."""
    from psmnet_core.inference import PSMNetEstimator

    return PSMNetEstimator(checkpoint=checkpoint, device=device, **options)
