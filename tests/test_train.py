"""Training loop: exact resume, DDP equivalence, logs, checkpoints (tiny model, toy box-room pairs)."""
from __future__ import annotations

import copy
import math
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from psmnet_core.experiments import train
from psmnet_core.checkpoint import load_checkpoint

TINY_MODEL = dict(
    equi_height=64, topdown_size=64, encoder_width=0.25, equi_decoder_channels=[32, 16, 16, 8, 8],
    topdown_decoder_channels=[32, 16, 16, 8, 8], transformer_dim=32, transformer_heads=2, transformer_layers=1,
    pose_head_channels=16,
)


def tiny_config(out: Path, steps: int, **train_over) -> dict:
    raw = {
        "model": dict(TINY_MODEL),
        "data": {"train": {"kind": "toy", "length": 6}, "val": {"kind": "toy", "base_seed": 1_000_000, "length": 4}},
        "train": {"out_dir": str(out), "steps": steps, "batch_size": 4, "log_every": 1, "val_every": 100,
                  "checkpoint_every": 2, "threads": 1, "progress": False, **train_over},
    }
    return train.resolve_config(raw)


def _weights(path: Path) -> dict:
    return load_checkpoint(path).state_dict


def _losses(out: Path) -> list:
    return [r["total"] for r in train.read_log(out / "log.jsonl") if r["kind"] == "train"]


@pytest.mark.parametrize("layout_pose", ["refined", "ground_truth"])
def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tmp_path, layout_pose):
    full = tmp_path / "full"
    train.run(tiny_config(full, 4, layout_pose=layout_pose))
    part = tmp_path / "part"
    train.run(tiny_config(part, 2, layout_pose=layout_pose))  # "interrupted" after the checkpoint at step 2
    assert load_checkpoint(part / "last.pt").metadata["step"] == 2
    summary = train.run(tiny_config(part, 4, layout_pose=layout_pose), resume=True)
    assert summary["start"] == 2
    a, b = _weights(full / "last.pt"), _weights(part / "last.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs after resume"
    assert _losses(full) == pytest.approx(_losses(part), rel=1e-6)
    # and the run did learn something different from its start: weights moved
    first = _weights(part / "checkpoints" / "step_0000002.pt")
    assert any(not torch.equal(first[k], a[k]) for k in a if a[k].is_floating_point())


def test_checkpoints_logs_and_plot_are_written(tmp_path):
    out = tmp_path / "run"
    train.run(tiny_config(out, 3, val_every=3))
    recs = train.read_log(out / "log.jsonl")
    assert [r["step"] for r in recs if r["kind"] == "train"] == [1, 2, 3]
    val = [r for r in recs if r["kind"] == "val"]
    assert len(val) == 1 and 0.0 <= val[0]["topdown_iou"] <= 1.0 and val[0]["pairs"] == 4
    ck = load_checkpoint(out / "last.pt")
    assert ck.metadata["step"] == 3 and ck.metadata["finished"] is True
    assert ck.config["equi_height"] == 64
    assert (out / "curves.png").stat().st_size > 1000
    assert sorted(p.name for p in (out / "checkpoints").glob("*.pt")) == ["step_0000002.pt", "step_0000003.pt"]
    state = torch.load(out / "resume.pt", weights_only=True)
    assert state["step"] == 3 and "optimizer" in state
    # shipping a model: metadata kept and noted, size limited
    assert train.main(["--export", str(out / "last.pt"), str(tmp_path / "ship.pt"), "--note", "cut short"]) == 0
    shipped = load_checkpoint(tmp_path / "ship.pt")
    assert shipped.metadata["note"] == "cut short" and shipped.metadata["step"] == 3
    with pytest.raises(ValueError, match="allowed"):
        train.export_checkpoint(out / "last.pt", tmp_path / "big.pt", max_bytes=1000)
    assert not (tmp_path / "big.pt").exists()


def test_bad_config_is_refused_with_the_key(tmp_path):
    with pytest.raises(ValueError, match="batchsize"):
        train.resolve_config({"train": {"batchsize": 3}})
    with pytest.raises(ValueError, match="layout_pose must be one of"):
        train.resolve_config({"train": {"layout_pose": "guess"}})
    with pytest.raises(ValueError, match="layout_pose_exact_probability"):
        train.resolve_config({"train": {"layout_pose_exact_probability": 1.5}})
    cfg = tmp_path / "c.yaml"
    cfg.write_text("train: [1, 2\n")
    assert train.main(["--config", str(cfg)]) == 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    train.run(cfg)


def test_two_process_ddp_matches_one_process_with_the_same_global_batch(tmp_path):
    steps = 3
    single = tmp_path / "single"
    # one process, the global batch of 4 split in 2 accumulation chunks = what each of 2 ranks sees
    train.run(tiny_config(single, steps, micro_batches=2, checkpoint_every=100))
    ddp = tmp_path / "ddp"
    cfg = tiny_config(ddp, steps, checkpoint_every=100)
    cfg["data"]["val"] = None
    mp.start_processes(_ddp_worker, args=(2, _free_port(), copy.deepcopy(cfg)), nprocs=2, join=True,
                       start_method="spawn")
    l1, l2 = _losses(single), _losses(ddp)
    assert len(l1) == len(l2) == steps
    assert l2 == pytest.approx(l1, rel=1e-4, abs=1e-5)
    a, b = _weights(single / "last.pt"), _weights(ddp / "last.pt")
    for k in a:
        if a[k].is_floating_point() and "running" not in k:
            assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-5), k
    meta = load_checkpoint(ddp / "last.pt").metadata
    assert meta["processes"] == 2
    # a different global batch gives a different curve: the comparison can fail
    other = tmp_path / "other"
    train.run(tiny_config(other, steps, batch_size=2, checkpoint_every=100))
    assert _losses(other) != pytest.approx(l1, rel=1e-4)


