"""psmnet-synth never overwrites an earlier set and checks its options and output before rendering."""
from __future__ import annotations

import pytest

import psmnet_core.synth.cli as cli


def _no_render(monkeypatch):
    monkeypatch.setattr(cli, "make_pair", lambda *a: (_ for _ in ()).throw(AssertionError("rendered")))


@pytest.mark.parametrize("fmt,first", [("jsonl", "pairs.jsonl"), ("zind", "zind_data.json")])
def test_a_folder_holding_a_set_is_refused_and_left_as_it_was(tmp_path, monkeypatch, capsys, fmt, first):
    assert cli.main(["--out", str(tmp_path / "s"), "--pairs", "1", "--width", "64", "--format", fmt]) == 0
    before = {p: p.read_bytes() for p in (tmp_path / "s").rglob("*") if p.is_file()}
    _no_render(monkeypatch)
    for again in ("jsonl", "zind"):
        assert cli.main(["--out", str(tmp_path / "s"), "--pairs", "1", "--width", "64", "--format", again]) == 2
        assert "already holds a synthetic set" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in (tmp_path / "s").rglob("*") if p.is_file()} == before
    assert first in {p.name for p in before}


def test_an_empty_existing_folder_is_used(tmp_path):
    (tmp_path / "s").mkdir()
    assert cli.main(["--out", str(tmp_path / "s"), "--pairs", "1", "--width", "64"]) == 0
    assert (tmp_path / "s" / "pairs.jsonl").is_file()


def test_an_output_under_a_file_is_refused_before_rendering(tmp_path, monkeypatch, capsys):
    _no_render(monkeypatch)
    (tmp_path / "f").write_text("x")
    assert cli.main(["--out", str(tmp_path / "f" / "s"), "--pairs", "1"]) == 2
    assert "is a file" in capsys.readouterr().err


@pytest.mark.parametrize("argv,needle", [
    (["--pose-noise-m", "nan"], "finite"), (["--pose-noise-m", "-1"], "in [0, 100]"),
    (["--pose-noise-deg", "-5"], "in [0, 180]"), (["--pairs", "0"], "in [1, 10000000]"),
    (["--workers", "0"], "in [1, 256]"), (["--jpeg-quality", "101"], "in [1, 100]"),
])
def test_numeric_options_are_checked_at_parse_time(tmp_path, capsys, argv, needle):
    args = ["--out", str(tmp_path / "s"), "--pairs", "1", *argv]
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 2 and needle in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
