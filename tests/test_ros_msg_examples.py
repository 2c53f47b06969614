"""The YAML message examples in msg_examples/ are valid input: they fill the real message types and convert."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from psmnet_ros.pair_processing import prepare_pair

EXAMPLES = Path(__file__).resolve().parents[1] / "msg_examples"


def _fill(msg, values):
    """Set the fields of an rclpy message from YAML values, as ``ros2 topic pub`` does; unknown keys fail."""
    fields = msg.get_fields_and_field_types()
    for key, value in values.items():
        assert key in fields, f"{type(msg).__name__} has no field {key!r}"
        current = getattr(msg, key)
        if hasattr(current, "get_fields_and_field_types"):
            _fill(current, value)
        else:
            setattr(msg, key, value)
    return msg


def _load(name, cls):
    return _fill(cls(), yaml.safe_load((EXAMPLES / name).read_text()))


def test_yaml_examples_make_a_valid_pair():
    pytest.importorskip("rclpy")
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CompressedImage, Image

    anchor = _load("anchor_image.yaml", Image)
    secondary = _load("secondary_image_compressed.yaml", CompressedImage)
    pose = _load("pose_guess.yaml", PoseStamped)
    pair = prepare_pair(anchor, secondary, pose)
    assert pair.anchor_rgb.shape == pair.secondary_rgb.shape == (2, 4, 3)
    assert tuple(pair.anchor_rgb[0, 0]) == (200, 40, 20) and tuple(pair.secondary_rgb[1, 3]) == (20, 60, 220)
    np.testing.assert_allclose(pair.guess, [2.1, -0.4, 0.5], atol=1e-5)
    assert pair.frame_id == "anchor_pano" and pair.stamp_ns == 1_700_000_000 * 10**9


@pytest.mark.skipif(not (EXAMPLES / "example_bag").is_dir(), reason="example bag not built")
def test_example_bag_is_small_and_has_its_ground_truth():
    bag = EXAMPLES / "example_bag"
    size = sum(f.stat().st_size for f in bag.iterdir())
    assert size < 5e6
    truth = yaml.safe_load((bag / "ground_truth.json").read_text())
    assert 4 <= len(truth["pairs"]) <= 6
    for p in truth["pairs"]:
        assert len(p["joint_layout"]) >= 3 and set(p["pose_true"]) == {"x", "y", "yaw"}
