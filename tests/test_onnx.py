"""ONNX export and the ONNX Runtime backend: same poses and layouts as PyTorch, clear errors on bad files."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from psmnet_core.layout import metrics
from psmnet_core.checkpoint import build_model_from_checkpoint, save_checkpoint
from psmnet_core.inference import PSMNetEstimator
from psmnet_core.model import PSMNet, PSMNetConfig
from psmnet_core.onnx_export import LAYOUT_FILE, POSE_FILE, SINGLE_FILE, OnnxModelError, OnnxPSMNet, export_onnx
from psmnet_core.onnx_export import main as export_main
from psmnet_ros import replay

REPO = Path(__file__).resolve().parents[1]
EXAMPLE_BAG = REPO / "msg_examples" / "example_bag"


@pytest.fixture(scope="session")
def tiny_onnx(tmp_path_factory, tiny_ckpt) -> Path:
    out = tmp_path_factory.mktemp("onnx") / "tiny"
    export_onnx(tiny_ckpt, out)
    return out


def test_export_writes_two_graphs_with_metadata_and_dynamic_batch(tiny_onnx, tiny_ckpt):
    import onnx

    assert sorted(p.name for p in tiny_onnx.iterdir()) == sorted([POSE_FILE, LAYOUT_FILE])
    meta = {p.key: p.value for p in onnx.load(str(tiny_onnx / POSE_FILE)).metadata_props}
    cfg = PSMNetConfig.tiny()
    assert json.loads(meta["psmnet.config"]) == json.loads(json.dumps(cfg.to_dict(), default=list))
    assert meta["psmnet.equi_height"] == str(cfg.equi_height) and meta["psmnet.stage"] == "pose"
    assert meta["psmnet.opset"] == "17" and len(meta["psmnet.config_hash"]) == 64
    # batches of 1 and 3 through the same graphs, equal to PyTorch
    model = OnnxPSMNet(tiny_onnx)
    net = build_model_from_checkpoint(tiny_ckpt).eval()
    for n in (1, 3):
        a, b = torch.rand(n, 3, cfg.equi_height, 2 * cfg.equi_height), torch.rand(n, 3, cfg.equi_height, 2 * cfg.equi_height)
        g = torch.rand(n, 3)
        with torch.no_grad():
            ref = net.pose_stage(a, b, g)
            got = model.pose_stage(a, b, g)
            lay = model.layout_stage(got, b, got.pose)
            lay_ref = net.layout_stage(ref, b, ref.pose)
        assert got.pose.shape == (n, 3) and torch.allclose(got.pose, ref.pose, atol=1e-5)
        assert torch.allclose(lay, lay_ref, atol=1e-4)


def test_single_view_export(tmp_path):
    torch.manual_seed(1)
    cfg = PSMNetConfig.tiny(single_view=True)
    save_checkpoint(tmp_path / "sv.pt", cfg.to_dict(), PSMNet(cfg).state_dict(), {"steps": 0})
    res = export_onnx(tmp_path / "sv.pt", tmp_path / "sv")
    assert [Path(f).name for f in res["files"]] == [SINGLE_FILE] and max(res["max_abs_diff"].values()) < 1e-3


def test_onnx_runtime_backend_matches_torch_on_the_example_bag(shipped_onnx, tmp_path, monkeypatch):
    """Parity through the whole estimator (sp2+align, post-processing): the replay of the example bag."""
    res = {}
    for backend in ("torch", "onnxruntime"):
        argv = [str(EXAMPLE_BAG), "--out", str(tmp_path / f"bag_{backend}"), "--jsonl", str(tmp_path / f"{backend}.jsonl"),
                "--no-progress", "--backend", backend]
        if backend == "onnxruntime":
            argv += ["--onnx", str(shipped_onnx)]
        assert replay.main(argv) == 0
        res[backend] = [json.loads(x) for x in (tmp_path / f"{backend}.jsonl").read_text().splitlines()]
    assert len(res["torch"]) == len(res["onnxruntime"]) == 5
    for t, o in zip(res["torch"], res["onnxruntime"]):
        assert t["id"] == o["id"]
        for k in ("x", "y", "yaw"):
            assert abs(t["pose"][k] - o["pose"][k]) < 1e-4
        assert metrics.iou_2d(np.asarray(t["layout"]), np.asarray(o["layout"])) >= 0.999


def test_infer_cli_runs_the_onnx_backend(shipped_onnx, tmp_path):
    import cv2

    from psmnet_core.infer_cli import main as infer_main
    from psmnet_core.synth import make_pair

    p = make_pair(3, width=512)
    cv2.imwrite(str(tmp_path / "a.png"), p.anchor_rgb[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "b.png"), p.secondary_rgb[:, :, ::-1])
    line = {"id": "p", "anchor_image": "a.png", "secondary_image": "b.png",
            "pose_guess": {"x": float(p.pose[0]) + 0.2, "y": float(p.pose[1]), "yaw": float(p.pose[2])},
            "camera_height": p.camera_height}
    (tmp_path / "pairs.jsonl").write_text(json.dumps(line) + "\n")
    outs = {}
    for backend in ("torch", "onnxruntime"):
        out = tmp_path / f"{backend}.jsonl"
        assert infer_main([str(tmp_path / "pairs.jsonl"), "--out", str(out), "--no-progress", "--backend", backend,
                           "--onnx", str(shipped_onnx), "--num-threads", "1"]) == 0
        outs[backend] = json.loads(out.read_text())
    assert outs["torch"]["pose"] == pytest.approx(outs["onnxruntime"]["pose"], abs=1e-4)


def test_missing_corrupt_and_mismatched_onnx_files_are_refused_by_name(tiny_onnx, tmp_path, tiny_ckpt):
    with pytest.raises(OnnxModelError, match="does not exist"):
        OnnxPSMNet(tmp_path / "nowhere")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / POSE_FILE).write_bytes(b"\x08\x07 not a protobuf of a graph")
    (broken / LAYOUT_FILE).write_bytes((tiny_onnx / LAYOUT_FILE).read_bytes())
    with pytest.raises(OnnxModelError, match=r"pose\.onnx cannot be loaded"):
        OnnxPSMNet(broken)
    half = tmp_path / "half"
    half.mkdir()
    (half / POSE_FILE).write_bytes((tiny_onnx / POSE_FILE).read_bytes())
    with pytest.raises(OnnxModelError, match=r"layout\.onnx is missing"):
        OnnxPSMNet(half)
    # the shipped checkpoint's estimator refuses the tiny model's graphs, naming what differs
    with pytest.raises(OnnxModelError, match="equi_height"):
        PSMNetEstimator(backend="onnxruntime", onnx_dir=tiny_onnx)
    with pytest.raises(ValueError, match="backend"):
        PSMNetEstimator(tiny_ckpt, backend="tensorrt")


def test_export_cli_refuses_an_existing_folder_and_a_corrupt_checkpoint(tmp_path, tiny_onnx, tiny_ckpt, capsys):
    assert export_main([str(tiny_ckpt), "--onnx", str(tiny_onnx)]) == 2
    assert "already exists" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"nope")
    assert export_main([str(bad), "--onnx", str(tmp_path / "o")]) == 2
    assert "bad.pt" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_without_a_folder_the_checkpoint_is_exported_once_into_the_cache(tmp_path, tiny_ckpt, monkeypatch):
    monkeypatch.setenv("PSMNET_ONNX_CACHE", str(tmp_path / "cache"))
    first = PSMNetEstimator(tiny_ckpt, backend="onnxruntime", pose_refinement="sp2")
    made = list((tmp_path / "cache").iterdir())
    assert len(made) == 1 and sorted(p.name for p in made[0].iterdir()) == sorted([POSE_FILE, LAYOUT_FILE])
    stamp = (made[0] / POSE_FILE).stat().st_mtime_ns
    second = PSMNetEstimator(tiny_ckpt, backend="onnxruntime", pose_refinement="sp2")
    assert (made[0] / POSE_FILE).stat().st_mtime_ns == stamp  # reused, not exported again
    rgb = np.random.default_rng(0).integers(0, 255, (64, 128, 3), dtype=np.uint8)
    r1, r2 = first.estimate(rgb, rgb, (0.5, 0.1, 0.2), 1.5), second.estimate(rgb, rgb, (0.5, 0.1, 0.2), 1.5)
    ref = PSMNetEstimator(tiny_ckpt, pose_refinement="sp2").estimate(rgb, rgb, (0.5, 0.1, 0.2), 1.5)
    assert np.allclose(r1.pose, r2.pose) and np.allclose(r1.pose, ref.pose, atol=1e-4)


def test_an_export_from_before_a_config_field_existed_still_matches_its_checkpoint(tiny_onnx, tiny_ckpt, tmp_path):
    """Graphs whose stored config lacks a field added later (its default) match the checkpoint's model."""
    import onnx

    from psmnet_core.onnx_export import config_hash

    old = tmp_path / "old"
    old.mkdir()
    for name in (POSE_FILE, LAYOUT_FILE):
        proto = onnx.load(str(tiny_onnx / name))
        meta = {p.key: p for p in proto.metadata_props}
        cfg = json.loads(meta["psmnet.config"].value)
        cfg.pop("edge_channels", None)  # as written before the field existed
        meta["psmnet.config"].value = json.dumps(cfg, sort_keys=True, default=list)
        meta["psmnet.config_hash"].value = config_hash(cfg)
        onnx.save(proto, str(old / name))
    est = PSMNetEstimator(tiny_ckpt, backend="onnxruntime", onnx_dir=old, pose_refinement="sp2")
    assert est.backend == "onnxruntime"
