"""PSMNet shapes, gradients, ablation switches, single-view mode and losses (tiny configs)."""
from __future__ import annotations

import math

import pytest
import torch

from psmnet_core.model import PSMNet, PSMNetConfig, psmnet_loss
from psmnet_core.model.losses import pose_residual
from psmnet_core.model.resnet import ResNet18Encoder
from psmnet_core.model.transformer import linear_attention


def _inputs(n, h, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(n, 3, h, 2 * h, generator=g)
    b = torch.rand(n, 3, h, 2 * h, generator=g)
    p = torch.tensor([[0.4, -0.3, 0.5]]).repeat(n, 1) + 0.1 * torch.rand(n, 3, generator=g)
    return a, b, p


def _batch(out, n, seed=1):
    g = torch.Generator().manual_seed(seed)
    b = {
        "equi_mask_anchor": (torch.rand(out["equi_logits_anchor"].shape, generator=g) > 0.5).float(),
        "topdown_mask": (torch.rand(out["topdown_logits"].shape, generator=g) > 0.5).float(),
    }
    if "pose" in out:
        b["equi_mask_secondary"] = (torch.rand(out["equi_logits_secondary"].shape, generator=g) > 0.5).float()
        b["pose_true"] = torch.tensor([[0.5, -0.2, 0.3]]).repeat(n, 1)
    return b


@pytest.mark.parametrize("h,s,n", [(64, 64, 2), (96, 64, 1), (64, 96, 1)])
def test_output_shapes(h, s, n):
    cfg = PSMNetConfig.tiny(equi_height=h, topdown_size=s)
    m = PSMNet(cfg).eval()
    a, b, p = _inputs(n, h)
    with torch.no_grad():
        out = m(a, b, p)
    assert out["equi_logits_anchor"].shape == (n, 1, h, 2 * h)
    assert out["equi_logits_secondary"].shape == (n, 1, h, 2 * h)
    assert out["topdown_logits"].shape == (n, 1, s, s)
    assert out["pose"].shape == (n, 3) and out["pose_log_scale"].shape == (n, 3)
    # the model accepts other equirect sizes than its nominal one (same top-down size)
    a2, b2, _ = _inputs(n, h + 32)
    with torch.no_grad():
        out2 = m(a2, b2, p)
    assert out2["equi_logits_anchor"].shape == (n, 1, h + 32, 2 * h + 64)
    assert out2["topdown_logits"].shape == (n, 1, s, s)


def test_bad_inputs_are_rejected():
    m = PSMNet(PSMNetConfig.tiny()).eval()
    a, b, p = _inputs(1, 64)
    with pytest.raises(ValueError, match="W = 2H"):
        m(a[..., :100], b[..., :100], p)
    with pytest.raises(ValueError, match="pose_guess"):
        m(a, b, p[:, :2])
    with pytest.raises(ValueError, match="needs anchor, secondary"):
        m(a)


def test_refined_pose_starts_near_the_guess_and_is_guess_plus_delta():
    m = PSMNet(PSMNetConfig.tiny()).eval()
    a, b, p = _inputs(2, 64)
    with torch.no_grad():
        out = m(a, b, p)
    res = pose_residual(out["pose"], p)
    assert res.abs().max() < 0.05  # the delta head starts near zero
    assert not torch.equal(out["pose"], p)


def _grad_report(model):
    return {name: (p.grad is not None and bool(p.grad.abs().sum() > 0)) for name, p in model.named_parameters()}


def test_every_block_gets_gradient_from_the_total_loss():
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny()
    m = PSMNet(cfg).train()
    a, b, p = _inputs(2, 64)
    out = m(a, b, p)
    loss = psmnet_loss(out, _batch(out, 2), cfg)
    assert set(loss) >= {"total", "pose", "rot_l1", "trans_l1", "layout", "equi_ce", "topdown_ce", "nll"}
    loss["total"].backward()
    got = _grad_report(m)
    without = [n for n, ok in got.items() if not ok]
    assert not without, f"parameters without gradient: {without[:10]}"
    for block in ("encoder", "equi_decoder", "topdown_decoder", "pose_head.transformer", "pose_head.fc_delta",
                  "pose_head.fc_log_scale", "topdown_decoder.persp_se", "topdown_decoder.proj_se", "topdown_decoder.fusion_gain"):
        assert any(ok for n, ok in got.items() if n.startswith(block)), block


def test_layout_loss_reaches_the_pose_through_cp2_when_not_detached():
    """With detach_refined_pose=False the top-down CE alone moves SP2 and the pose guess, i.e. CP2 is differentiable."""
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny(detach_refined_pose=False)
    m = PSMNet(cfg).train()
    a, b, p = _inputs(2, 64)
    p = p.clone().requires_grad_(True)
    out = m(a, b, p)
    tgt = (torch.rand(out["topdown_logits"].shape, generator=torch.Generator().manual_seed(3)) > 0.5).float()
    torch.nn.functional.binary_cross_entropy_with_logits(out["topdown_logits"], tgt).backward()
    assert p.grad is not None and p.grad.abs().sum() > 0
    assert m.pose_head.fc_delta.weight.grad.abs().sum() > 0

    # detached (the default): the top-down loss does not reach the pose head's delta
    m2 = PSMNet(PSMNetConfig.tiny()).train()
    out2 = m2(a, b, p.detach())
    torch.nn.functional.binary_cross_entropy_with_logits(out2["topdown_logits"], tgt).backward()
    g = m2.pose_head.fc_delta.weight.grad
    assert g is None or g.abs().sum() == 0


def test_cp2_path_gradient_matches_finite_differences_of_the_pose():
    """d(top-down logits)/d(pose) through CP2 agrees with a central difference (float64)."""
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny(detach_refined_pose=False, use_sp2=False)
    m = PSMNet(cfg).double().eval()
    a, b, p = _inputs(1, 64)
    a, b, p = a.double(), b.double(), p.double().requires_grad_(True)
    w = torch.rand(1, 1, 64, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    f = lambda q: (m(a, b, q)["topdown_logits"] * w).sum()  # noqa: E731
    f(p).backward()
    for k in range(3):
        e = torch.zeros_like(p)
        e[0, k] = 1e-7
        with torch.no_grad():
            fd = (f(p + e) - f(p - e)) / 2e-7
        assert p.grad[0, k].item() == pytest.approx(fd.item(), rel=1e-3, abs=1e-6)
    assert p.grad.abs().sum() > 0


@pytest.mark.parametrize(
    "switches",
    [dict(use_cp2=False), dict(use_sp2=False), dict(use_se=False), dict(use_cp2=False, use_sp2=False, use_se=False),
     dict(sp2_layer=3), dict(detach_refined_pose=False), dict(edge_channels=True)],
)
def test_ablation_switches_run_forward_and_backward(switches):
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny(**switches)
    m = PSMNet(cfg).train()
    a, b, p = _inputs(2, 64)
    out = m(a, b, p)
    loss = psmnet_loss(out, _batch(out, 2), cfg)["total"]
    assert torch.isfinite(loss)
    loss.backward()
    assert m.encoder.conv1.weight.grad.abs().sum() > 0
    if not cfg.use_sp2:
        assert m.pose_head is None
        assert torch.equal(out["pose"], p)
        assert m.log_scale.grad.abs().sum() > 0  # the NLL still trains the constant uncertainty
    if not cfg.use_se:
        assert not any("se" in n.split(".")[1] for n, _ in m.topdown_decoder.named_parameters(prefix="x") if "_se" in n)


def test_no_cp2_makes_the_layout_independent_of_the_pose():
    torch.manual_seed(0)
    m = PSMNet(PSMNetConfig.tiny(use_cp2=False, use_sp2=False)).eval()
    a, b, p = _inputs(1, 64)
    with torch.no_grad():
        l1 = m(a, b, p)["topdown_logits"]
        l2 = m(a, b, p + torch.tensor([[0.5, 0.5, 1.0]]))["topdown_logits"]
        m_cp2 = PSMNet(PSMNetConfig.tiny(use_sp2=False)).eval()
        l3 = m_cp2(a, b, p)["topdown_logits"]
        l4 = m_cp2(a, b, p + torch.tensor([[0.5, 0.5, 1.0]]))["topdown_logits"]
    assert torch.allclose(l1, l2)
    assert not torch.allclose(l3, l4)


def test_single_view_mode():
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny(single_view=True)
    m = PSMNet(cfg).train()
    a, b, p = _inputs(2, 64)
    out = m(a)
    assert set(out) == {"equi_logits_anchor", "topdown_logits"}
    assert out["equi_logits_anchor"].shape == (2, 1, 64, 128) and out["topdown_logits"].shape == (2, 1, 64, 64)
    loss = psmnet_loss(out, _batch(out, 2), cfg)
    assert set(loss) == {"total", "layout", "equi_ce", "topdown_ce"}
    loss["total"].backward()
    assert all(ok for ok in _grad_report(m).values())
    with pytest.raises(ValueError, match="single-view"):
        m(a, b, p)


def test_pose_loss_wraps_the_rotation_and_follows_the_weights():
    out = {
        "pose": torch.tensor([[0.0, 0.0, math.pi - 0.05]]),
        "pose_log_scale": torch.zeros(1, 3),
        "equi_logits_anchor": torch.zeros(1, 1, 2, 4), "equi_logits_secondary": torch.zeros(1, 1, 2, 4),
        "topdown_logits": torch.zeros(1, 1, 2, 2),
    }
    batch = {
        "pose_true": torch.tensor([[0.3, -0.1, -math.pi + 0.05]]),
        "equi_mask_anchor": torch.ones(1, 1, 2, 4), "equi_mask_secondary": torch.zeros(1, 1, 2, 4),
        "topdown_mask": torch.ones(1, 1, 2, 2),
    }
    l = psmnet_loss(out, batch, {"mu": 0.5, "lam": 0.5, "nll": 0.0})
    assert l["rot_l1"].item() == pytest.approx(0.1, abs=1e-5)  # wrapped, not 2 pi - 0.1
    assert l["trans_l1"].item() == pytest.approx(0.2, abs=1e-6)
    assert l["pose"].item() == pytest.approx(0.15, abs=1e-5)
    ce = math.log(2.0)
    assert l["layout"].item() == pytest.approx(2 * ce, abs=1e-5)
    assert l["total"].item() == pytest.approx(0.5 * 0.15 + 0.5 * 2 * ce, abs=1e-5)
    l2 = psmnet_loss(out, batch, {"mu": 1.0, "lam": 0.0, "nll": 1.0})
    assert l2["total"].item() == pytest.approx(0.1 + l2["nll"].item(), abs=1e-5)
    # Laplace NLL with b = 1: mean |r|
    assert l2["nll"].item() == pytest.approx((0.3 + 0.1 + 0.1) / 3, abs=1e-5)
    with pytest.raises(KeyError, match="pose_true"):
        psmnet_loss(out, {k: v for k, v in batch.items() if k != "pose_true"})


def test_linear_attention_matches_the_quadratic_form():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, 7, 4, generator=g) for _ in range(3))
    fq, fk = torch.nn.functional.elu(q) + 1, torch.nn.functional.elu(k) + 1
    w = fq @ fk.transpose(-1, -2)
    ref = (w / w.sum(-1, keepdim=True)) @ v
    assert torch.allclose(linear_attention(q, k, v), ref, atol=1e-5)


