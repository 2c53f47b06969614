"""PSMNetEstimator: loading, input checks, metre conversions, covariance, batching, devices."""
from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest
import torch

from psmnet_core import inference
from psmnet_core.checkpoint import CheckpointError, save_checkpoint
from psmnet_core.estimate import PairEstimate
from psmnet_core.inference import PSMNetEstimator
from psmnet_core.model import PSMNet, PSMNetConfig


@pytest.fixture(scope="module")
def ckpt_path(tmp_path_factory):
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny()
    model = PSMNet(cfg)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, cfg.to_dict(), model.state_dict(), {"steps": 0, "data": "random init"})
    return path


def _pano(h, seed):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h // 8, h // 4, 3), dtype=np.uint8)
    return cv2.resize(img, (2 * h, h), interpolation=cv2.INTER_LINEAR)


def test_estimate_converts_to_metres(ckpt_path):
    est = PSMNetEstimator(ckpt_path, mirror_tta=False)  # one pass, compared with the raw model below
    assert est.metadata["steps"] == 0
    a, b = _pano(128, 1), _pano(128, 2)
    guess, h = np.array([1.2, -0.6, 0.4]), 1.5
    res = est.estimate(a, b, guess, h)
    assert isinstance(res, PairEstimate)
    # the same computation by hand on the raw model, in camera-height units
    ta = torch.from_numpy(cv2.resize(a, (128, 64), interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None].float() / 255
    tb = torch.from_numpy(cv2.resize(b, (128, 64), interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        out = est.model(ta, tb, torch.tensor([[1.2 / h, -0.6 / h, 0.4]]))
    p = out["pose"][0].double().numpy()
    assert np.allclose(res.pose, [p[0] * h, p[1] * h, p[2]], atol=1e-5)
    bsc = np.exp(out["pose_log_scale"][0].double().numpy())
    assert np.allclose(np.diag(res.covariance), 2 * bsc**2 * [h * h, h * h, 1.0], rtol=1e-5)
    assert np.allclose(res.covariance, np.diag(np.diag(res.covariance)))
    assert np.allclose(res.topdown_prob, torch.sigmoid(out["topdown_logits"][0, 0]).numpy(), atol=1e-5)
    assert res.topdown_prob.shape == (64, 64)
    assert set(res.timing_ms) >= {"preprocess_ms", "model_ms", "postprocess_ms", "total_ms"}
    assert -math.pi < res.pose[2] <= math.pi
    j = res.to_json("p0")
    assert j["id"] == "p0" and len(j["pose_covariance"]) == 3


def test_layout_polygon_is_in_metres(ckpt_path):
    """A model whose top-down output is all floor gives the whole view: a square of side 2 tan(FoV/2) h
    (A's view alone: two-way would take the layout from a canvas twice as wide)."""
    est = PSMNetEstimator(ckpt_path, two_way=False)
    head = est.model.topdown_decoder.head
    with torch.no_grad():
        head.weight.zero_()
        head.bias.fill_(10.0)
    h = 1.7
    res = est.estimate(_pano(64, 3), _pano(64, 4), (0.5, 0.2, 0.1), h)
    assert res.layout_error is None and len(res.layout) >= 4
    side = 2 * math.tan(math.radians(est.cfg.topdown_fov_deg) / 2) * h
    x, y = res.layout[:, 0], res.layout[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
    assert area == pytest.approx(side**2, rel=0.06)
    assert np.abs(res.layout).max() == pytest.approx(side / 2, rel=0.05)
    # and an all-wall output gives an empty layout with a reason, not an exception
    with torch.no_grad():
        head.bias.fill_(-10.0)
    res = est.estimate(_pano(64, 3), _pano(64, 4), (0.5, 0.2, 0.1), h)
    assert res.layout.shape == (0, 2) and res.layout_error


def test_any_2to1_size_is_accepted_and_resized_with_inter_area(ckpt_path):
    est = PSMNetEstimator(ckpt_path)
    big_a, big_b = _pano(256, 5), _pano(256, 6)
    small = lambda im: cv2.resize(im, (128, 64), interpolation=cv2.INTER_AREA)  # noqa: E731
    r1 = est.estimate(big_a, big_b, (1.0, 0.0, 0.0), 1.6)
    r2 = est.estimate(small(big_a), small(big_b), (1.0, 0.0, 0.0), 1.6)
    assert np.allclose(r1.pose, r2.pose) and np.allclose(r1.topdown_prob, r2.topdown_prob)
    r3 = est.estimate(_pano(96, 5), _pano(64, 6), (1.0, 0.0, 0.0), 1.6)  # sizes may differ between the two
    assert r3.topdown_prob.shape == (64, 64)


@pytest.mark.parametrize(
    "anchor,pose,height,match",
    [
        (np.zeros((64, 100, 3), np.uint8), (0, 0, 0), 1.5, "width = 2 x height"),
        (np.zeros((64, 128), np.uint8), (0, 0, 0), 1.5, r"\(H, W, 3\)"),
        (np.zeros((64, 128, 3), np.float32), (0, 0, 0), 1.5, "uint8"),
        (np.zeros((64, 128, 3), np.uint8), (np.nan, 0, 0), 1.5, "finite"),
        (np.zeros((64, 128, 3), np.uint8), (0, np.inf, 0), 1.5, "finite"),
        (np.zeros((64, 128, 3), np.uint8), (0, 0), 1.5, "three numbers"),
        (np.zeros((64, 128, 3), np.uint8), (0, 0, 0), 0.0, "camera_height"),
        (np.zeros((64, 128, 3), np.uint8), (0, 0, 0), float("nan"), "camera_height"),
    ],
)
def test_bad_inputs_raise_clear_value_errors(ckpt_path, anchor, pose, height, match):
    est = PSMNetEstimator(ckpt_path)
    with pytest.raises(ValueError, match=match):
        est.estimate(anchor, _pano(64, 1), pose, height)


def test_estimate_batch_matches_single_estimates(ckpt_path):
    est = PSMNetEstimator(ckpt_path)
    items = [
        {"anchor_rgb": _pano(128, 10 + i), "secondary_rgb": _pano(128, 20 + i), "pose_guess": (0.3 * i, -0.2, 0.1 * i), "camera_height": 1.4 + 0.1 * i}
        for i in range(3)
    ]
    batch = est.estimate_batch(items)
    assert len(batch) == 3
    for item, res in zip(items, batch):
        one = est.estimate(item["anchor_rgb"], item["secondary_rgb"], item["pose_guess"], item["camera_height"])
        assert np.allclose(one.pose, res.pose, atol=1e-5)
        assert np.allclose(one.topdown_prob, res.topdown_prob, atol=1e-5)
        assert res.timing_ms["batch_size"] == 3
    tuples = est.estimate_batch([(it["anchor_rgb"], it["secondary_rgb"], it["pose_guess"], it["camera_height"]) for it in items])
    assert np.allclose(tuples[1].pose, batch[1].pose)
    bad = items[:1] + [{**items[1], "pose_guess": (0, float("nan"), 0)}]
    with pytest.raises(ValueError, match="pair 1: pose_guess must be finite"):
        est.estimate_batch(bad)
    with pytest.raises(ValueError, match="pair 0: missing field 'camera_height'"):
        est.estimate_batch([{k: v for k, v in items[0].items() if k != "camera_height"}])


def test_cuda_falls_back_to_cpu_with_a_warning(ckpt_path):
    if torch.cuda.is_available():
        est = PSMNetEstimator(ckpt_path, device="cuda:0")
        assert est.device.type == "cuda"
        return
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        est = PSMNetEstimator(ckpt_path, device="cuda:0")
    assert est.device.type == "cpu"
    assert any("CUDA is not available" in str(x.message) for x in w)
    with pytest.raises(ValueError, match="unsupported device|unknown device"):
        PSMNetEstimator(ckpt_path, device="tpu")


def test_default_checkpoint_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(inference, "DEFAULT_CHECKPOINT", tmp_path / "weights" / "psmnet_default.pt")
    with pytest.raises(FileNotFoundError, match="psmnet_default.pt.*psmnet-train"):
        PSMNetEstimator()


def test_bad_checkpoint_and_single_view_model_are_refused(tmp_path):
    p = tmp_path / "bad.pt"
    p.write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="unreadable"):
        PSMNetEstimator(p)
    with pytest.raises(ValueError, match="single-view"):
        PSMNetEstimator(model=PSMNet(PSMNetConfig.tiny(single_view=True)))


def test_boundary_snap_takes_edge_maps_from_the_input_images(ckpt_path):
    off = PSMNetEstimator(ckpt_path, mirror_tta=False)
    assert off.prepare(_pano(256, 5), _pano(256, 6), (1.0, 0.0, 0.0), 1.6).edges is None  # off by default
    on = PSMNetEstimator(ckpt_path, mirror_tta=False, boundary_snap=True)
    p = on.prepare(_pano(1024, 5), _pano(256, 6), (1.0, 0.0, 0.0), 1.6)
    assert p.edges[0].shape == (512, 1024) and p.edges[1].shape == (256, 512)  # at most 512 rows, never enlarged
    r = on.run_prepared([p])[0]
    assert np.isfinite(r.pose).all() and r.timing_ms["align"] >= p.edges_ms > 0
    # without the registration there is nothing to snap
    assert PSMNetEstimator(ckpt_path, boundary_snap=True, pose_refinement="sp2").prepare(
        _pano(256, 5), _pano(256, 6), (1.0, 0.0, 0.0), 1.6).edges is None
