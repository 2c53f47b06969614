"""psmnet-eval checks its options and its output folder before any model loads."""
from __future__ import annotations

import pytest

from psmnet_core.experiments import evaluate
from psmnet_core.checkpoint import save_checkpoint
from psmnet_core.model import PSMNet, PSMNetConfig


@pytest.mark.parametrize("argv,needle", [
    (["--batch-size", "0"], "in [1, 1024]"), (["--threads", "-2"], "in [0, 1024]"),
    (["--max-pairs", "-1"], ">= 0"), (["--sweep-levels", "-3"], "in [0, 1000]"),
])
def test_numeric_options_are_range_checked(toy_set, tmp_path, capsys, argv, needle):
    assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(tmp_path / "e"), *argv]) == 2
    assert needle in capsys.readouterr().err and not (tmp_path / "e").exists()


def test_output_inside_the_data_or_under_a_file_is_refused(toy_set, tmp_path, capsys):
    before = sorted(p.name for p in toy_set.rglob("*"))
    assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(toy_set / "eval")]) == 2
    assert "inside the input" in capsys.readouterr().err
    assert sorted(p.name for p in toy_set.rglob("*")) == before
    (tmp_path / "f").write_text("x")
    assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(tmp_path / "f" / "e")]) == 2
    assert "is a file" in capsys.readouterr().err


def test_a_checkpoint_with_zero_transformer_heads_is_a_clear_error(toy_set, tmp_path, capsys):
    cfg = PSMNetConfig.tiny()
    bad = dict(cfg.to_dict(), transformer_heads=0)
    save_checkpoint(tmp_path / "zero.pt", bad, PSMNet(cfg).state_dict(), {"steps": 0})
    rc = evaluate.main(["--checkpoint", str(tmp_path / "zero.pt"), "--data", str(toy_set), "--out", str(tmp_path / "e")])
    err = capsys.readouterr().err
    assert rc == 2 and "transformer_heads must be >= 1" in err and "zero.pt" in err