def test_encoder_has_torchvision_names_and_loads_a_local_state_dict(tmp_path):
    enc = ResNet18Encoder()
    names = set(enc.state_dict())
    for key in ("conv1.weight", "bn1.running_mean", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
                "layer4.1.bn2.num_batches_tracked"):
        assert key in names
    assert sum(p.numel() for p in enc.parameters()) == 11176512  # torchvision resnet18 minus fc (11689512 - 513000)
    src = ResNet18Encoder()
    state = {k: v + 1.0 if v.is_floating_point() else v for k, v in src.state_dict().items()}
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    path = tmp_path / "r18.pth"
    torch.save(state, path)
    enc.load_resnet18_weights(path)
    assert torch.equal(enc.layer3[0].conv1.weight, state["layer3.0.conv1.weight"])
    del state["layer1.0.bn1.weight"]
    state["extra.weight"] = torch.zeros(1)
    torch.save(state, path)
    with pytest.raises(ValueError, match="missing.*layer1.0.bn1.weight.*unexpected.*extra.weight"):
        enc.load_resnet18_weights(path)
    with pytest.raises(ValueError, match="full-width"):
        ResNet18Encoder((32, 32, 64, 128, 256)).load_resnet18_weights(path)
    with pytest.raises(ValueError, match="edge channels"):  # ImageNet weights have an RGB-only first conv
        ResNet18Encoder(edge_channels=True).load_resnet18_weights(path)
    with pytest.raises(FileNotFoundError):
        enc.load_resnet18_weights(tmp_path / "none.pth")


