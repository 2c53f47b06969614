"""The evaluation runs the network as the estimator does: same poses, same maps, same layouts."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from psmnet_core.datasets.common import collate_pairs, record_to_item
from psmnet_core.datasets.synthetic import synth_pair_to_record
from psmnet_core.experiments.evaluate import PSMNetPredictor
from psmnet_core.inference import PSMNetEstimator
from psmnet_core.layout.postprocess import mask_to_polygon
from psmnet_core.synth import make_pair


@pytest.mark.parametrize("refinement", ["none", "sp2", "sp2+align"])
def test_evaluation_and_estimator_agree_on_the_same_pairs(tiny_ckpt, refinement):
    # one way (the predictor's default) and the threshold a barely trained model's output clears
    est = PSMNetEstimator(tiny_ckpt, pose_refinement=refinement, two_way=False, mask_threshold=0.5)
    cfg = est.cfg
    pairs = [make_pair(seed, width=2 * cfg.equi_height) for seed in (3, 4)]
    records, guesses = [], []
    for k, p in enumerate(pairs):
        rec = synth_pair_to_record(p)
        guess = rec.pose + np.array([0.15, -0.1, 0.2 * (k + 1)])  # camera heights, radians
        records.append(dataclasses.replace(rec, pose_guess=guess))
        guesses.append(guess)
    batch = collate_pairs([record_to_item(r, est.grid, cfg.equi_height) for r in records])
    assert est.mirror_tta  # the default: the mirrored pass is part of what must agree
    evaluated = PSMNetPredictor(est.model, "cpu", refinement, mirror_tta=True)(batch)
    for p, rec, guess, ev in zip(pairs, records, guesses, evaluated):
        h = p.camera_height
        got = est.estimate(p.anchor_rgb, p.secondary_rgb, (guess[0] * h, guess[1] * h, guess[2]), h)
        np.testing.assert_allclose(got.pose, [ev.pose[0] * h, ev.pose[1] * h, ev.pose[2]], atol=1e-6)
        np.testing.assert_allclose(got.topdown_prob, ev.prob, atol=1e-6)
        ev_layout = mask_to_polygon(ev.prob, est.grid, threshold=est.mask_threshold).polygon * h
        assert len(got.layout) >= 3  # a real polygon, not two empty ones
        assert got.layout.shape == ev_layout.shape and np.allclose(got.layout, ev_layout, atol=1e-6)


def test_evaluation_blends_the_single_views_as_the_estimator_does(tiny_ckpt):
    import torch

    from psmnet_core.experiments.evaluate import SingleViewUnionPredictor
    from psmnet_core.model import PSMNet, PSMNetConfig

    torch.manual_seed(3)
    sv = PSMNet(PSMNetConfig.tiny(single_view=True)).eval()
    est = PSMNetEstimator(tiny_ckpt, single_view_model=sv, single_view_blend=0.5)
    alone = PSMNetEstimator(tiny_ckpt, single_view_blend=0.0)
    cfg = est.cfg
    p = make_pair(5, width=2 * cfg.equi_height)
    rec = synth_pair_to_record(p)
    guess = rec.pose + np.array([0.1, 0.1, 0.15])
    batch = collate_pairs([record_to_item(dataclasses.replace(rec, pose_guess=guess), est.grid, cfg.equi_height)])
    ev = PSMNetPredictor(est.model, "cpu", single_views=SingleViewUnionPredictor(sv), single_view_blend=0.5,
                         mirror_tta=True)(batch)[0]
    h = p.camera_height
    args = (p.anchor_rgb, p.secondary_rgb, (guess[0] * h, guess[1] * h, guess[2]), h)
    got = est.estimate(*args)
    np.testing.assert_allclose(got.topdown_prob, ev.prob, atol=1e-5)
    assert not np.allclose(got.topdown_prob, alone.estimate(*args).topdown_prob, atol=1e-3)
    with pytest.raises(ValueError, match="single-view model"):
        PSMNetPredictor(est.model, "cpu", single_view_blend=0.5)
