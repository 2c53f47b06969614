"""psmnet-replay never writes its inputs, checks its outputs before work, costs one message per bad
message, refuses damaged images, and leaves no partial bag behind when it is stopped."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from psmnet_ros import replay
from psmnet_ros.example_bag import ANCHOR_FRAME, BagLayout, image_message, write_pair_bag
from psmnet_ros.msg_types import typestore_types
from psmnet_ros.pose_conversion import make_pose_stamped
from test_ros_replay import GuessPlusDelta, _pairs, _read

TS = get_typestore(Stores.ROS2_JAZZY)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def fake_model(monkeypatch):
    made = []

    def factory(checkpoint, device, options):
        made.append(checkpoint)
        return GuessPlusDelta()

    monkeypatch.setattr("psmnet_ros.estimator_factory.default_estimator_factory", factory)
    return made


@pytest.fixture()
def bag(tmp_path):
    return write_pair_bag(tmp_path / "in", _pairs(3), BagLayout())


def _main(bag, out, *extra):
    return replay.main([str(bag), "--out", str(out), "--no-progress", *extra])


def _tree(folder: Path):
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize("where", ["jsonl_is_the_mcap", "out_inside_bag", "pictures_inside_bag", "jsonl_is_checkpoint"])
def test_outputs_that_are_or_lie_in_an_input_are_refused(tmp_path, bag, fake_model, capsys, where):
    mcap = next(bag.glob("*.mcap"))
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"weights")
    before = _tree(bag)
    extra = {
        "jsonl_is_the_mcap": ["--jsonl", str(mcap)],
        "out_inside_bag": [],
        "pictures_inside_bag": ["--pictures", str(bag / "pics")],
        "jsonl_is_checkpoint": ["--jsonl", str(ckpt), "--checkpoint", str(ckpt)],
    }[where]
    out = bag / "out" if where == "out_inside_bag" else tmp_path / "out"
    assert _main(bag, out, *extra) == 2
    assert "inputs are never written" in capsys.readouterr().err or where == "out_inside_bag"
    assert _tree(bag) == before and ckpt.read_bytes() == b"weights"
    assert fake_model == [] and not (tmp_path / "out").exists()


@pytest.mark.parametrize("case,needle", [
    ("jsonl_dir", "is a folder"), ("out_under_file", "is a file"), ("jsonl_under_file", "is a file"),
    ("jsonl_in_out", "inside the input"),
])
def test_unwritable_outputs_are_found_before_the_model_loads(tmp_path, bag, fake_model, capsys, case, needle):
    blocker = tmp_path / "plain_file"
    blocker.write_text("x")
    out, extra = tmp_path / "out", []
    if case == "jsonl_dir":
        (tmp_path / "d").mkdir()
        extra = ["--jsonl", str(tmp_path / "d")]
    elif case == "out_under_file":
        out = blocker / "out"
    elif case == "jsonl_under_file":
        extra = ["--jsonl", str(blocker / "r.jsonl")]
    else:
        extra = ["--jsonl", str(out / "r.jsonl")]
    assert _main(bag, out, *extra) == 2
    assert needle in capsys.readouterr().err
    assert fake_model == [] and not out.exists()


@pytest.mark.parametrize("argv,needle", [
    (["--slop", "inf"], "finite"), (["--slop", "0"], "in (0, 60]"), (["--camera-height", "-1"], "in (0, 10]"),
    (["--camera-height", "0"], "in (0, 10]"), (["--camera-height", "nan"], "finite"), (["--queue-size", "0"], "in [1, 100000]"),
])
def test_numeric_options_are_checked_at_parse_time(tmp_path, bag, capsys, argv, needle):
    with pytest.raises(SystemExit) as exc:
        _main(bag, tmp_path / "out", *argv)
    assert exc.value.code == 2 and needle in capsys.readouterr().err


def test_a_corrupt_checkpoint_is_a_clear_error_naming_the_file(tmp_path, bag, capsys):
    ckpt = tmp_path / "broken.pt"
    ckpt.write_bytes(b"PK\x03\x04 this is not a checkpoint")
    assert _main(bag, tmp_path / "out", "--checkpoint", str(ckpt)) == 2
    err = capsys.readouterr().err
    assert "cannot load the model" in err and str(ckpt) in err
    assert not (tmp_path / "out").exists()


def _bag_with_extras(path: Path, garbage_on_anchor: bool = False, bad_nanosec: bool = False) -> Path:
    """Three good pairs, plus a message that cannot be deserialised or a stamp with nanosec >= 1e9."""
    types = typestore_types(TS)
    layout = BagLayout()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_a = w.add_connection("/anchor/image/compressed", "sensor_msgs/msg/CompressedImage", typestore=TS)
        c_b = w.add_connection("/secondary/image/compressed", "sensor_msgs/msg/CompressedImage", typestore=TS)
        c_p = w.add_connection("/pose_guess", "geometry_msgs/msg/PoseStamped", typestore=TS)
        for i, p in enumerate(_pairs(3)):
            t = int((100 + i) * 1e9)
            for conn, msg in ((c_a, image_message(types, p.anchor_rgb, t, ANCHOR_FRAME, layout)),
                              (c_b, image_message(types, p.secondary_rgb, t, "pano_b", layout)),
                              (c_p, make_pose_stamped(types, t, ANCHOR_FRAME, p.guess))):
                if bad_nanosec and i == 1 and conn is c_p:
                    msg.header.stamp.sec, msg.header.stamp.nanosec = 99, 2_000_000_000  # = 101 s, not valid
                w.write(conn, t, TS.serialize_cdr(msg, msg.__msgtype__))
            if garbage_on_anchor and i == 0:
                w.write(c_a, t + 1000, b"\x00\x01\x00\x00" + b"\xff" * 7)
    return path


@pytest.mark.parametrize("kind", ["undecodable", "bad_stamp"])
def test_a_message_that_cannot_be_read_costs_only_itself(tmp_path, fake_model, capsys, kind):
    bag = _bag_with_extras(tmp_path / "in", garbage_on_anchor=kind == "undecodable", bad_nanosec=kind == "bad_stamp")
    rc = _main(bag, tmp_path / "out", "--jsonl", str(tmp_path / "r.jsonl"))
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert f"1 {kind} message(s) skipped" in captured.out
    lines = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    answered = [line for line in lines if "pose" in line]
    assert len(answered) == (3 if kind == "undecodable" else 2)
    out_stamps = {m.header.stamp.sec for m in _read(tmp_path / "out")["/psmnet/refined_pose"]}
    assert out_stamps <= {100, 101, 102}  # outputs carry valid input stamps only


def test_a_damaged_jpeg_inside_the_bag_is_refused_not_guessed(tmp_path, fake_model):
    bag = write_pair_bag(tmp_path / "in", _pairs(3), BagLayout())
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    starts = [i for i in range(len(data) - 2) if data[i:i + 3] == b"\xff\xd8\xff"]
    assert len(starts) == 6  # anchor and secondary of three pairs
    end = data.index(b"\xff\xd9", starts[2])
    for i in range((starts[2] + end) // 2, (starts[2] + end) // 2 + 40):  # the middle of pair 1's anchor
        data[i] ^= 0x5A
    mcap.write_bytes(bytes(data))
    assert _main(bag, tmp_path / "out", "--jsonl", str(tmp_path / "r.jsonl")) == 0
    lines = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert ["pose" in line for line in lines] == [True, False, True]
    assert lines[1]["error_kind"] in ("damaged", "corrupt_compressed")


def test_a_run_where_every_pair_fails_exits_nonzero(tmp_path, bag, monkeypatch):
    class Failing:
        def estimate(self, *a):
            raise RuntimeError("no")

    monkeypatch.setattr("psmnet_ros.estimator_factory.default_estimator_factory", lambda *a: Failing())
    assert _main(bag, tmp_path / "out") == 1


def test_a_bag_unreadable_past_a_point_keeps_the_pairs_before_it(tmp_path, bag, fake_model, monkeypatch, capsys):
    from rosbags.highlevel import AnyReader

    real = AnyReader.messages

    def breaks_after_six(self, *a, **k):
        for n, item in enumerate(real(self, *a, **k)):
            if n == 6:
                raise ValueError("chunk CRC mismatch")
            yield item

    monkeypatch.setattr(AnyReader, "messages", breaks_after_six)
    assert _main(bag, tmp_path / "out", "--jsonl", str(tmp_path / "r.jsonl")) == 1
    assert "cannot be read past message 6" in capsys.readouterr().err
    assert len((tmp_path / "r.jsonl").read_text().splitlines()) == 1  # 4 messages a pair (ground truth too)


def test_output_bag_folder_mode_follows_the_umask(tmp_path, bag, fake_model):
    old = os.umask(0o027)
    try:
        assert _main(bag, tmp_path / "out") == 0
    finally:
        os.umask(old)
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o750


def test_sigterm_leaves_no_partial_bag_and_a_stale_one_is_removed(tmp_path, bag):
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO / 'tests')!r})
        import psmnet_ros.estimator_factory as f
        from test_ros_replay import GuessPlusDelta
        class Slow(GuessPlusDelta):
            def estimate(self, *a):
                time.sleep(0.4)
                return super().estimate(*a)
        f.default_estimator_factory = lambda *a: Slow()
        from psmnet_ros import replay
        sys.exit(replay.main([{str(bag)!r}, "--out", {str(tmp_path / 'out')!r}, "--no-progress"]))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not list(tmp_path.glob(".out.*")):
        time.sleep(0.01)
    assert list(tmp_path.glob(".out.*")), "the replay never started writing"
    time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130, proc.stderr.read()
    assert "interrupted" in proc.stderr.read()
    assert not list(tmp_path.glob(".out*")) and not (tmp_path / "out").exists()
    # a run killed hard leaves its staging folder; the next run (replay_bag) removes it, and only it
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / ".out.abcd1234"
    (stale / "out").mkdir(parents=True)
    (stale / "out" / "x.mcap").write_bytes(b"partial")
    (stale / replay.STAGING_MARKER).write_text(dead)
    live = tmp_path / ".out.live5678"
    (live / "out").mkdir(parents=True)
    (live / replay.STAGING_MARKER).write_text(str(os.getpid()))  # a replay still writing
    kept = [tmp_path / ".out.backup" / "out", tmp_path / ".out.empty", tmp_path / ".out.notours"]
    for k in kept:
        k.mkdir(parents=True)
    (tmp_path / ".out.notours" / "other").write_text("not a partial bag")
    assert replay.remove_stale_staging(tmp_path / "out") == [stale]
    assert not stale.exists() and live.exists() and all(k.exists() for k in kept)