def test_config_round_trip_and_validation():
    cfg = PSMNetConfig.tiny(use_se=False)
    assert PSMNetConfig.from_dict(cfg.to_dict()) == cfg
    edges = PSMNetConfig.tiny(edge_channels=True)
    assert PSMNetConfig.from_dict(edges.to_dict()) == edges and edges.encoder_channels.edge_channels
    assert not cfg.encoder_channels.edge_channels and tuple(edges.encoder_channels) == tuple(cfg.encoder_channels)
    with pytest.raises(ValueError, match="unknown model config"):
        PSMNetConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="multiple of 32"):
        PSMNetConfig(equi_height=100)
    with pytest.raises(ValueError, match="field of view"):
        PSMNetConfig(topdown_fov_deg=180)


def test_linear_attention_stays_finite_in_half_precision():
    """The token-sum normaliser overflows float16 for large maps; the attention computes in float32."""
    g = torch.Generator().manual_seed(0)
    q, k, v = (3.0 * torch.randn(1, 2, 4096, 32, generator=g) + 4.0 for _ in range(3))
    ref = linear_attention(q, k, v)
    out = linear_attention(q.half(), k.half(), v.half())
    assert out.dtype == torch.float16 and torch.isfinite(out).all()
    assert torch.allclose(out.float(), ref, rtol=2e-2, atol=2e-2)


