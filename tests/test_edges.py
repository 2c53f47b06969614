"""The fixed edge-orientation input channels (model/edges.py) and their warm start."""
from __future__ import annotations

import math

import pytest
import torch

from psmnet_core.experiments import train
from psmnet_core.checkpoint import CheckpointError, build_model_from_checkpoint, load_checkpoint, save_checkpoint
from psmnet_core.model import PSMNet, PSMNetConfig
from psmnet_core.model.edges import ENCODER_FIRST_CONV, EdgeOrientation, widen_first_conv


def _image(fn, h: int = 32, w: int = 64) -> torch.Tensor:
    """A grey image (1, 3, h, w) whose value at row r, column c is fn(r, c)."""
    r = torch.arange(h, dtype=torch.float32)[:, None].expand(h, w)
    c = torch.arange(w, dtype=torch.float32)[None, :].expand(h, w)
    return fn(r, c).clamp(0, 1)[None, None].expand(1, 3, h, w).contiguous()


def _at_edge(out: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of each channel over the pixels of ``mask`` (h, w)."""
    return out[0][:, mask].mean(1)


def test_shape_range_and_determinism():
    torch.manual_seed(0)
    x = torch.rand(2, 3, 64, 128)
    layer = EdgeOrientation()
    out = layer(x)
    assert out.shape == (2, 3, 64, 128) and out.dtype == torch.float32
    strength, c2, s2 = out[:, 0], out[:, 1], out[:, 2]
    assert bool((strength >= 0).all()) and bool((strength < 1).all())
    assert bool((c2.abs() <= strength + 1e-6).all()) and bool((s2.abs() <= strength + 1e-6).all())
    # the doubled angle is a unit vector scaled by the strength wherever there is a gradient
    norm = torch.sqrt(c2 ** 2 + s2 ** 2)
    assert torch.allclose(norm, strength, atol=1e-3)
    assert torch.equal(layer(x), out) and torch.equal(EdgeOrientation()(x), out)
    assert layer.state_dict() == {}  # nothing learned, nothing saved: old and new checkpoints share keys
    with pytest.raises(ValueError, match=r"\(N, 3, H, W\)"):
        layer(torch.rand(1, 1, 8, 16))


@pytest.mark.parametrize(
    "name, fn, line, want_cos, want_sin",
    [
        ("vertical step", lambda r, c: (c >= 32).float(), lambda r, c: (c == 31) | (c == 32), 1.0, 0.0),
        ("horizontal step", lambda r, c: (r >= 16).float(), lambda r, c: (r == 15) | (r == 16), -1.0, 0.0),
        # brighter down-right of the line r + c = 40: gradient along (+x, +y) -> 2θ = 90 deg
        ("45 deg, rising down-right", lambda r, c: (r + c >= 40).float(), lambda r, c: (r + c - 39.5).abs() < 1, 0.0, 1.0),
        # brighter up-right of the line c - r = 20: gradient along (+x, -y) -> 2θ = -90 deg
        ("45 deg, rising up-right", lambda r, c: (c - r >= 20).float(), lambda r, c: (c - r - 19.5).abs() < 1, 0.0, -1.0),
    ],
)
def test_known_edges_give_their_orientation(name, fn, line, want_cos, want_sin):
    x = _image(fn)
    out = EdgeOrientation()(x)
    h, w = x.shape[-2:]
    r = torch.arange(h)[:, None].expand(h, w)
    c = torch.arange(w)[None, :].expand(h, w)
    on = line(r, c)
    on[:, :2] = on[:, -2:] = False  # leave the image border out
    on[:2] = on[-2:] = False
    strength, cos2, sin2 = _at_edge(out, on)
    assert strength > 0.9, name  # a lone edge is far above the image's mean gradient
    assert cos2 / strength == pytest.approx(want_cos, abs=0.02), name
    assert sin2 / strength == pytest.approx(want_sin, abs=0.02), name
    flat = out[0][:, ~line(r, c)]
    far = flat[0] < 1e-2  # away from the edge the image is flat: no strength, no orientation
    assert far.float().mean() > 0.8 and bool((flat[1:, far].abs() < 1e-2).all()), name


def test_polarity_and_contrast_do_not_change_the_map():
    torch.manual_seed(1)
    x = torch.rand(1, 3, 32, 64) * 0.5 + 0.25
    layer = EdgeOrientation()
    ref = layer(x)
    # a light-to-dark edge has the same orientation as a dark-to-light one
    assert torch.allclose(layer(1.0 - x), ref, atol=1e-5)
    # halving the contrast around mid-grey (a dull, badly lit room) leaves the normalised map almost unchanged
    assert torch.allclose(layer(0.5 + 0.5 * (x - 0.5)), ref, atol=1e-2)
    # a flat image has no edges at all, and stays finite
    flat = layer(torch.full((1, 3, 16, 32), 0.4))
    assert bool(torch.isfinite(flat).all()) and float(flat.abs().max()) < 1e-6


def test_config_round_trip_and_old_configs_read_as_off():
    cfg = PSMNetConfig.tiny(edge_channels=True)
    back = PSMNetConfig.from_dict(cfg.to_dict())
    assert back == cfg and back.edge_channels is True
    old = PSMNetConfig.tiny().to_dict()
    old.pop("edge_channels")  # a checkpoint written before the field existed
    assert PSMNetConfig.from_dict(old).edge_channels is False
    with pytest.raises(ValueError, match="edge_channels"):
        PSMNetConfig.tiny(edge_channels="yes")
    gained = PSMNetConfig.tiny(edge_channels=True, edge_gain=10.0)
    assert PSMNetConfig.from_dict(gained.to_dict()) == gained
    with pytest.raises(ValueError, match="edge_gain"):
        PSMNetConfig.tiny(edge_channels=True, edge_gain=0.0)
    model = PSMNet(cfg)
    assert model.encoder.conv1.in_channels == 6 and PSMNet(PSMNetConfig.tiny()).encoder.conv1.in_channels == 3


def _pair(cfg: PSMNetConfig, n: int = 2):
    torch.manual_seed(3)
    h = cfg.equi_height
    return torch.rand(n, 3, h, 2 * h), torch.rand(n, 3, h, 2 * h), torch.tensor([[0.3, -0.2, 0.1]] * n)


def test_widened_model_computes_exactly_what_the_original_did():
    torch.manual_seed(0)
    base_cfg = PSMNetConfig.tiny()
    base = PSMNet(base_cfg).eval()
    wide_cfg = PSMNetConfig.tiny(edge_channels=True)
    wide = PSMNet(wide_cfg).eval()
    state = train.warm_start_state(base_cfg, wide_cfg, base.state_dict(), wide.state_dict())
    wide.load_state_dict(state, strict=True)
    w = wide.encoder.conv1.weight
    assert torch.equal(w[:, :3], base.encoder.conv1.weight) and bool((w[:, 3:] == 0).all())
    a, b, g = _pair(base_cfg)
    with torch.no_grad():
        out0, out1 = base(a, b, g), wide(a, b, g)
    for k in out0:
        assert torch.allclose(out0[k], out1[k], atol=1e-6, rtol=0), k
    # the reverse (dropping channels) or any other change is refused, naming the field
    with pytest.raises(ValueError, match="edge_channels"):
        train.warm_start_state(wide_cfg, base_cfg, wide.state_dict(), base.state_dict())
    with pytest.raises(ValueError, match="topdown_size"):
        other = PSMNetConfig.tiny(edge_channels=True, topdown_size=96)
        train.warm_start_state(base_cfg, other, base.state_dict(), PSMNet(other).state_dict())
    with pytest.raises(ValueError, match="cannot widen"):
        widen_first_conv(wide.state_dict(), base.state_dict())


def test_edge_gain_scales_what_conv1_sees_and_warm_starts_alike():
    torch.manual_seed(0)
    base_cfg = PSMNetConfig.tiny()
    base = PSMNet(base_cfg).eval()
    one = PSMNet(PSMNetConfig.tiny(edge_channels=True)).eval()
    ten_cfg = PSMNetConfig.tiny(edge_channels=True, edge_gain=10.0)
    ten = PSMNet(ten_cfg).eval()
    ten.load_state_dict(train.warm_start_state(base_cfg, ten_cfg, base.state_dict(), ten.state_dict()))
    a, b, g = _pair(base_cfg)
    with torch.no_grad():  # zero-initialised edge weights: the gain changes nothing at the start either
        assert torch.allclose(base(a, b, g)["topdown_logits"], ten(a, b, g)["topdown_logits"], atol=1e-6, rtol=0)
        one.load_state_dict(ten.state_dict())
        w = torch.zeros_like(one.encoder.conv1.weight)
        w[:, 3:] = 0.1
        one.encoder.conv1.weight.copy_(w)
        ten.encoder.conv1.weight.copy_(w / 10.0)  # a tenth of the weight on a ten-fold input: the same conv1 output
        x = a[:1]
        assert torch.allclose(one.encoder(x)[0], ten.encoder(x)[0], atol=1e-5)


def test_estimator_refuses_weights_of_the_other_configuration(tmp_path):
    torch.manual_seed(0)
    wide = PSMNet(PSMNetConfig.tiny(edge_channels=True))
    # weights with the edge channels under a config that says there are none
    path = save_checkpoint(tmp_path / "mixed.pt", PSMNetConfig.tiny().to_dict(), wide.state_dict())
    with pytest.raises(CheckpointError, match=r"edge_channels=False \(3 input channels\), the weights have 6"):
        build_model_from_checkpoint(path)
    # and the other way round
    base = PSMNet(PSMNetConfig.tiny())
    path = save_checkpoint(tmp_path / "mixed2.pt", PSMNetConfig.tiny(edge_channels=True).to_dict(), base.state_dict())
    with pytest.raises(CheckpointError, match=r"edge_channels=True \(6 input channels\), the weights have 3"):
        build_model_from_checkpoint(path)
    ok = save_checkpoint(tmp_path / "ok.pt", wide.cfg.to_dict(), wide.state_dict())
    assert build_model_from_checkpoint(load_checkpoint(ok)).cfg.edge_channels is True


def test_edge_model_exports_to_onnx_with_parity(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from psmnet_core.onnx_export import PARITY_TOL, export_onnx

    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny(edge_channels=True)
    path = save_checkpoint(tmp_path / "e.pt", cfg.to_dict(), PSMNet(cfg).state_dict())
    diffs = export_onnx(path, tmp_path / "onnx")["max_abs_diff"]  # both stages, checked against PyTorch
    assert diffs and max(diffs.values()) <= PARITY_TOL


def test_gradient_angle_convention_matches_atan2():
    # one pixel's gradient (gx, gy) = (cos t, sin t) * k for a ramp image along direction t
    for deg in (0, 30, 60, 90, 120, 150):
        t = math.radians(deg)
        x = _image(lambda r, c: 0.5 + 0.01 * (c * math.cos(t) + r * math.sin(t)), 24, 48)
        out = EdgeOrientation()(x)[0, :, 12, 24]
        assert float(out[1] / out[0]) == pytest.approx(math.cos(2 * t), abs=1e-3), deg
        assert float(out[2] / out[0]) == pytest.approx(math.sin(2 * t), abs=1e-3), deg
