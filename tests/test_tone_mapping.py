"""The test-time tone mapping measured by scripts/eval_tone_mapping.py."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "eval_tone_mapping.py"


@pytest.fixture(scope="module")
def tone():
    spec = importlib.util.spec_from_file_location("eval_tone_mapping", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _image(level: float, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (level + 0.1 * torch.rand(3, 16, 32, generator=g) - 0.05).clamp(0, 1)


def test_dark_image_median_moves_to_target(tone):
    x = _image(0.4)
    y = tone.map_tone(x, target=0.7, share=1.0)
    assert abs(float(tone.luminance(y).median()) - 0.7) < 0.02
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    # one exponent for every pixel and channel: the mapping keeps each channel's order
    g = tone.tone_gamma(x, target=0.7)
    assert g < 1.0 and torch.allclose(y, x ** g)


def test_bright_image_and_share_zero_unchanged(tone):
    bright = _image(0.85)
    assert tone.tone_gamma(bright, target=0.7) == 1.0
    assert torch.allclose(tone.map_tone(bright, target=0.7), bright)
    dark = _image(0.3)
    assert torch.allclose(tone.map_tone(dark, target=0.7, share=0.0), dark)


def test_share_and_floor_of_the_exponent(tone):
    dark = _image(0.2)
    full = tone.tone_gamma(dark, target=0.7, share=1.0, min_gamma=0.05)
    half = tone.tone_gamma(dark, target=0.7, share=0.5, min_gamma=0.05)
    assert full < half < 1.0 and abs(half - (1 + full) / 2) < 1e-9
    assert tone.tone_gamma(dark, target=0.99, share=1.0, min_gamma=0.5) == 0.5


def test_luminance_rejects_wrong_shape(tone):
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        tone.luminance(torch.zeros(16, 32, 3))


def test_main_maps_the_evaluations_batches_and_restores_collate(tone, monkeypatch, tmp_path):
    from psmnet_core.experiments import evaluate

    seen = {}

    def fake_main(argv):  # stands for psmnet-eval: one dark pair through the module's collate_pairs
        item = {"anchor": torch.full((3, 8, 16), 0.3), "secondary": torch.full((3, 8, 16), 0.9)}
        seen["batch"] = evaluate.collate_pairs([item])
        seen["argv"] = argv
        return 0

    monkeypatch.setattr(evaluate, "collate_pairs", lambda items: {k: torch.stack([i[k] for i in items]) for k in items[0]})
    monkeypatch.setattr(evaluate, "main", fake_main)
    before = evaluate.collate_pairs
    assert tone.main(["--target", "0.6", "--", "--data", "D", "--out", str(tmp_path)]) == 0
    assert seen["argv"] == ["--data", "D", "--out", str(tmp_path)]
    assert abs(float(seen["batch"]["anchor"].median()) - 0.6) < 1e-4  # the dark view brightened to the target
    assert torch.allclose(seen["batch"]["secondary"], torch.full((1, 3, 8, 16), 0.9))  # the bright one kept
    assert evaluate.collate_pairs is before  # the patch is undone
    assert '"target": 0.6' in (tmp_path / "tone_mapping.json").read_text()
