"""Appearance randomisation (psmnet_core/datasets/appearance.py and its place in augment_record)."""
from __future__ import annotations

import numpy as np
import pytest

from psmnet_core.datasets import appearance as L
from psmnet_core.datasets import augment as A
from psmnet_core.datasets.common import equirect_floor_mask
from psmnet_core.datasets.synthetic import synth_pair_to_record

H = 64
SQUARE = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])  # camera-height units, camera inside


@pytest.fixture(scope="module")
def record():
    from psmnet_core.synth import make_pair

    return synth_pair_to_record(make_pair(10_000_003, width=2 * H))


@pytest.fixture(scope="module")
def image(record):
    return record.anchor_rgb.astype(np.float32) / 255.0


def _all_steps(img, floor, seed):
    g = np.random.default_rng(seed)
    return [L.sun_patches(img, floor, g), L.blown_highlights(img, g), L.camera_tone(img, g),
            L.stitch_seam(img, g), L.sensor(img, g)]


def test_every_step_keeps_shape_and_range_and_is_fixed_by_its_seed(image, record):
    first = _all_steps(image, record.layout_anchor, 7)
    again = _all_steps(image, record.layout_anchor, 7)
    other = _all_steps(image, record.layout_anchor, 8)
    for name, a, b, c in zip(("sun", "highlights", "tone", "seam", "sensor"), first, again, other):
        assert a.shape == image.shape and a.dtype == np.float32, name
        assert a.min() >= 0.0 and a.max() <= 1.0, name
        assert np.array_equal(a, b), name
        assert not np.array_equal(a, c), name
        assert not np.array_equal(a, image), name


def test_a_bad_image_is_refused_by_name():
    with pytest.raises(ValueError, match="float32 \\(H, 2H, 3\\)"):
        L.camera_tone(np.zeros((8, 8, 3), np.float32), np.random.default_rng(0))


