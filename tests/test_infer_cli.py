"""psmnet-infer: one output line per input line, in order, errors only on the bad lines."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from psmnet_core.checkpoint import save_checkpoint
from psmnet_core.infer_cli import main
from psmnet_core.model import PSMNet, PSMNetConfig


@pytest.fixture()
def workdir(tmp_path):
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny()
    save_checkpoint(tmp_path / "tiny.pt", cfg.to_dict(), PSMNet(cfg).state_dict(), {"steps": 0})
    rng = np.random.default_rng(0)
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for name, (h, w) in {"a.png": (128, 256), "b.jpg": (64, 128), "square.png": (100, 100)}.items():
        cv2.imwrite(str(imgs / name), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    (imgs / "broken.png").write_bytes(b"this is not an image")
    return tmp_path


def _line(pid, a="imgs/a.png", b="imgs/b.jpg", pose=(0.5, -0.2, 0.3), h=1.6, **drop):
    rec = {"id": pid, "anchor_image": a, "secondary_image": b, "pose_guess": {"x": pose[0], "y": pose[1], "yaw": pose[2]},
           "camera_height": h}
    for k in drop:
        rec.pop(k)
    return json.dumps(rec)


@pytest.mark.parametrize("batch_size", [1, 3])
def test_good_and_bad_lines(workdir, batch_size):
    lines = [
        _line("good1"),
        "{this is not json",
        _line("nofield", camera_height=None),
        _line("missing", a="imgs/none.png"),
        _line("unreadable", b="imgs/broken.png"),
        _line("aspect", a="imgs/square.png"),
        _line("nanpose", pose=(math.nan, 0.0, 0.0)),
        _line("neg_h", h=-1.0),
        _line("good2", a=str(workdir / "imgs" / "b.jpg"), b="imgs/a.png", pose=(-1.0, 0.4, -2.5)),
        "",
        '["a", "list"]',
        _line("good3"),
    ]
    pairs = workdir / "pairs.jsonl"
    pairs.write_text("\n".join(lines) + "\n")
    out = workdir / "out" / "res.jsonl"
    rc = main([str(pairs), "--out", str(out), "--checkpoint", str(workdir / "tiny.pt"), "--no-progress",
               "--batch-size", str(batch_size)])
    assert rc == 0
    res = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(res) == len(lines)
    expected_ids = ["good1", None, "nofield", "missing", "unreadable", "aspect", "nanpose", "neg_h", "good2", None, None, "good3"]
    assert [r["id"] for r in res] == expected_ids
    reasons = {
        1: "not valid JSON", 2: "missing field(s): camera_height", 3: "anchor_image not found", 4: "could not be decoded",
        5: "width = 2 x height", 6: "pose_guess.x must be a finite number", 7: "camera_height must be a finite positive",
        9: "empty line", 10: "expected a JSON object",
    }
    for i, r in enumerate(res):
        if i in reasons:
            assert set(r) == {"id", "error"} and reasons[i] in r["error"], (i, r)
        else:
            assert "error" not in r, r
            assert set(r) >= {"pose", "pose_covariance", "layout", "timing_ms"}
            assert all(math.isfinite(r["pose"][k]) for k in ("x", "y", "yaw"))
            assert np.asarray(r["pose_covariance"]).shape == (3, 3)
            assert {"decode_ms", "model_ms", "postprocess_ms", "total_ms"} <= set(r["timing_ms"])
    # the same pair gives the same result whatever the batch
    assert res[0]["pose"] == pytest.approx(res[11]["pose"], abs=1e-6)
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".tmp")]


def test_fatal_errors_exit_nonzero(workdir, capsys):
    out = workdir / "o.jsonl"
    assert main([str(workdir / "none.jsonl"), "--out", str(out), "--checkpoint", str(workdir / "tiny.pt")]) == 2
    (workdir / "p.jsonl").write_text(_line("x") + "\n")
    assert main([str(workdir / "p.jsonl"), "--out", str(out), "--checkpoint", str(workdir / "nope.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not out.exists()


def test_two_way_runs_the_second_pass_and_keeps_the_pose(workdir, monkeypatch):
    import psmnet_core.inference as inference

    calls = []
    real = inference.two_way_probs
    monkeypatch.setattr(inference, "two_way_probs", lambda *a, **k: calls.append(1) or real(*a, **k))
    pairs = workdir / "pairs.jsonl"
    pairs.write_text(_line("p1") + "\n")
    res = {}
    for flag in (["--no-two-way"], []):
        out = workdir / f"out{len(flag)}.jsonl"  # out1: --no-two-way, out0: the default (two-way)
        assert main([str(pairs), "--out", str(out), "--checkpoint", str(workdir / "tiny.pt"), "--no-progress",
                     "--pose-refinement", "none", *flag]) == 0
        res[len(flag)] = json.loads(out.read_text().splitlines()[0])
    assert calls == [1]  # only the default (two-way) run made the second pass
    assert res[1]["pose"] == res[0]["pose"]
