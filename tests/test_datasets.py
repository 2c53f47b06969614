"""Datasets: items, equirect floor masks, augmentation consistency, sampling, caches (synthetic + toy pairs)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from psmnet_core.datasets import build_dataset, collate_pairs, record_to_item
from psmnet_core.datasets import augment as A
from psmnet_core.datasets.common import equirect_floor_mask, signed_area
from psmnet_core.datasets.sampling import StepBatchSampler, sample_key
from psmnet_core.datasets.synthetic import (CachedPairDataset, cache_path, read_cached_record, synth_pair_to_record,
                                            write_cached_record)
from psmnet_core.datasets.toy import toy_pair
from psmnet_core.geometry import pose2d, projections
from psmnet_core.geometry.topdown import TopDownGrid

H = 64
GRID = TopDownGrid(64, 160.0)


@pytest.fixture(scope="module")
def synth_record():
    from psmnet_core.synth import make_pair

    return synth_pair_to_record(make_pair(10_000_003, width=2 * H))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def geometric_consistency(rec) -> dict:
    """How well masks, layouts and the true pose of a record agree, measured in A's top-down view."""
    it = record_to_item(rec, GRID, H)
    pose = it["pose_true"][None]
    ma = projections.e2p(it["equi_mask_anchor"][None], GRID)[0, 0].numpy() > 0.5
    mb = projections.cp2(it["equi_mask_secondary"][None], pose, GRID)[0, 0].numpy() > 0.5
    la = GRID.rasterize(rec.layout_anchor)
    lb = GRID.rasterize(pose2d.apply(rec.pose, rec.layout_secondary))
    joint = it["topdown_mask"][0].numpy() > 0.5
    # "joint" depends on the pose through CP2: the floor both masks show must make up the joint layout
    return {"a": _iou(ma, la), "b": _iou(mb, lb), "joint": _iou(ma | mb, joint)}


def image_consistency(rec, pose=None) -> float:
    """Mean colour difference of E2P(A) and CP2(B) on the floor both see (toy room: exact textures)."""
    it = record_to_item(rec, GRID, H)
    p = it["pose_true"][None] if pose is None else torch.as_tensor(pose, dtype=torch.float32)[None]
    ea = projections.e2p(it["anchor"][None], GRID)[0]
    eb = projections.cp2(it["secondary"][None], p, GRID)[0]
    both = GRID.rasterize(rec.joint_layout) & (np.linalg.norm(GRID.floor_points(), axis=-1) < 3.0)
    return float((ea - eb).abs().mean(0).numpy()[both].mean())


def test_item_has_the_agreed_keys_shapes_and_units(synth_record):
    it = record_to_item(synth_record, GRID, H)
    assert it["anchor"].shape == it["secondary"].shape == (3, H, 2 * H)
    assert 0.0 <= float(it["anchor"].min()) and float(it["anchor"].max()) <= 1.0
    assert it["equi_mask_anchor"].shape == (1, H, 2 * H) and it["topdown_mask"].shape == (1, 64, 64)
    assert it["pose_true"].shape == it["pose_guess"].shape == (3,)
    # camera-height units: the floor boundary polygon of A is a few units across, metres / camera height
    assert 1.0 < synth_record.camera_height < 2.0
    assert signed_area(synth_record.joint_layout) > 0 and signed_area(synth_record.layout_anchor) > 0
    batch = collate_pairs([it, it])
    assert batch["anchor"].shape == (2, 3, H, 2 * H) and isinstance(batch["joint_layout"], list)
    assert batch["id"] == [it["id"]] * 2