def test_sun_patches_lie_on_the_visible_floor_and_brighten_it():
    floor = equirect_floor_mask(SQUARE, H)
    for seed in range(5):
        mask = L.sun_patch_mask(SQUARE, H, np.random.default_rng(seed), patches=2)
        assert mask.sum() > 20, seed  # at least a few pixels: patches are a metre or so across
        assert not (mask.astype(bool) & ~floor).any(), seed  # never on a wall or the ceiling
    grey = np.full((H, 2 * H, 3), 0.3, np.float32)
    lit = L.sun_patches(grey, SQUARE, np.random.default_rng(0))
    brighter = lit.mean(-1) > 0.31
    assert brighter.any()
    assert not brighter[: H // 2].any()  # nothing above the horizon
    assert lit[brighter].mean() > 0.4  # 1.4-2.5 times as bright
    # no visible floor (a degenerate layout): nothing to light
    assert L.sun_patch_mask(np.zeros((2, 2)), H, np.random.default_rng(0)).sum() == 0


def test_blown_highlights_whiten_a_bright_window_and_leave_far_walls():
    img = np.full((H, 2 * H, 3), 0.4, np.float32)
    img[10:20, 30:44] = 0.9  # a window, about 2 % of the image
    out = L.blown_highlights(img, np.random.default_rng(3))
    assert out[12:18, 33:41].min() > 0.97
    assert out[14, 36 + H].max() == pytest.approx(0.4, abs=1e-6)  # half the panorama away: untouched
    assert out[21:24, 30:44].mean() > 0.4  # the bloom spills onto the wall below the window


def test_camera_tone_at_strength_zero_is_the_identity_and_otherwise_moves_colour(image):
    same = L.camera_tone(image, np.random.default_rng(0), strength=0.0)
    np.testing.assert_allclose(same, image, atol=1e-4)
    toned = L.camera_tone(image, np.random.default_rng(0))
    ratios = [toned[..., c].mean() / max(1e-6, image[..., c].mean()) for c in range(3)]
    assert max(ratios) - min(ratios) > 1e-3  # white balance moves the channels apart


def test_stitch_seam_scales_one_lens_half_only():
    img = np.full((H, 2 * H, 3), 0.5, np.float32)
    out = L.stitch_seam(img, np.random.default_rng(1))
    ratio = out[0, :, 0] / 0.5
    changed = np.abs(ratio - 1.0) > 1e-6
    assert H // 2 <= changed.sum() <= H + 1  # about half of the 2H columns, soft edges included
    full = ratio[np.argmax(np.abs(ratio - 1.0))]
    assert 0.03 - 1e-6 <= abs(full - 1.0) <= 0.12 + 1e-6
    assert np.array_equal(out[:, :, 0], out[:, :, 2])  # a gain, not a colour cast


def test_sensor_keeps_the_picture_but_not_its_pixels(image):
    out = L.sensor(image, np.random.default_rng(2))
    assert abs(float(out.mean() - image.mean())) < 0.02
    assert np.abs(out - image).mean() > 1e-3


def test_appearance_changes_images_only_and_is_reproducible(record):
    on = A.AugmentConfig(sun_patch_probability=1.0, highlight_probability=1.0, camera_tone_probability=1.0,
                         seam_probability=1.0, sensor_probability=1.0)
    off = A.AugmentConfig()
    a = A.augment_record(record, on, np.random.default_rng(11))
    b = A.augment_record(record, off, np.random.default_rng(11))
    c = A.augment_record(record, on, np.random.default_rng(11))
    # the same geometry, guess and labels as without it: the appearance draws come after all others
    for key in ("pose", "pose_guess", "layout_anchor", "layout_secondary", "joint_layout"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    assert not np.array_equal(a.anchor_rgb, b.anchor_rgb)
    assert not np.array_equal(a.secondary_rgb, b.secondary_rgb)
    assert np.array_equal(a.anchor_rgb, c.anchor_rgb) and np.array_equal(a.secondary_rgb, c.secondary_rgb)
    assert a.anchor_rgb.dtype == np.uint8 and a.anchor_rgb.shape == record.anchor_rgb.shape


def test_one_step_on_leaves_the_others_draws(record):
    """Each step has a generator of its own: adding sun patches (which draw many numbers) leaves the seam
    where it was, seen above the horizon, where no sun patch falls."""
    seam = A.AugmentConfig(photometric=False, seam_probability=1.0)
    both = A.AugmentConfig(photometric=False, seam_probability=1.0, sun_patch_probability=1.0)
    a = A.augment_record(record, seam, np.random.default_rng(5))
    b = A.augment_record(record, both, np.random.default_rng(5))
    assert not np.array_equal(a.anchor_rgb, b.anchor_rgb)  # the sun is there
    assert np.array_equal(a.anchor_rgb[: H // 2], b.anchor_rgb[: H // 2])
    assert not np.array_equal(a.anchor_rgb[: H // 2], record.anchor_rgb[: H // 2])  # and so is the seam


@pytest.mark.parametrize("lever, baseline", [("psmnet_appearance", "psmnet_edges_off"),
                                             ("single_view_appearance", "single_view_appearance_off"),
                                             ("psmnet_appearance_v2", "psmnet_appearance_v2_off"),
                                             ("single_view_appearance_v2", "single_view_appearance_v2_off")])
def test_the_lever_configs_differ_from_their_baseline_only_in_the_appearance(lever, baseline):
    from pathlib import Path

    from psmnet_core.experiments.train import load_config

    root = Path(__file__).resolve().parents[1] / "psmnet_core" / "configs"
    on, off = load_config(root / f"{lever}.yaml"), load_config(root / f"{baseline}.yaml")
    look = {f"{k}_probability" for k in A._LOOK_STEPS}
    assert A.appearance_on(A.AugmentConfig.from_dict(on["augment"]))
    assert not A.appearance_on(A.AugmentConfig.from_dict(off["augment"]))
    assert {k: v for k, v in on["augment"].items() if k not in look} == off["augment"]
    assert {k: v for k, v in on["train"].items() if k != "out_dir"} == {k: v for k, v in off["train"].items()
                                                                        if k != "out_dir"}
    assert on["model"] == off["model"] and on["data"] == off["data"]


def test_exposure_darkens_by_the_drawn_stops_and_off_keeps_the_draws(record):
    img = record.anchor_rgb
    rng = lambda: np.random.default_rng(7)  # noqa: E731
    plain = A.AugmentConfig(brightness=0.0, contrast=0.0, saturation=0.0, gamma=0.0)
    dark = A.AugmentConfig(brightness=0.0, contrast=0.0, saturation=0.0, gamma=0.0, exposure_stops=(-1.0, -1.0))
    base = A.photometric_jitter(img, rng(), plain).astype(np.float64)
    out = A.photometric_jitter(img, rng(), dark).astype(np.float64)
    assert np.array_equal(base, img.astype(np.float64))  # nothing on: the image as it was
    # one stop darker in linear light: the stored values times 2 ** (-1 / 2.2), to the rounding of uint8
    assert np.abs(out - base * 2.0 ** (-1.0 / 2.2)).max() <= 1.0
    # a range draws per image, reproducibly; the default draws nothing, so the jitter's numbers stay as they were
    wide = A.AugmentConfig(exposure_stops=(-1.5, 0.0))
    assert np.array_equal(A.photometric_jitter(img, rng(), wide), A.photometric_jitter(img, rng(), wide))
    g1, g2 = rng(), rng()
    A.photometric_jitter(img, g1, A.AugmentConfig())
    A.photometric_jitter(img, g2, wide)
    assert g2.uniform() != g1.uniform()  # the range took one number more
    assert A.photometric_jitter(img, rng(), wide).mean() <= A.photometric_jitter(img, rng(), A.AugmentConfig()).mean()


def test_exposure_stops_are_checked():
    with pytest.raises(ValueError, match="exposure_stops"):
        A.AugmentConfig.from_dict({"exposure_stops": [0.0, -1.0]})
    with pytest.raises(ValueError, match="exposure_stops"):
        A.AugmentConfig.from_dict({"exposure_stops": 1.0})
    with pytest.raises(ValueError, match="exposure_stops"):
        A.AugmentConfig(exposure_stops=(float("-inf"), 0.0))
    with pytest.raises(ValueError, match="exposure_stops"):
        A.AugmentConfig(exposure_stops=(False, True))
    with pytest.raises(ValueError, match="photometric"):
        A.AugmentConfig.from_dict({"exposure_stops": [-1.0, 0.0], "photometric": False})
    assert A.AugmentConfig.none().exposure_stops == (0.0, 0.0)
    assert A.AugmentConfig.from_dict({"exposure_stops": [-1.5, 0]}).exposure_stops == (-1.5, 0.0)


@pytest.mark.parametrize("lever, baseline", [("psmnet_exposure", "psmnet_edges_off"),
                                             ("single_view_exposure", "single_view_appearance_off")])
def test_the_exposure_configs_differ_from_their_baseline_only_in_the_exposure(lever, baseline):
    from pathlib import Path

    from psmnet_core.experiments.train import load_config

    root = Path(__file__).resolve().parents[1] / "psmnet_core" / "configs"
    on, off = load_config(root / f"{lever}.yaml"), load_config(root / f"{baseline}.yaml")
    assert A.AugmentConfig.from_dict(on["augment"]).exposure_stops == (-1.5, 0.0)
    assert {k: v for k, v in on["augment"].items() if k != "exposure_stops"} == off["augment"]
    assert {k: v for k, v in on["train"].items() if k != "out_dir"} == {k: v for k, v in off["train"].items()
                                                                        if k != "out_dir"}
    assert on["model"] == off["model"] and on["data"] == off["data"]
