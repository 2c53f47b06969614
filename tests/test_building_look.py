"""The fixed look of a synthetic "building" (psmnet_core/synth/building_look.py)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from psmnet_core.synth.building_look import BuildingLook, apply_building_look, rotate_hue, write_building

NEUTRAL = BuildingLook(hue_deg=0.0, white_balance=(1.0, 1.0, 1.0), gamma=1.0, jpeg_quality=0)


def _image(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)


def test_neutral_look_is_the_identity_and_the_look_is_deterministic():
    img = _image()
    np.testing.assert_array_equal(apply_building_look(img, NEUTRAL), img)
    a, b = apply_building_look(img), apply_building_look(img.copy())
    assert a.dtype == np.uint8 and a.shape == img.shape
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - img).mean() > 10  # it does change the image


def test_hue_turns_red_to_green_and_keeps_greys():
    red = np.zeros((4, 8, 3), np.uint8)
    red[..., 0] = 200
    green = rotate_hue(red, 120.0)
    assert green[..., 1].min() > 190 and green[..., 0].max() < 10 and green[..., 2].max() < 10
    grey = np.full((4, 8, 3), 128, np.uint8)
    np.testing.assert_array_equal(rotate_hue(grey, 120.0), grey)
    np.testing.assert_array_equal(rotate_hue(red, 360.0), red)


def test_white_balance_and_gamma_act_per_channel():
    img = np.full((4, 8, 3), 100, np.uint8)
    warm = apply_building_look(img, BuildingLook(hue_deg=0, white_balance=(1.2, 1.0, 0.8), gamma=1.0, jpeg_quality=0))
    assert tuple(warm[0, 0]) == (120, 100, 80)
    lifted = apply_building_look(img, BuildingLook(hue_deg=0, white_balance=(1, 1, 1), gamma=2.0, jpeg_quality=0))
    assert lifted[0, 0, 0] == round(255 * (100 / 255) ** 0.5)


def test_bad_looks_and_images_are_refused():
    with pytest.raises(ValueError, match="white_balance"):
        BuildingLook(white_balance=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="gamma"):
        BuildingLook(gamma=0.0)
    with pytest.raises(ValueError, match="uint8"):
        apply_building_look(np.zeros((4, 8, 3), np.float32))


def test_write_building_copies_the_truth_and_restyles_every_image(tmp_path):
    src = tmp_path / "set"
    (src / "images").mkdir(parents=True)
    lines = []
    for k in range(2):
        for view in ("anchor", "secondary"):
            cv2.imwrite(str(src / "images" / f"p{k}_{view}.png"), _image(k)[..., ::-1])
        lines.append(json.dumps({"id": f"p{k}", "anchor_image": f"images/p{k}_anchor.png",
                                 "secondary_image": f"images/p{k}_secondary.png"}))
    (src / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    (src / "ground_truth.jsonl").write_text('{"id": "p0"}\n{"id": "p1"}\n')
    dst = tmp_path / "building"
    assert write_building(src, dst) == 4
    assert (dst / "pairs.jsonl").read_bytes() == (src / "pairs.jsonl").read_bytes()
    assert (dst / "ground_truth.jsonl").read_bytes() == (src / "ground_truth.jsonl").read_bytes()
    assert json.loads((dst / "look.json").read_text())["look"]["hue_deg"] == BuildingLook().hue_deg
    out = cv2.imread(str(dst / "images" / "p1_anchor.png"))[..., ::-1]
    assert out.shape == (32, 64, 3)
    np.testing.assert_array_equal(out, apply_building_look(_image(1)))  # PNG in, PNG out: exact


def test_write_building_names_a_missing_field(tmp_path):
    (tmp_path / "pairs.jsonl").write_text('{"id": "p0", "anchor_image": "a.png"}\n')
    with pytest.raises(ValueError, match="pairs.jsonl:1: no secondary_image"):
        write_building(tmp_path, tmp_path / "out")
    with pytest.raises(ValueError, match="would overwrite its source"):
        write_building(tmp_path, tmp_path / ".")
    with pytest.raises(FileNotFoundError, match="no pairs.jsonl"):
        write_building(tmp_path / "nothing", tmp_path / "out")