def test_the_layout_stage_uses_the_pose_it_is_handed():
    torch.manual_seed(0)
    m = PSMNet(PSMNetConfig.tiny()).eval()
    a, b, p = _inputs(2, 64)
    fixed = torch.tensor([[0.9, 0.2, -0.4], [0.1, -0.6, 0.2]])
    with torch.no_grad():
        plain = m(a, b, p)
        stage = m.pose_stage(a, b, p)
        through_sp2 = m.layout_stage(stage, b, stage.pose)
        through_fixed = m.layout_stage(stage, b, fixed)
    # the two stages in a row are the forward
    assert torch.equal(stage.pose, plain["pose"]) and torch.equal(stage.equi_logits_anchor, plain["equi_logits_anchor"])
    assert torch.allclose(through_sp2, plain["topdown_logits"], atol=1e-6)
    assert stage.equi_logits_secondary.shape == plain["equi_logits_secondary"].shape
    # the secondary is re-rendered through the handed pose, so the layout changes with it
    assert not torch.allclose(through_fixed, plain["topdown_logits"])


def test_layout_pose_steers_only_the_layout_and_keeps_sp2_pose_for_the_loss():
    torch.manual_seed(0)
    m = PSMNet(PSMNetConfig.tiny()).eval()
    a, b, p = _inputs(2, 64)
    fixed = torch.tensor([[0.9, 0.2, -0.4], [0.1, -0.6, 0.2]])
    with torch.no_grad():
        plain = m(a, b, p)
        via_stages = m.layout_stage(m.pose_stage(a, b, p), b, fixed)
        via_layout = m(a, b, p, layout_pose=fixed)
    # the layout is the one the stages give through that pose, the reported pose stays SP2's
    assert torch.allclose(via_layout["topdown_logits"], via_stages, atol=1e-6)
    assert torch.equal(via_layout["pose"], plain["pose"])
    assert not torch.allclose(via_layout["topdown_logits"], plain["topdown_logits"])
    with pytest.raises(ValueError, match="layout_pose"):
        m(a, b, p, layout_pose=fixed[:1])


