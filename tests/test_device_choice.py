"""One owner of device choice: the node's parameter check, the ROS tools and the core agree."""
from __future__ import annotations

import pytest

from psmnet_core.inference import resolve_device as core_resolve
from psmnet_ros.estimator_factory import resolve_device
from psmnet_ros.node import validate_parameter


@pytest.mark.parametrize("device", ["cpu", "cuda", "cuda:0", "mps", "tpu", "cuda:x", ""])
def test_the_node_accepts_exactly_the_devices_the_core_accepts(device):
    try:
        core_resolve(device)
        core_ok = True
    except ValueError:
        core_ok = False
    assert (validate_parameter("device", device) is None) == core_ok


def test_the_ros_tools_get_the_cores_answer_and_its_warning():
    import torch

    assert resolve_device("cpu") == ("cpu", None)
    dev, warning = resolve_device("cuda")
    if torch.cuda.is_available():
        assert dev.startswith("cuda") and warning is None
    else:
        assert dev == "cpu" and "CUDA is not available" in warning
    with pytest.raises(ValueError, match="unsupported device"):
        resolve_device("mps")
