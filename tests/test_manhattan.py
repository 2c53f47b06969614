"""The Manhattan yaw from image lines (psmnet_core.pose.manhattan) and its use in the estimator."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from psmnet_core.geometry import equirect, pose2d
from psmnet_core.pose.manhattan import (ManhattanConfig, ManhattanYaw, horizontal_directions, manhattan_yaw,
                                   relative_yaw_candidates, snap_yaw)
from psmnet_core.synth import make_pair


def _deg_mod90(a: float, b: float) -> float:
    """|a - b| in degrees, modulo 90."""
    return abs((math.degrees(a - b) + 45.0) % 90.0 - 45.0)


@pytest.fixture(scope="module")
def pairs():
    return [make_pair(seed, width=512) for seed in range(930000, 930006)]


def test_rolling_the_image_turns_the_yaw_by_the_roll(pairs):
    img = pairs[0].anchor_rgb
    base = manhattan_yaw(img)
    assert base.yaw is not None and base.confidence > 0.3
    for cols in (37, 128, -90):
        rolled = manhattan_yaw(np.roll(img, cols, axis=1))
        # the new frame is the old one turned by +roll_to_yaw: a wall direction psi is now at psi - delta
        want = base.yaw - equirect.roll_to_yaw(cols, img.shape[1])
        assert _deg_mod90(rolled.yaw, want) < 0.6, (cols, rolled, want)


def test_the_true_relative_yaw_is_among_the_candidates(pairs):
    errors = []
    for p in pairs:
        cand = relative_yaw_candidates(manhattan_yaw(p.anchor_rgb), manhattan_yaw(p.secondary_rgb))
        assert cand is not None and cand.shape == (4,)
        assert np.allclose(np.diff(np.unwrap(np.sort(cand))), math.pi / 2, atol=1e-9)
        errors.append(min(abs(pose2d.wrap_angle(c - p.pose[2])) for c in cand))
    errors = np.degrees(errors)
    # measured: median 0.8 deg on synthetic pairs and on the real tour; a random yaw would give 22.5 on average
    assert np.median(errors) < 2.0 and np.mean(errors < 4.0) >= 0.75, errors


def test_the_snapped_yaw_is_the_candidate_nearest_the_guess():
    cand = pose2d.wrap_angle(0.3 + np.arange(4) * math.pi / 2)
    assert snap_yaw(0.1, cand) == pytest.approx(0.3)
    assert snap_yaw(math.pi - 0.05, cand) == pytest.approx(0.3 - math.pi)  # across the wrap at pi
    assert snap_yaw(-1.0, cand) == pytest.approx(0.3 - math.pi / 2)


def test_images_without_horizontal_lines_give_no_answer():
    flat = np.full((256, 512, 3), 128, np.uint8)
    res = manhattan_yaw(flat)
    assert res.yaw is None and "horizontal line segments" in res.reason
    # vertical stripes: strong lines, but vertical ones carry no horizontal direction
    stripes = np.zeros((256, 512, 3), np.uint8)
    stripes[:, (np.arange(512) // 16) % 2 == 0] = 255
    theta, _ = horizontal_directions(stripes)
    assert len(theta) < ManhattanConfig().min_segments
    assert manhattan_yaw(stripes).yaw is None
    assert relative_yaw_candidates(ManhattanYaw(None, 0.0, 0), ManhattanYaw(0.2, 0.9, 50)) is None


def test_result_is_deterministic_and_independent_of_input_size(pairs):
    img = pairs[1].anchor_rgb
    a, b = manhattan_yaw(img), manhattan_yaw(img.copy())
    assert a == b
    big = np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)  # 1024 x 512: resized to the same working width
    assert _deg_mod90(manhattan_yaw(big).yaw, a.yaw) < 0.5


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="2:1 equirectangular"):
        manhattan_yaw(np.zeros((100, 100, 3), np.uint8))


def test_the_estimator_takes_the_line_yaw(tiny_ckpt, pairs):
    from psmnet_core.inference import PSMNetEstimator, line_yaw_from_images

    p = pairs[2]
    h = p.camera_height
    guess = np.array([p.pose[0], p.pose[1], p.pose[2] + math.radians(25.0)])
    for refinement in ("sp2", "sp2+align"):
        est = PSMNetEstimator(tiny_ckpt, pose_refinement=refinement, yaw_from_lines=True)
        res = est.estimate(p.anchor_rgb, p.secondary_rgb, guess, h)
        assert res.refinement["line_yaw"] is True and "line_yaw" in res.timing_ms
        # the candidates come from the images as given (256 rows here), not from the network's 64-row input
        prep = est.prepare(p.anchor_rgb, p.secondary_rgb, guess, h)
        cand = line_yaw_from_images(p.anchor_rgb, p.secondary_rgb)
        assert np.array_equal(prep.line_candidates, cand)
        start = snap_yaw(guess[2], cand)
        assert abs(pose2d.wrap_angle(start - p.pose[2])) < math.radians(4.0)
        # the registration holds the line yaw and fits the translation only
        assert abs(pose2d.wrap_angle(res.pose[2] - start)) <= 1e-6
        assert res.covariance[2, 2] == pytest.approx(math.radians(1.5) ** 2)
        assert res.covariance[0, 2] == res.covariance[1, 2] == 0.0
    off = PSMNetEstimator(tiny_ckpt, pose_refinement="sp2", yaw_from_lines=False)
    res = off.estimate(p.anchor_rgb, p.secondary_rgb, guess, h)
    assert res.refinement is None and "line_yaw" not in res.timing_ms
    assert PSMNetEstimator(tiny_ckpt).yaw_from_lines  # on by default


def test_run_stages_leaves_an_exact_pose_alone(tiny_ckpt, pairs):
    from psmnet_core.inference import PSMNetEstimator, run_stages

    est = PSMNetEstimator(tiny_ckpt)
    p = pairs[3]
    prep = est.prepare(p.anchor_rgb, p.secondary_rgb, p.pose + np.array([0.0, 0.0, 0.3]), p.camera_height)
    guess = torch.as_tensor(prep.pose_units[None], dtype=torch.float32)
    with torch.inference_mode():
        out, _ = run_stages(est.model, prep.anchor[None], prep.secondary[None], guess, "none", yaw_from_lines=True)
    assert torch.equal(out["pose"], guess) and out["line_yaw"] == [False]


def test_evaluation_takes_the_lines_from_the_source_panoramas(zind_sample_dir):
    from psmnet_core.datasets import build_dataset
    from psmnet_core.experiments.evaluate import source_lines
    from psmnet_core.geometry.topdown import TopDownGrid
    from psmnet_core.inference import LINE_YAW_MAX_HEIGHT, line_yaw_from_images

    ds = build_dataset({"kind": "zind", "path": str(zind_sample_dir), "root": str(zind_sample_dir)}, 64,
                       TopDownGrid(64, 160.0), augment=None)
    lines = source_lines(ds)
    pair = ds.pairs[5]
    want = line_yaw_from_images(*ds.panoramas(5, LINE_YAW_MAX_HEIGHT))
    assert np.array_equal(lines(pair.id), want)
    true_yaw = ds.record(5).pose[2]
    assert min(abs(pose2d.wrap_angle(c - true_yaw)) for c in want) < math.radians(2.0)
