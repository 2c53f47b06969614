"""Mirror test-time augmentation (psmnet_core.layout.mirror) and the estimator's mirror_tta option."""
from __future__ import annotations

import cv2
import numpy as np
import torch

from psmnet_core.datasets.augment import mirror
from psmnet_core.datasets.synthetic import synth_pair_to_record
from psmnet_core.geometry import pose2d
from psmnet_core.geometry.topdown import TopDownGrid
from psmnet_core.inference import PSMNetEstimator
from psmnet_core.layout.mirror import mirror_pose, mirrored_joint_probs, unmirror_topdown
from psmnet_core.model import PSMNet, PSMNetConfig
from psmnet_core.synth import make_pair


def test_a_mirrored_room_maps_back_onto_the_original_in_the_top_down_grid():
    """The training augmentation's mirror (y -> -y) rasterised and mapped back by unmirror_topdown is the
    original room's mask, and the mirrored pose carries the mirrored B layout onto the mirrored A frame."""
    grid = TopDownGrid(size=96, fov_deg=160.0)
    rec = synth_pair_to_record(make_pair(21, width=128))
    m = mirror(rec)
    original = grid.rasterize(np.asarray(rec.joint_layout))
    back = unmirror_topdown(grid.rasterize(np.asarray(m.joint_layout)).astype(np.float32)) > 0.5
    assert original.sum() > 200 and np.array_equal(back, original)
    pose_m = mirror_pose(torch.as_tensor(rec.pose[None], dtype=torch.float64))[0].numpy()
    assert np.allclose(pose_m, m.pose)
    b_in_a = pose2d.apply(pose_m, np.asarray(m.layout_secondary))  # mirrored polygons keep CCW: reversed
    assert np.allclose((b_in_a * [1.0, -1.0])[::-1], pose2d.apply(rec.pose, np.asarray(rec.layout_secondary)), atol=1e-9)
    twice = mirror_pose(mirror_pose(torch.as_tensor(rec.pose[None])))
    assert torch.allclose(twice, torch.as_tensor(rec.pose[None]))


def _pano(h: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.resize(rng.integers(0, 256, (h // 8, h // 4, 3), dtype=np.uint8), (2 * h, h))


def test_estimator_averages_its_map_with_the_mirrored_pass():
    torch.manual_seed(0)
    psm = PSMNet(PSMNetConfig.tiny()).eval()
    a, b, guess, h = _pano(128, 1), _pano(128, 2), np.array([0.8, -0.4, 0.3]), 1.5
    one = PSMNetEstimator(model=psm, mirror_tta=False)
    both = PSMNetEstimator(model=psm, mirror_tta=True)
    r1, r2 = one.estimate(a, b, guess, h), both.estimate(a, b, guess, h)
    assert np.allclose(r1.pose, r2.pose)  # the pose is the first pass's
    prep = both.prepare(a, b, guess, h)
    pose_units = torch.tensor([[r2.pose[0] / h, r2.pose[1] / h, r2.pose[2]]], dtype=torch.float32)
    with torch.no_grad():
        mirrored = mirrored_joint_probs(psm, prep.anchor[None], prep.secondary[None], pose_units)[0]
    assert np.allclose(r2.topdown_prob, 0.5 * (r1.topdown_prob + mirrored), atol=1e-5)
    assert not np.allclose(r2.topdown_prob, r1.topdown_prob, atol=1e-3)
    assert r2.timing_ms["mirror"] > 0 and "mirror" not in r1.timing_ms