def test_secondary_only_weight_scales_the_top_down_loss_where_only_b_adds_floor():
    from psmnet_core.model.losses import secondary_only_weight

    torch.manual_seed(0)
    n, s = 2, 8
    joint = torch.zeros(n, 1, s, s)
    joint[:, :, 2:6, 1:7] = 1.0
    own = torch.zeros(n, 1, s, s)
    own[:, :, 2:6, 1:4] = 1.0  # A sees the left half of the joint floor
    w = secondary_only_weight({"topdown_mask": joint, "topdown_mask_anchor": own}, 3.0)
    assert torch.equal(w[:, :, 2:6, 4:7], torch.full((n, 1, 4, 3), 3.0))
    assert float(w.sum()) == n * (s * s + 2.0 * 12)  # 3 only on the 12 pixels per sample A lacks
    assert secondary_only_weight({"topdown_mask": joint}, 1.0) is None  # the paper's loss needs no A mask
    out = {"topdown_logits": torch.randn(n, 1, s, s), "equi_logits_anchor": torch.randn(n, 1, 4, 8),
           "equi_logits_secondary": torch.randn(n, 1, 4, 8), "pose": torch.zeros(n, 3), "pose_log_scale": torch.zeros(n, 3)}
    batch = {"topdown_mask": joint, "topdown_mask_anchor": own, "equi_mask_anchor": torch.ones(n, 1, 4, 8),
             "equi_mask_secondary": torch.ones(n, 1, 4, 8), "pose_true": torch.zeros(n, 3)}
    plain = psmnet_loss(out, batch, {"b": 1.0})["topdown_ce"]
    heavy = psmnet_loss(out, batch, {"b": 3.0})["topdown_ce"]
    per_px = torch.nn.functional.binary_cross_entropy_with_logits(out["topdown_logits"], joint, reduction="none")
    assert torch.allclose(plain, per_px.mean())
    assert torch.allclose(heavy, (per_px * w).mean())
    assert torch.allclose(psmnet_loss(out, batch, PSMNetConfig(loss_secondary_only_weight=3.0))["topdown_ce"], heavy)
    single = {"topdown_logits": out["topdown_logits"], "equi_logits_anchor": out["equi_logits_anchor"]}
    assert torch.allclose(psmnet_loss(single, batch, {"b": 3.0})["topdown_ce"], plain)  # single view: unweighted
    with pytest.raises(KeyError, match="topdown_mask_anchor"):
        psmnet_loss(out, {k: v for k, v in batch.items() if k != "topdown_mask_anchor"}, {"b": 3.0})
    with pytest.raises(ValueError, match="loss_secondary_only_weight"):
        PSMNetConfig(loss_secondary_only_weight=0.0)
    with pytest.raises(ValueError, match="loss_secondary_only_weight"):
        psmnet_loss(out, batch, {"b": -1.0})


@pytest.mark.parametrize("switches", [dict(), dict(use_cp2=False), dict(use_sp2=False), dict(edge_channels=True)])
def test_the_given_pose_and_reverse_passes_equal_the_two_stages(switches):
    """layout_given_pose (the mirror's pass) and reverse_layout (two-way's) skip work, not results."""
    from psmnet_core.geometry import pose2d

    torch.manual_seed(0)
    m = PSMNet(PSMNetConfig.tiny(**switches)).eval()
    a, b, p = _inputs(2, 64)
    pose = torch.tensor([[0.9, 0.2, -0.4], [0.1, -0.6, 2.2]])
    inv = pose2d.invert(pose.double()).float()
    with torch.no_grad():
        given = m.layout_given_pose(a, b, pose)
        ref = m.layout_stage(m.pose_stage(a, b, pose), b, pose)
        reverse = m.reverse_layout(m.pose_stage(a, b, p), a, b, pose)  # any guess: only its features are reused
        ref_rev = m.layout_stage(m.pose_stage(b, a, inv), a, inv)
    assert torch.allclose(given, ref, atol=1e-5) and torch.allclose(reverse, ref_rev, atol=1e-5)
    if m.cfg.use_cp2:  # the pose matters, so the comparison could fail
        assert not torch.allclose(reverse, ref, atol=1e-3)
        assert not torch.allclose(m.layout_given_pose(a, b, pose + 0.3), ref, atol=1e-3)