def test_sigterm_saves_the_state_and_resume_continues(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    import yaml

    out = tmp_path / "run"
    cfg = tiny_config(out, 500, checkpoint_every=1000)
    cfg["data"]["val"] = None
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(cfg))
    proc = subprocess.Popen([sys.executable, "-m", "psmnet_core.experiments.train", "--config", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    log = out / "log.jsonl"
    deadline = time.time() + 60
    while time.time() < deadline and not (log.is_file() and len(train.read_log(log)) >= 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0, proc.stderr.read().decode()[-2000:]
    state = torch.load(out / "resume.pt", weights_only=True)
    meta = load_checkpoint(out / "last.pt").metadata
    assert 2 <= state["step"] < 500 and meta["step"] == state["step"] and meta["finished"] is False
    summary = train.run(tiny_config(out, state["step"] + 1, checkpoint_every=1000), resume=True)
    assert summary["start"] == state["step"] and load_checkpoint(out / "last.pt").metadata["step"] == state["step"] + 1


def test_resume_reads_a_state_saved_before_a_config_field_existed_and_refuses_another_model(tmp_path):
    out = tmp_path / "run"
    train.run(tiny_config(out, 2))
    state = torch.load(out / "resume.pt", weights_only=True)
    state["model_config"].pop("loss_secondary_only_weight")  # as saved by an older version
    torch.save(state, out / "resume.pt")
    assert train.run(tiny_config(out, 3), resume=True)["start"] == 2
    other = tiny_config(out, 4)
    other["model"] = dict(other["model"], loss_secondary_only_weight=2.0)  # resume is exact: the loss too
    with pytest.raises(ValueError, match="another model config"):
        train.run(other, resume=True)


def test_init_from_warm_starts_from_a_checkpoint_and_refuses_another_model(tmp_path):
    first = tmp_path / "first"
    train.run(tiny_config(first, 2))
    warm = tmp_path / "warm"
    cfg = tiny_config(warm, 1, init_from=str(first / "last.pt"))
    cfg["train"]["lr"] = 0.0  # no update: the weights must be exactly the initial checkpoint's
    train.run(cfg)
    a, b = _weights(first / "last.pt"), _weights(warm / "last.pt")
    for k in a:
        if a[k].is_floating_point() and "running" not in k and "num_batches" not in k:
            assert torch.equal(a[k], b[k]), f"{k} not taken from init_from"
    other = tiny_config(tmp_path / "other", 1, init_from=str(first / "last.pt"))
    other["model"] = dict(other["model"], topdown_size=other["model"].get("topdown_size", 64) + 32)
    with pytest.raises(ValueError, match="init_from"):
        train.run(other)
    # a fine-tune may change the loss weights: the same network starts from the checkpoint
    reweighted = tiny_config(tmp_path / "reweighted", 1, init_from=str(first / "last.pt"))
    reweighted["model"] = dict(reweighted["model"], loss_secondary_only_weight=3.0)
    reweighted["train"]["lr"] = 0.0
    train.run(reweighted)
    c = _weights(tmp_path / "reweighted" / "last.pt")
    assert all(torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point() and "running" not in k)


def test_init_from_adds_edge_channels_with_zero_weights_and_the_same_outputs(tmp_path):
    first = tmp_path / "rgb"
    train.run(tiny_config(first, 2))
    cfg = tiny_config(tmp_path / "edges", 1, init_from=str(first / "last.pt"))
    cfg["model"] = dict(cfg["model"], edge_channels=True)
    cfg["train"]["lr"] = 0.0  # no update: step 0's weights are the warm start itself
    train.run(cfg)
    rgb, wide = load_checkpoint(first / "last.pt"), load_checkpoint(tmp_path / "edges" / "last.pt")
    w = wide.state_dict["encoder.conv1.weight"]
    assert w.shape[1] == 6 and torch.equal(w[:, :3], rgb.state_dict["encoder.conv1.weight"]) and bool((w[:, 3:] == 0).all())
    for k, v in rgb.state_dict.items():
        if k != "encoder.conv1.weight" and v.is_floating_point() and "running" not in k:
            assert torch.equal(v, wide.state_dict[k]), k
    # the warm-started model computes what the checkpoint does (BN statistics taken from the checkpoint)
    from psmnet_core.checkpoint import build_model_from_checkpoint

    a_model = build_model_from_checkpoint(rgb)
    b_model = build_model_from_checkpoint(wide)
    b_model.load_state_dict({**b_model.state_dict(), **{k: v for k, v in rgb.state_dict.items() if "running" in k}})
    torch.manual_seed(0)
    x = (torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128), torch.tensor([[0.2, 0.1, 0.3]] * 2))
    with torch.no_grad():
        oa, ob = a_model(*x), b_model(*x)
    assert all(torch.allclose(oa[k], ob[k], atol=1e-6, rtol=0) for k in oa)
    # removing the channels again is not a warm start the trainer guesses at
    back = tiny_config(tmp_path / "back", 1, init_from=str(tmp_path / "edges" / "last.pt"))
    with pytest.raises(ValueError, match="edge_channels"):
        train.run(back)


def test_cosine_can_start_after_a_constant_stretch():
    t = {"lr": 1e-4, "lr_min": 1e-6, "warmup_steps": 0, "steps": 9000, "lr_schedule": "cosine", "lr_decay_start": 4000}
    assert train.lr_at(0, t) == train.lr_at(3999, t) == 1e-4
    assert train.lr_at(4000, t) == pytest.approx(1e-4)
    assert train.lr_at(6500, t) == pytest.approx(0.5 * (1e-4 + 1e-6))
    assert train.lr_at(9000, t) == pytest.approx(1e-6)
    assert train.lr_at(4500, t) > train.lr_at(5000, t) > train.lr_at(8000, t)
    plain = dict(t, lr_decay_start=0)
    assert train.lr_at(5000, plain) < 0.5 * (1e-4 + 1e-6)  # past the middle of a decay from step 0


def test_nudged_true_pose_has_the_configured_spread_in_metres_and_exact_share():
    n = 4000
    true = torch.tensor([[0.5, -0.2, 3.0]]).repeat(n, 1)  # yaw near +pi: the nudge must wrap
    batch = {"pose_true": true, "camera_height": [2.0] * (n // 2) + [float("nan")] * (n // 2)}
    t = dict(train.DEFAULTS["train"], layout_pose="ground_truth", layout_pose_noise_m=0.1, layout_pose_noise_deg=2.0,
             layout_pose_exact_probability=0.25)
    torch.manual_seed(3)
    got = train.nudged_true_pose(batch, t)
    torch.manual_seed(3)
    assert torch.equal(got, train.nudged_true_pose(batch, t))  # the per-step seed fixes the draw (exact resume)
    d = got - true
    d[:, 2] = torch.remainder(d[:, 2] + math.pi, 2 * math.pi) - math.pi
    assert bool((got[:, 2] <= math.pi).all())
    exact = (d.abs().sum(1) == 0)
    assert 0.2 < float(exact.float().mean()) < 0.3
    moved = ~exact
    first = moved.clone()
    first[n // 2:] = False
    # 0.1 m at a 2 m camera height is 0.05 camera heights; the second half uses the default height
    assert float(d[first, 0].std()) == pytest.approx(0.05, rel=0.1)
    second = moved.clone()
    second[: n // 2] = False
    from psmnet_core.datasets.augment import units_per_metre_at
    assert float(d[second, 1].std()) == pytest.approx(0.1 * units_per_metre_at(None), rel=0.1)
    assert math.degrees(float(d[moved, 2].std())) == pytest.approx(2.0, rel=0.1)
