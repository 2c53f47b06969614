"""Warm-starting a model at a larger input size from a checkpoint of the smaller one (train.warm_start_state)."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from psmnet_core.experiments import train
from psmnet_core.model import PSMNet, PSMNetConfig
from psmnet_core.model.pose_head import FLAT_LAYERS, resize_flat_layers


def _models(**big):
    torch.manual_seed(0)
    small_cfg = PSMNetConfig.tiny()
    big_cfg = PSMNetConfig.tiny(**big)
    return small_cfg, PSMNet(small_cfg).eval(), big_cfg, PSMNet(big_cfg).eval()


def test_larger_input_keeps_every_weight_and_spreads_the_pose_head():
    small_cfg, small, big_cfg, big = _models(equi_height=128, topdown_size=128)
    with torch.no_grad():  # fc_log_scale starts at zero: random weights, so that a wrong spread shows
        for layer in (small.pose_head.fc_delta, small.pose_head.fc_log_scale):
            layer.weight.normal_()
    old = small.state_dict()
    state = train.warm_start_state(small_cfg, big_cfg, old, big.state_dict())
    big.load_state_dict(state, strict=True)
    flat = {"pose_head." + k for k in FLAT_LAYERS}
    for k, v in big.state_dict().items():
        if k not in flat:
            assert torch.equal(v, old[k]), k
    assert big.pose_head.fc_delta.weight.shape[1] == 4 * small.pose_head.fc_delta.weight.shape[1]
    # the new layers read the larger grid's 2 x 2 average exactly as the old ones read the small grid
    channels = big.pose_head.convs[4].weight.shape[0]
    side = round((big.pose_head.fc_delta.weight.shape[1] / channels) ** 0.5)
    x = torch.randn(3, channels, side, side)
    pooled = F.avg_pool2d(x, 2).flatten(1)
    for name in ("fc_delta", "fc_log_scale"):
        new_layer, old_layer = getattr(big.pose_head, name), getattr(small.pose_head, name)
        assert torch.allclose(new_layer(x.flatten(1)), old_layer(pooled), atol=1e-5, rtol=0), name
    # and the model runs at its size
    h = big_cfg.equi_height
    with torch.no_grad():
        out = big(torch.rand(1, 3, h, 2 * h), torch.rand(1, 3, h, 2 * h), torch.tensor([[0.3, -0.2, 0.1]]))
    assert out["topdown_logits"].shape[-1] == big_cfg.topdown_size


def test_single_view_model_at_a_larger_size_is_copied_whole():
    torch.manual_seed(0)
    small_cfg, big_cfg = PSMNetConfig.tiny(single_view=True), PSMNetConfig.tiny(single_view=True, equi_height=128,
                                                                                 topdown_size=128)
    small, big = PSMNet(small_cfg), PSMNet(big_cfg)
    state = train.warm_start_state(small_cfg, big_cfg, small.state_dict(), big.state_dict())
    big.load_state_dict(state, strict=True)
    assert all(torch.equal(v, small.state_dict()[k]) for k, v in big.state_dict().items())


def test_larger_input_with_edge_channels_added_too():
    small_cfg, small, big_cfg, big = _models(equi_height=128, topdown_size=128, edge_channels=True)
    big.load_state_dict(train.warm_start_state(small_cfg, big_cfg, small.state_dict(), big.state_dict()), strict=True)
    w = big.encoder.conv1.weight
    assert torch.equal(w[:, :3], small.encoder.conv1.weight) and bool((w[:, 3:] == 0).all())


@pytest.mark.parametrize("sizes, field", [
    (dict(equi_height=96, topdown_size=96), "equi_height"),  # not a whole multiple
    (dict(equi_height=32, topdown_size=32), "equi_height"),  # smaller
    (dict(equi_height=128, topdown_size=128, topdown_fov_deg=120.0), "topdown_fov_deg"),  # another change besides
    (dict(equi_height=128, topdown_size=128, pose_head_channels=8), "pose_head_channels"),  # named, not a shape error
])
def test_other_size_changes_are_refused_naming_the_field(sizes, field):
    small_cfg, small, big_cfg, big = _models(**sizes)
    with pytest.raises(ValueError, match=field):
        train.warm_start_state(small_cfg, big_cfg, small.state_dict(), big.state_dict())


def test_a_size_whose_pose_grid_does_not_grow_by_a_whole_factor_is_refused_naming_the_sizes():
    # SP2 at 1/16: a 96-pixel view's last grid is 2 x 2, a 192-pixel view's 3 x 3
    small_cfg, big_cfg = PSMNetConfig.tiny(topdown_size=96, sp2_layer=3), PSMNetConfig.tiny(topdown_size=192, sp2_layer=3)
    small, big = PSMNet(small_cfg), PSMNet(big_cfg)
    with pytest.raises(ValueError, match=r"64 x 96 -> 64 x 192.*whole multiple"):
        train.warm_start_state(small_cfg, big_cfg, small.state_dict(), big.state_dict())


def test_resize_flat_layers_refuses_a_grid_that_is_no_multiple():
    state = {"pose_head.fc_delta.weight": torch.zeros(3, 8 * 4), "pose_head.convs.4.weight": torch.zeros(8, 16, 3, 3)}
    target = {"pose_head.fc_delta.weight": torch.zeros(3, 8 * 9), "pose_head.convs.4.weight": torch.zeros(8, 16, 3, 3)}
    with pytest.raises(ValueError, match="whole multiple"):
        resize_flat_layers(state, target)


@pytest.mark.parametrize("name", ["psmnet_256", "single_view_256"])
def test_the_256_configs_warm_start_from_the_shipped_weights(name):
    from pathlib import Path

    from psmnet_core.checkpoint import load_checkpoint
    from psmnet_core.experiments.train import load_config

    repo = Path(__file__).resolve().parents[1]
    cfg = load_config(repo / "psmnet_core" / "configs" / f"{name}.yaml")
    big_cfg = PSMNetConfig.from_dict(cfg["model"])
    assert (big_cfg.equi_height, big_cfg.topdown_size) == (256, 256)
    init = load_checkpoint(repo / cfg["train"]["init_from"])
    small_cfg = PSMNetConfig.from_dict(init.config)
    assert (small_cfg.equi_height, small_cfg.topdown_size) == (128, 128)
    big = PSMNet(big_cfg)
    big.load_state_dict(train.warm_start_state(small_cfg, big_cfg, init.state_dict, big.state_dict()), strict=True)
    # the shipped model's last phase, at the new size
    finetune = load_config(repo / "psmnet_core" / "configs" / f"{name.replace('_256', '')}_finetune.yaml")["train"]
    for key in ("steps", "lr", "lr_schedule", "lr_decay_start", "lr_min", "seed", "batch_size"):
        assert cfg["train"][key] == finetune[key], key
