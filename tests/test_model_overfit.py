"""A small PSMNet overfits two synthetic pairs on the CPU: top-down IoU > 0.9 and the pose error shrinks."""
from __future__ import annotations

import numpy as np
import torch

from psmnet_core.model import PSMNet, PSMNetConfig, psmnet_loss
from test_model_box_room import box_pair


def synth_pairs(seeds, cfg):
    """Model-ready batch from the project's synthetic scenes (poses in camera heights)."""
    from psmnet_core.synth import make_pair

    def t(a):
        return torch.from_numpy(np.ascontiguousarray(a)).float()

    items = []
    for s in seeds:
        p = make_pair(s, width=2 * cfg.equi_height)
        h = p.camera_height
        items.append({
            "anchor": t(p.anchor_rgb).permute(2, 0, 1)[None] / 255, "secondary": t(p.secondary_rgb).permute(2, 0, 1)[None] / 255,
            "equi_mask_anchor": t(p.floor_mask_anchor)[None, None], "equi_mask_secondary": t(p.floor_mask_secondary)[None, None],
            "topdown_mask": t(p.topdown_mask(cfg.grid))[None, None],
            "pose_true": t(np.array([p.pose[0] / h, p.pose[1] / h, p.pose[2]]))[None],
        })
    return {k: torch.cat([it[k] for it in items]) for k in items[0]}


def box_pairs(seeds, cfg):
    items = [box_pair(seed, cfg.equi_height, cfg.grid) for seed in seeds]
    return {k: torch.cat([it[k] for it in items]) for k in items[0] if k != "rect"}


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
    try:
        batch = synth_pairs((1, 2), cfg)
    except ImportError:  # the synthetic scenes are optional for the model itself: fall back to the analytic box room
        batch = box_pairs((1, 2), cfg)
    assert batch["topdown_mask"].mean() > 0.05
    batch["pose_guess"] = batch["pose_true"] + torch.tensor([[0.15, -0.1, 0.15], [-0.12, 0.1, -0.2]])
    model = PSMNet(cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    iou0, err0 = _evaluate(model, batch)
    assert iou0 < 0.5
    history = []
    for step in range(1, 251):
        out = model(batch["anchor"], batch["secondary"], batch["pose_guess"])
        loss = psmnet_loss(out, batch, cfg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step >= 20 and step % 10 == 0:
            iou, err = _evaluate(model, batch)
            history.append((step, round(iou, 3), round(err, 4)))
            if iou > 0.9 and err < 0.5 * err0:
                break
    step, iou, err = history[-1]
    assert iou > 0.9, history
    assert err < 0.5 * err0, (err0, history)