def test_equirect_mask_of_the_layout_matches_the_renderers_floor(synth_record):
    from psmnet_core.synth import make_pair

    p = make_pair(10_000_003, width=2 * H)
    m = equirect_floor_mask(synth_record.layout_anchor, H)
    assert (m == p.floor_mask_anchor).mean() > 0.995
    assert not m[: H // 2].any() and m[-1].all()


def test_mask_with_the_camera_outside_the_polygon_and_across_the_seam():
    square = np.array([[-3.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [-3.0, -1.0]])  # behind the camera: the seam
    m = equirect_floor_mask(square, 32)
    cols = np.where(m.any(0))[0]
    assert 0 in cols and 63 in cols and 32 not in cols  # both image edges, not the front
    assert not m[-1].all()


@pytest.mark.parametrize("name", ["swap", "mirror", "roll_a", "roll_b", "all"])
def test_each_augmentation_keeps_masks_layouts_and_pose_consistent(synth_record, name):
    rec = synth_record
    base = geometric_consistency(rec)
    ops = {
        "swap": lambda r: A.swap_anchor(r),
        "mirror": lambda r: A.mirror(r),
        "roll_a": lambda r: A.roll_anchor(r, 37),
        "roll_b": lambda r: A.roll_secondary(r, -21),
        "all": lambda r: A.augment_record(r, A.AugmentConfig(swap_probability=1, mirror_probability=1), np.random.default_rng(1)),
    }
    out = ops[name](rec)
    got = geometric_consistency(out)
    if name in ("swap", "all"):  # the anchor swap exchanges the roles: compare each view with its old self
        base = {"a": base["b"], "b": base["a"], "joint": base["joint"]}
    for k in ("a", "b", "joint"):
        assert got[k] > min(0.95, base[k] - 0.02), (name, k, got, base)
    assert signed_area(out.joint_layout) > 0 and signed_area(out.layout_secondary) > 0
    assert abs(signed_area(out.joint_layout) - signed_area(rec.joint_layout)) < 1e-6  # rigid motions keep area


def test_a_wrong_pose_update_would_be_caught(synth_record):
    rolled = A.roll_secondary(synth_record, 30)
    rolled.pose = synth_record.pose.copy()  # forget to update the yaw
    assert geometric_consistency(rolled)["joint"] < 0.9


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_augmented_toy_pair_cp2_of_b_matches_e2p_of_a(seed):
    rec = toy_pair(seed, H)
    out = A.augment_record(rec, A.AugmentConfig(swap_probability=0.5, mirror_probability=0.5, photometric=False,
                                                pose_noise=False), np.random.default_rng(seed))
    base = image_consistency(rec)  # resampling blur of the unaugmented pair
    good = image_consistency(out)
    wrong = image_consistency(out, pose=np.asarray(out.pose) + np.array([0.0, 0.0, math.radians(12)]))
    assert good < 1.15 * base + 0.005, (good, base)
    assert wrong > 1.5 * good, (good, wrong)


def test_pose_noise_is_bounded_and_in_metres():
    rng = np.random.default_rng(0)
    noise = np.stack([A.sample_pose_noise(rng, 1.0, math.radians(40)) for _ in range(2000)])
    r = np.linalg.norm(noise[:, :2], axis=1)
    assert r.max() <= 1.0 and r.mean() == pytest.approx(0.5, abs=0.03)
    assert np.abs(noise[:, 2]).max() <= math.radians(40) and np.abs(noise[:, 2]).mean() == pytest.approx(math.radians(20), abs=0.02)
    rec = toy_pair(3, H)
    out = A.add_pose_noise(rec, np.array([1.0, 0.0, 0.0]) * A.units_per_metre(rec))
    assert (out.pose_guess[0] - rec.pose[0]) * rec.camera_height == pytest.approx(1.0)


def test_augmentation_is_reproducible_from_the_sample_key():
    ds = build_dataset({"kind": "toy", "length": 4}, H, GRID, augment=A.AugmentConfig(), seed=3)
    a, b = ds[(1, 17)], ds[(1, 17)]
    assert torch.equal(a["anchor"], b["anchor"]) and torch.equal(a["pose_guess"], b["pose_guess"])
    c = ds[(1, 18)]
    assert not torch.equal(a["pose_guess"], c["pose_guess"])


def test_step_sampler_shards_and_resumes_by_step():
    full = StepBatchSampler(10, 4, 0, 5, seed=1)
    keys = [k for step in full for k in step]
    assert len(keys) == 20 and len({k[1] for k in keys}) == 20  # every sample key once
    epoch0 = sorted(k[0] for k in keys[:10])
    assert epoch0 == list(range(10))  # one epoch covers the dataset
    resumed = [k for step in StepBatchSampler(10, 4, 2, 5, seed=1) for k in step]
    assert resumed == keys[8:]
    r0 = [k for step in StepBatchSampler(10, 4, 0, 5, seed=1, world_size=2, rank=0) for k in step]
    r1 = [k for step in StepBatchSampler(10, 4, 0, 5, seed=1, world_size=2, rank=1) for k in step]
    assert sorted(r0 + r1) == sorted(keys) and not set(r0) & set(r1)
    assert sample_key(13, 10, 1) == (keys[13][0], 13)
    with pytest.raises(ValueError, match="divisible"):
        StepBatchSampler(10, 5, 0, 1, seed=0, world_size=2)


def test_cache_round_trip_and_dataset(tmp_path, synth_record):
    path = cache_path(tmp_path, 5)
    write_cached_record(path, synth_record)
    back = read_cached_record(path)
    assert back.id == synth_record.id
    np.testing.assert_allclose(back.pose, synth_record.pose)
    np.testing.assert_allclose(back.joint_layout, synth_record.joint_layout)
    assert np.abs(back.anchor_rgb.astype(int) - synth_record.anchor_rgb).mean() < 6  # JPEG
    ds = CachedPairDataset(tmp_path, H, GRID)
    assert len(ds) == 1 and ds[0]["anchor"].shape == (3, H, 2 * H)
    # the source images by id, as stored or reduced, never enlarged (evaluate.source_panoramas)
    from psmnet_core.experiments.evaluate import source_edges, source_panoramas

    assert ds.source_ids() == [ds[0]["id"]]
    rows = back.anchor_rgb.shape[0]
    a, b = source_panoramas(ds)(ds[0]["id"], rows // 2)
    assert a.shape == (rows // 2, rows, 3) and b.shape == a.shape
    assert source_panoramas(ds)(ds[0]["id"], 4 * rows)[0].shape == back.anchor_rgb.shape
    assert source_edges(ds)(ds[0]["id"])[0].shape == (rows, 2 * rows)
    (tmp_path / "pair_000000006.npz").write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="pair_000000006"):
        CachedPairDataset(tmp_path, H, GRID)[1]


def test_on_the_fly_synthetic_dataset_uses_training_seeds():
    ds = build_dataset({"kind": "synthetic"}, H, GRID)
    it = ds[3]
    assert it["id"] == "synth_10000003"
    assert it["anchor"].shape == (3, H, 2 * H)


def test_unknown_kind_and_bad_augment_keys_are_refused():
    with pytest.raises(ValueError, match="unknown"):
        build_dataset({"kind": "nope"}, H, GRID)
    with pytest.raises(ValueError, match="rotation"):
        A.AugmentConfig.from_dict({"rotation": 3})
