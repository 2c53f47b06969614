"""A small PSMNet overfits two synthetic pairs on the CPU: top-down IoU > 0.9 and the pose error shrinks."""
from __future__ import annotations

import pytest
import torch

from psmnet_core.model import PSMNet, PSMNetConfig, psmnet_loss
from test_model_box_room import box_pair


@pytest.fixture(autouse=True)
def _single_thread():
    """One torch thread: on a shared, loaded CPU two spinning threads run these small models many times slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _evaluate(model, batch):
    model.eval()
    with torch.no_grad():
        out = model(batch["anchor"], batch["secondary"], batch["pose_guess"])
    model.train()
    pred = out["topdown_logits"] > 0
    gt = batch["topdown_mask"] > 0.5
    iou = ((pred & gt).sum((1, 2, 3)).float() / (pred | gt).sum((1, 2, 3)).float()).min().item()
    err = (out["pose"] - batch["pose_true"]).abs().mean().item()
    return iou, err


def test_small_model_overfits_two_pairs():
    torch.manual_seed(0)
    cfg = PSMNetConfig.tiny(equi_height=32, topdown_size=64)
    pairs = [box_pair(seed, cfg.equi_height, cfg.grid) for seed in (1, 2)]
    batch = {k: torch.cat([p[k] for p in pairs]) for k in pairs[0] if k != "rect"}
    batch["pose_guess"] = batch["pose_true"] + torch.tensor([[0.15, -0.1, 0.15], [-0.12, 0.1, -0.2]])
    model = PSMNet(cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    iou0, err0 = _evaluate(model, batch)
    assert iou0 < 0.5
    history = []
    for step in range(1, 201):
        out = model(batch["anchor"], batch["secondary"], batch["pose_guess"])
        loss = psmnet_loss(out, batch, cfg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step >= 20 and step % 10 == 0:
            iou, err = _evaluate(model, batch)
            history.append((step, iou, err))
            if iou > 0.9 and err < 0.5 * err0:
                break
    step, iou, err = history[-1]
    assert iou > 0.9, history
    assert err < 0.5 * err0, (err0, history)
