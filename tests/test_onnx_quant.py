"""int8 ONNX graphs (psmnet-export --quantize int8): same interface, int8 weights, close to PyTorch."""
from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest

from psmnet_core.layout import metrics
from psmnet_core import onnx_export
from psmnet_core.checkpoint import build_model_from_checkpoint, load_checkpoint
from psmnet_core.inference import DEFAULT_CHECKPOINT, PSMNetEstimator
from psmnet_core.onnx_export import LAYOUT_FILE, POSE_FILE, QUANT_TOL, OnnxPSMNet, export_onnx
from psmnet_core.onnx_export import main as export_main


@pytest.fixture(scope="module")
def shipped_int8(tmp_path_factory):
    """The shipped model exported through the CLI with --quantize int8 (2 calibration pairs: quick)."""
    out = tmp_path_factory.mktemp("onnx_int8") / "shipped"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = export_main(["--onnx", str(out), "--quantize", "int8", "--calibration-pairs", "2"])
    return out, rc, buf.getvalue()


def test_int8_graphs_hold_int8_weights_and_say_so_in_their_metadata(shipped_int8):
    import onnx

    folder, rc, printed = shipped_int8
    assert rc == 0 and "(opset 17, int8)" in printed and "same side as PyTorch" in printed
    assert sorted(p.name for p in folder.iterdir()) == sorted([POSE_FILE, LAYOUT_FILE])  # no leftovers
    for name in (POSE_FILE, LAYOUT_FILE):
        proto = onnx.load(str(folder / name))
        meta = {p.key: p.value for p in proto.metadata_props}
        assert "int8" in meta["psmnet.quantization"] and "2 synthetic pairs" in meta["psmnet.quantization"]
        assert meta["psmnet.stage"] == name.split(".")[0] and len(meta["psmnet.config_hash"]) == 64
        assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= {n.op_type for n in proto.graph.node}
        int8 = [t for t in proto.graph.initializer if t.data_type == onnx.TensorProto.INT8]
        assert len(int8) >= 30  # the convolution and matrix weights are stored as int8
    assert OnnxPSMNet(folder).quantization


def test_int8_graphs_stay_within_the_stated_tolerance_of_pytorch(shipped_int8):
    """On the export's synthetic check pair: pose within QUANT_TOL['pose'] (camera heights / radians) of
    PyTorch's, and at least QUANT_TOL['floor_agreement'] of the floor logits on PyTorch's side of 0."""
    folder = shipped_int8[0]
    net = build_model_from_checkpoint(load_checkpoint(DEFAULT_CHECKPOINT)).eval()
    diffs = onnx_export.parity(net, folder)
    assert diffs["pose"] <= QUANT_TOL["pose"]
    agreement = {k: v for k, v in diffs.items() if k.endswith("_agreement")}
    assert set(agreement) == {"equi_logits_anchor_agreement", "equi_logits_secondary_agreement",
                              "topdown_logits_agreement"}
    assert min(agreement.values()) >= QUANT_TOL["floor_agreement"]
    assert diffs["topdown_logits"] > 1e-3  # int8 really ran: float32 graphs agree to ~1e-5
    # the export refuses graphs outside the tolerance: the same check on worse numbers
    assert onnx_export._quant_failures(diffs) == {}
    worse = {**diffs, "pose": 2 * QUANT_TOL["pose"], "topdown_logits_agreement": 0.9}
    assert set(onnx_export._quant_failures(worse)) == {"pose", "topdown_logits_agreement"}


def test_the_int8_estimate_is_close_to_the_float32_one(shipped_int8):
    """Through the estimator (sp2+align, polygon) on a synthetic pair: the pose within 5 cm and 1 degree of
    PyTorch's, the layout IoU with it at least 0.9 (30 pairs: docs/model.md)."""
    from psmnet_core.geometry import pose2d
    from psmnet_core.synth import make_pair
    from psmnet_core.synth.export import pose_guess

    q = PSMNetEstimator(backend="onnxruntime", onnx_dir=shipped_int8[0], num_threads=1)
    ref = PSMNetEstimator(DEFAULT_CHECKPOINT, num_threads=1)
    pair = make_pair(4000003, width=512)
    guess = pose_guess(4000003, pair.pose)
    a = q.estimate(pair.anchor_rgb, pair.secondary_rgb, guess, pair.camera_height)
    b = ref.estimate(pair.anchor_rgb, pair.secondary_rgb, guess, pair.camera_height)
    t, r = pose2d.pose_error(a.pose, b.pose)
    assert t < 0.05 and r < 1.0
    assert metrics.iou_2d(a.layout, b.layout) >= 0.9
    assert not np.allclose(a.topdown_prob, b.topdown_prob, atol=1e-4)


def test_bad_quantize_options_are_refused(tiny_ckpt, tmp_path, capsys):
    with pytest.raises(SystemExit):
        export_main([str(tiny_ckpt), "--onnx", str(tmp_path / "r"), "--quantize", "int4"])
    assert "invalid choice: 'int4'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        export_main([str(tiny_ckpt), "--onnx", str(tmp_path / "r"), "--quantize", "int8", "--calibration-pairs", "0"])
    assert "--calibration-pairs" in capsys.readouterr().err
    with pytest.raises(ValueError, match="quantize must be one of"):
        export_onnx(tiny_ckpt, tmp_path / "s", quantize="fp16")
    with pytest.raises(ValueError, match="calibration_pairs must be at least 1"):
        export_onnx(tiny_ckpt, tmp_path / "s", quantize="int8", calibration_pairs=0)
    assert not Path(tmp_path / "s").exists() and not Path(tmp_path / "r").exists()
