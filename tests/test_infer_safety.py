"""psmnet-infer never loses or corrupts data: inputs are never written, one bad line costs one line,
output is strict JSON in input order at every moment, and an interrupted run resumes exactly."""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import psmnet_core.inference as inference
from psmnet_core.cli_io import split_jsonl
from psmnet_core.infer_cli import main


def _strict(text: str):
    def refuse(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def _line(pid, a="a.png", b="b.jpg", x=0.5, h=1.6, **extra) -> str:
    rec = {"id": pid, "anchor_image": a, "secondary_image": b, "pose_guess": {"x": x, "y": -0.2, "yaw": 0.3},
           "camera_height": h, **extra}
    return json.dumps(rec)


@pytest.fixture()
def work(tmp_path, tiny_ckpt):
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (128, 256, 3), dtype=np.uint8), (5, 5), 2)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    cv2.imwrite(str(tmp_path / "b.jpg"), img[:, ::-1])
    jpg = (tmp_path / "b.jpg").read_bytes()
    (tmp_path / "truncated.jpg").write_bytes(jpg[: len(jpg) * 2 // 3])
    damaged = bytearray(jpg)
    for i in range(len(jpg) // 2, len(jpg) // 2 + 80):
        damaged[i] ^= 0x55
    (tmp_path / "damaged.jpg").write_bytes(bytes(damaged))
    cv2.imwrite(str(tmp_path / "tiny.png"), img[:1, :2])
    (tmp_path / "tiny.pt").symlink_to(tiny_ckpt)
    return tmp_path


def _run(work, lines, *extra, name="pairs.jsonl", out="out.jsonl"):
    pairs = work / name
    data = lines if isinstance(lines, bytes) else ("\n".join(lines) + "\n").encode("utf-8")
    pairs.write_bytes(data)
    rc = main([str(pairs), "--out", str(work / out), "--checkpoint", str(work / "tiny.pt"), "--no-progress", *extra])
    return rc, (work / out)


def _no_model(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("the model was loaded before the output was checked")

    monkeypatch.setattr(inference, "PSMNetEstimator", refuse)


# ------------------------------------------------------------------------------------------------ inputs


def test_output_equal_to_input_or_a_link_to_it_is_refused_before_the_model_loads(work, monkeypatch, capsys):
    _no_model(monkeypatch)
    pairs = work / "pairs.jsonl"
    pairs.write_text(_line("p") + "\n")
    before = pairs.read_bytes()
    assert main([str(pairs), "--out", str(pairs), "--checkpoint", str(work / "tiny.pt")]) == 2
    assert "inputs are never written" in capsys.readouterr().err
    (work / "link.jsonl").symlink_to(pairs)
    assert main([str(pairs), "--out", str(work / "link.jsonl"), "--resume", "--checkpoint", str(work / "tiny.pt")]) == 2
    assert pairs.read_bytes() == before


@pytest.mark.parametrize("case", ["is_dir", "under_file", "exists"])
def test_unwritable_or_existing_output_is_refused_before_any_work(work, monkeypatch, capsys, case):
    _no_model(monkeypatch)
    pairs = work / "pairs.jsonl"
    pairs.write_text(_line("p") + "\n")
    out = {"is_dir": work, "under_file": work / "a.png" / "out.jsonl", "exists": work / "old.jsonl"}[case]
    if case == "exists":
        out.write_text("precious\n")
    assert main([str(pairs), "--out", str(out), "--checkpoint", str(work / "tiny.pt")]) == 2
    err = capsys.readouterr().err
    assert {"is_dir": "is a folder", "under_file": "is a file", "exists": "already exists"}[case] in err
    if case == "exists":
        assert out.read_text() == "precious\n"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders; the check cannot be seen")
def test_read_only_output_folder_is_refused(work, monkeypatch, capsys):
    _no_model(monkeypatch)
    ro = work / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    (work / "pairs.jsonl").write_text(_line("p") + "\n")
    assert main([str(work / "pairs.jsonl"), "--out", str(ro / "o.jsonl")]) == 2
    assert "cannot write" in capsys.readouterr().err


@pytest.mark.parametrize("argv,needle", [
    (["--num-threads", "0"], "must be in [1, 1024]"),
    (["--batch-size", "0"], "must be in [1, 1024]"),
    (["--manhattan-threshold-deg", "nan"], "must be a finite number"),
    (["--mask-threshold", "1.5"], "must be in (0, 1)"),
])
def test_numeric_options_are_checked_at_parse_time(work, capsys, argv, needle):
    with pytest.raises(SystemExit) as exc:
        main([str(work / "none.jsonl"), "--out", str(work / "o.jsonl"), *argv])
    assert exc.value.code == 2 and needle in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ bad lines


def test_each_hostile_line_costs_only_itself(work):
    huge = 10 ** 400
    lines = [
        _line("good1"),
        '{"id": "bigx", "anchor_image": "a.png", "secondary_image": "b.jpg", "pose_guess": {"x": '
        + str(huge) + ', "y": 0, "yaw": 0}, "camera_height": 1.6}',
        '{"id": "bigh", "anchor_image": "a.png", "secondary_image": "b.jpg", '
        '"pose_guess": {"x": 0, "y": 0, "yaw": 0}, "camera_height": ' + str(huge) + "}",
        "[" * 100000 + "]" * 100000,
        _line("longname", a="x" * 300 + ".png"),
        _line("h1e300", h=1e300),
        _line("far", x=1e30),
        _line("nan_const").replace('"x": 0.5', '"x": NaN'),
        _line("truncated", b="truncated.jpg"),
        _line("damaged", b="damaged.jpg"),
        _line("onebytwo", a="tiny.png", b="tiny.png"),
        _line("good2"),
    ]
    data = ("\n".join(lines[:4]) + "\n").encode() + _line("badXutf8").encode().replace(b"X", b"\xff")
    data += b"\n" + ("\n".join(lines[4:]) + "\n").encode()
    rc, out = _run(work, data)
    assert rc == 0
    res = [_strict(x) for x in out.read_text().split("\n")[:-1]]
    assert len(res) == len(lines) + 1
    ids = [r["id"] for r in res]
    assert ids == ["good1", "bigx", "bigh", None, None, "longname", "h1e300", "far", "nan_const", "truncated", "damaged",
                   "onebytwo", "good2"]
    reasons = {1: "integer of 401 digits", 2: "integer of 401 digits", 3: "nested too deeply", 4: "UTF-8",
               5: "File name too long", 6: "camera_height", 7: "more than 100 m", 8: "pose_guess.x must be a finite number",
               9: "could not be decoded", 10: "damaged", 11: "at least 128x64"}
    for i, r in enumerate(res):
        if i in reasons:
            assert set(r) == {"id", "error"} and reasons[i] in r["error"], (i, r)
        else:
            assert "error" not in r and "layout" in r, r


def test_image_above_the_pixel_limit_is_refused_from_its_header(work, monkeypatch):
    calls = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: calls.append(1) or real(*a))
    rc, out = _run(work, [_line("big")], "--max-image-pixels", "1000")
    assert rc == 1  # every pair failed
    assert "above the limit of 1000" in _strict(out.read_text())["error"]
    assert calls == []  # nothing was decoded


def test_a_batch_with_a_pair_the_network_fails_still_answers_its_good_pairs(work, monkeypatch):
    real = inference.PSMNetEstimator.run_prepared

    def flaky(self, pairs):
        if any(p.camera_height == 1.25 for p in pairs):
            raise RuntimeError("network failure on this pair")
        return real(self, pairs)

    monkeypatch.setattr(inference.PSMNetEstimator, "run_prepared", flaky)
    lines = [_line("g1"), _line("bad", h=1.25), _line("g2"), _line("g3"), _line("g4")]
    rc, out = _run(work, lines, "--batch-size", "4")
    res = [_strict(x) for x in out.read_text().splitlines()]
    assert rc == 0 and [r["id"] for r in res] == ["g1", "bad", "g2", "g3", "g4"]
    assert "network failure" in res[1]["error"]
    assert all("layout" in r for i, r in enumerate(res) if i != 1)


def test_a_run_where_every_pair_fails_exits_nonzero(work):
    rc, out = _run(work, [_line("x", a="none.png"), "not json"])
    assert rc == 1 and len(out.read_text().splitlines()) == 2


@pytest.mark.parametrize("sep", ["\u2028", "\u0085", "\u001c", "\u2029", "\r", "\x0b", "\x0c"])
def test_ids_holding_characters_that_splitlines_breaks_at_keep_the_lines_aligned(work, sep):
    lines = [_line(f"a{sep}b"), _line("plain"), _line(f"{sep}", a="none.png")]
    assert "\n" not in "".join(lines)
    rc, out = _run(work, lines)
    res = [_strict(x) for x in out.read_text().split("\n")[:-1]]
    assert rc == 0 and [r["id"] for r in res] == [f"a{sep}b", "plain", sep]


def test_property_random_ids_and_lines_give_one_strict_line_each_in_order(work):
    rnd = random.Random(1234)

    def rand_id():
        kind = rnd.random()
        if kind < 0.1:
            return rnd.randint(-10 ** 30, 10 ** 30)
        if kind < 0.15:
            return None
        chars = []
        for _ in range(rnd.randint(0, 12)):
            cp = rnd.randint(0, 0x10FFFF)
            if 0xD800 <= cp <= 0xDFFF:  # lone surrogates are not text
                cp = 0x2028
            chars.append(chr(cp))
        return "".join(chars)

    lines, expect = [], []
    for i in range(120):
        pid = rand_id()
        r = rnd.random()
        if r < 0.35:
            lines.append(_line(pid))
        elif r < 0.5:
            lines.append(_line(pid, a="none.png"))
        elif r < 0.6:
            lines.append(_line(pid, h=rnd.choice([-1, 0, "1.6", None, [1]])))
        elif r < 0.7:
            lines.append(json.dumps(pid))  # valid JSON, not an object: id None
            pid = None
        elif r < 0.8:
            lines.append(json.dumps({"id": pid})[: rnd.randint(0, 8)] + "\u2028{")  # broken
            pid = None
        elif r < 0.9:
            lines.append(_line(pid, b="damaged.jpg"))
        else:
            lines.append("")
            pid = None
        expect.append(pid)
    rc, out = _run(work, lines)
    assert rc == 0
    text = out.read_bytes().decode("ascii")  # strict JSON is written as ASCII
    got = [_strict(x) for x in text.split("\n")[:-1]]
    assert [g["id"] for g in got] == expect


# ------------------------------------------------------------------------------------------------ interruption


def _strip_timing(lines):
    out = []
    for raw in lines:
        rec = _strict(raw)
        rec.pop("timing_ms", None)
        out.append(rec)
    return out


def _cli(work, *extra):
    return [sys.executable, "-m", "psmnet_core.infer_cli", str(work / "pairs.jsonl"), "--out", str(work / "o.jsonl"),
            "--checkpoint", str(work / "tiny.pt"), "--no-progress", "--num-threads", "1", *extra]


def _interrupt_after(work, lines_seen: int, sig, total: int) -> subprocess.Popen:
    """A run of ``total`` input lines signalled once ``lines_seen`` output lines are written. On a loaded machine
    the run may write all its lines before this process looks again (and then exit, or be signalled while it
    shuts down): nothing was interrupted, so it starts over from an empty output, at most five times."""
    out = work / "o.jsonl"
    for _ in range(5):
        proc = subprocess.Popen(_cli(work), stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if out.exists() and out.read_bytes().count(b"\n") >= lines_seen:
                break
            time.sleep(0.005)
        finished_alone = proc.poll() is not None
        if not finished_alone:
            proc.send_signal(sig)
        proc.wait(timeout=60)
        if finished_alone and proc.returncode != 0:
            raise AssertionError(f"the run failed before it was signalled: {proc.stderr.read()}")
        if (out.read_bytes().count(b"\n") if out.exists() else 0) < total:
            return proc
        proc.stderr.close()
        out.unlink()
    raise AssertionError("the run wrote every line before it could be interrupted, five times")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_interrupted_run_resumes_to_exactly_the_uninterrupted_output(work, sig):
    rnd = random.Random(int(sig))
    lines = [_line(f"p{i}", x=0.1 * (i % 7), a="a.png" if i % 5 else "none.png") for i in range(50)]
    (work / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    subprocess.run(_cli(work, "--out", str(work / "full.jsonl")), check=True, capture_output=True)
    full = (work / "full.jsonl").read_text().splitlines()

    proc = _interrupt_after(work, rnd.randint(3, 30), sig, len(lines))
    partial = (work / "o.jsonl").read_bytes()
    if sig != signal.SIGKILL:
        assert proc.returncode == 130, proc.stderr.read()
        assert partial.endswith(b"\n") and "--resume" in proc.stderr.read()
    kept = partial[: partial.rfind(b"\n") + 1].decode().splitlines()
    assert 0 < len(kept) < len(lines)
    assert _strip_timing(kept) == _strip_timing(full[: len(kept)])  # valid, in order, already right
    subprocess.run(_cli(work, "--resume"), check=True, capture_output=True)
    assert _strip_timing((work / "o.jsonl").read_text().splitlines()) == _strip_timing(full)


def test_resume_refuses_an_output_of_another_input(work, capsys):
    rc, out = _run(work, [_line("a1"), _line("a2")])
    assert rc == 0
    before = out.read_bytes()
    (work / "other.jsonl").write_text(_line("b1") + "\n" + _line("b2") + "\n")
    assert main([str(work / "other.jsonl"), "--out", str(out), "--resume", "--checkpoint", str(work / "tiny.pt")]) == 2
    assert "answers another input" in capsys.readouterr().err and out.read_bytes() == before


def test_output_file_mode_follows_the_umask(work):
    old = os.umask(0o027)
    try:
        rc, out = _run(work, [_line("p")])
    finally:
        os.umask(old)
    assert rc == 0 and (out.stat().st_mode & 0o777) == 0o640


def test_lines_are_split_on_newline_only():
    assert split_jsonl(b"a\xe2\x80\xa8b\nc\x1cd\r\n\ne\n") == [b"a\xe2\x80\xa8b", b"c\x1cd", b"", b"e"]


@pytest.mark.parametrize("target", ["tiny.pt", "b.jpg", "notes.json"])
def test_resume_onto_a_file_that_is_no_result_leaves_it_untouched(work, monkeypatch, capsys, target):
    (work / "notes.json").write_bytes(b'{"my": "notes"}')  # no final newline
    path = work / target
    before = path.read_bytes()
    (work / "pairs.jsonl").write_text(_line("p") + "\n")
    argv = [str(work / "pairs.jsonl"), "--out", str(path), "--resume", "--checkpoint", str(work / "tiny.pt")]
    _no_model(monkeypatch)
    assert main(argv) == 2
    assert path.read_bytes() == before, capsys.readouterr().err


def test_resume_repairs_a_line_cut_by_a_hard_kill_and_handles_nan_ids(work):
    lines = [_line("a"), _line("x").replace('"id": "x"', '"id": NaN'), _line("b"), _line("c")]
    rc, out = _run(work, lines)
    assert rc == 0
    full = out.read_text().splitlines()
    assert _strict(full[1]) == {"id": None, "error": "id must be strict JSON (no NaN or Infinity): it could not "
                                                     "be written back"}  # not estimated under a missing id
    cut = "\n".join(full[:2]) + "\n" + full[2][:25]  # a kill in the middle of line 3
    out.write_text(cut)
    assert main([str(work / "pairs.jsonl"), "--out", str(out), "--resume", "--checkpoint", str(work / "tiny.pt"),
                 "--no-progress"]) == 0
    assert _strip_timing(out.read_text().splitlines()) == _strip_timing(full)
    # resuming a finished run answers nothing and changes nothing
    before = out.read_bytes()
    assert main([str(work / "pairs.jsonl"), "--out", str(out), "--resume", "--checkpoint", str(work / "tiny.pt"),
                 "--no-progress"]) == 0
    assert out.read_bytes() == before


def test_jpeg_with_large_metadata_before_its_frame_header_is_read(work):
    from psmnet_core.image_decode import decode_image

    jpg = (work / "b.jpg").read_bytes()
    app = b"".join(b"\xff\xe1" + (65000).to_bytes(2, "big") + bytes(64998) for _ in range(2))  # 130 KB of APP1
    big = jpg[:2] + app + jpg[2:]
    assert big.index(b"\xff\xc0") > 65536
    np.testing.assert_array_equal(decode_image(big), decode_image(jpg))
