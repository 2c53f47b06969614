"""Checkpoint round trip and the documented errors for missing, truncated and incompatible files."""
from __future__ import annotations

import os

import pytest
import torch

from psmnet_core.checkpoint import (
    FORMAT_VERSION, CheckpointError, build_model_from_checkpoint, load_checkpoint, save_checkpoint,
)
from psmnet_core.model import PSMNet, PSMNetConfig


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny()
    model = PSMNet(cfg)
    # give BN running statistics non-default values so they are part of what must round-trip
    model.train()
    with torch.no_grad():
        model(torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128), torch.rand(2, 3))
    model.eval()
    path = tmp_path / "m.pt"
    meta = {"data": "synthetic seeds 0-9", "steps": 12, "eval": {"iou": 0.5, "per_bin": [0.1, 0.2]}}
    save_checkpoint(path, cfg.to_dict(), model.state_dict(), meta)
    return path, model, cfg, meta


def test_round_trip_gives_identical_outputs(saved):
    path, model, cfg, meta = saved
    ckpt = load_checkpoint(path)
    assert ckpt.metadata == meta and ckpt.config == cfg.to_dict()
    loaded = build_model_from_checkpoint(ckpt)
    assert not loaded.training
    x = (torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128), torch.tensor([[0.3, 0.1, -0.2]]))
    with torch.no_grad():
        a, b = model(*x), loaded(*x)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # the file is a plain weights_only dict; no temp files are left behind
    raw = torch.load(path, weights_only=True)
    assert raw["format_version"] == FORMAT_VERSION
    assert os.listdir(path.parent) == ["m.pt"]


def test_edge_channel_model_round_trips(tmp_path):
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny(edge_channels=True)
    model = PSMNet(cfg).eval()
    path = save_checkpoint(tmp_path / "e.pt", cfg.to_dict(), model.state_dict())
    loaded = build_model_from_checkpoint(path)
    assert loaded.cfg.edge_channels and loaded.encoder.conv1.in_channels == 6
    x = (torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128), torch.tensor([[0.3, 0.1, -0.2]]))
    with torch.no_grad():
        a, b = model(*x), loaded(*x)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nope.pt")


def test_truncated_file(saved, tmp_path):
    path = saved[0]
    data = path.read_bytes()
    bad = tmp_path / "cut.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(bad)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(garbage)


def test_incompatible_files(saved, tmp_path):
    path, model, cfg, _ = saved
    raw = torch.load(path, weights_only=True)

    p = tmp_path / "v.pt"
    torch.save({**raw, "format_version": FORMAT_VERSION + 1}, p)
    with pytest.raises(CheckpointError, match="format version"):
        load_checkpoint(p)

    torch.save(raw["state_dict"], p)  # a bare state dict
    with pytest.raises(CheckpointError, match="not a PSMNet checkpoint"):
        load_checkpoint(p)

    torch.save({**raw, "config": {**raw["config"], "equi_height": 100}}, p)
    with pytest.raises(CheckpointError, match="config does not build"):
        build_model_from_checkpoint(load_checkpoint(p))

    torch.save({**raw, "config": {**raw["config"], "no_such_field": 1}}, p)
    with pytest.raises(CheckpointError, match="config does not build.*no_such_field"):
        build_model_from_checkpoint(p)

    # weights of another size: a config that builds but does not match the state dict
    torch.save({**raw, "config": {**raw["config"], "transformer_dim": 64}}, p)
    with pytest.raises(CheckpointError, match="weights do not match.*shape mismatch"):
        build_model_from_checkpoint(p)

    sd = dict(raw["state_dict"])
    sd.pop("encoder.conv1.weight")
    sd["extra.bias"] = torch.zeros(3)
    torch.save({**raw, "state_dict": sd}, p)
    with pytest.raises(CheckpointError, match="missing.*encoder.conv1.weight.*unexpected.*extra.bias"):
        build_model_from_checkpoint(p)


def test_unsafe_metadata_is_refused(tmp_path):
    cfg = PSMNetConfig.tiny()
    with pytest.raises(TypeError, match="metadata.when"):
        save_checkpoint(tmp_path / "x.pt", cfg.to_dict(), PSMNet(cfg).state_dict(), {"when": object()})
    assert not list(tmp_path.iterdir())
