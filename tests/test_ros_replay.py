"""psmnet-replay on sqlite3 and mcap bags: one output of each kind per pair, read back with rosbags."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from psmnet_core.estimate import PairEstimate
from psmnet_ros import replay
from psmnet_ros.example_bag import (ANCHOR_FRAME, BagLayout, BagPair, convert_bag, image_message,
                                    write_pair_bag)
from psmnet_ros.msg_types import typestore_types
from psmnet_ros.pose_conversion import covariance_3x3, make_pose_stamped, polygon_msg_to_array
from psmnet_ros.sync import stamp_to_ns

TS = get_typestore(Stores.ROS2_JAZZY)
REPO = Path(__file__).resolve().parents[1]
EXAMPLE_BAG = REPO / "msg_examples" / "example_bag"
SQUARE = np.array([[1.5, 1.0], [-1.0, 1.0], [-1.0, -2.0], [1.5, -2.0]])


class GuessPlusDelta:
    """Test double: refined = guess + (0.1, 0, 0), layout = a fixed rectangle."""

    def __init__(self):
        self.calls = []

    def estimate(self, anchor, secondary, guess, camera_height):
        self.calls.append((anchor.shape, np.array(guess), camera_height))
        return PairEstimate(pose=np.asarray(guess) + [0.1, 0.0, 0.0], covariance=np.eye(3) * 0.04,
                            layout=SQUARE.copy(), topdown_prob=np.zeros((2, 2)), timing_ms={"total": 1.0})


def _pano(seed, h=32):
    small = np.random.default_rng(seed).integers(0, 256, (4, 8, 3), dtype=np.uint8)
    return cv2.resize(small, (2 * h, h), interpolation=cv2.INTER_LINEAR)


def _pairs(n=3):
    return [BagPair(_pano(i), _pano(100 + i), np.array([1.0 + i, 0.2, 0.1 * i]), camera_height=1.5,
                    truth={"pose_true": {"x": 1.0 + i, "y": 0.0, "yaw": 0.0}, "joint_layout": SQUARE.tolist(),
                           "ceiling_height": 2.5}) for i in range(n)]


def _read(bag: Path):
    out = {}
    with AnyReader([bag], default_typestore=TS) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return out


def _check_output_bag(out_bag: Path, n_pairs: int, in_topics, guesses, camera_height=1.5):
    msgs = _read(out_bag)
    for topic in in_topics:  # passed through
        assert len(msgs[topic]) == n_pairs, topic
    stamps = [stamp_to_ns(m.header.stamp) for m in msgs["/anchor/image/compressed"]]
    for topic in ("/psmnet/refined_pose", "/psmnet/layout", "/psmnet/layout_marker"):
        assert len(msgs[topic]) == n_pairs, topic
        assert [stamp_to_ns(m.header.stamp) for m in msgs[topic]] == stamps
        assert all(m.header.frame_id == ANCHOR_FRAME for m in msgs[topic])
    for m, guess in zip(msgs["/psmnet/refined_pose"], guesses):
        assert m.pose.pose.position.x == pytest.approx(guess[0] + 0.1)
        np.testing.assert_allclose(covariance_3x3(m.pose.covariance), np.eye(3) * 0.04)
    for m in msgs["/psmnet/layout"]:
        np.testing.assert_allclose(polygon_msg_to_array(m), SQUARE, atol=1e-6)
        assert m.polygon.points[0].z == pytest.approx(-camera_height)
    return msgs


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_writes_one_output_of_each_kind_per_pair(tmp_path, storage):
    pairs = _pairs(3)
    bag = write_pair_bag(tmp_path / "in", pairs, BagLayout(storage=storage))
    if storage == "sqlite3":
        assert list(bag.glob("*.db3"))
    est = GuessPlusDelta()
    res = replay.replay_bag(bag, tmp_path / "out", est, replay.ReplayOptions(jsonl=tmp_path / "r.jsonl",
                                                                             progress=False))
    assert len(res.pairs) == 3 and all(r.estimate is not None for r in res.pairs)
    assert res.camera_height == 1.5  # from the ground-truth sidecar
    assert all(h == 1.5 and shape == (32, 64, 3) for shape, _, h in est.calls)
    _check_output_bag(tmp_path / "out", 3, ["/anchor/image/compressed", "/secondary/image/compressed",
                                            "/pose_guess", "/ground_truth/layout"], [p.guess for p in pairs])
    lines = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert [line["id"] for line in lines] == [r.pair_id for r in res.pairs]
    assert lines[0]["pose"]["x"] == pytest.approx(1.1) and len(lines[0]["pose_covariance"]) == 3
    assert lines[2]["layout"] == SQUARE.tolist() and "timing_ms" in lines[0]


def test_replay_cli_with_sqlite_copy_of_a_bag_and_bad_items(tmp_path, monkeypatch):
    types = typestore_types(TS)
    pairs = _pairs(4)
    layout = BagLayout()
    # pair 1 has a corrupt JPEG anchor, pair 2 a NaN guess: both skipped with a reason, the rest processed
    bad_anchor = image_message(types, pairs[1].anchor_rgb, int((layout.start_s + 1) * 1e9), ANCHOR_FRAME, layout)
    bad_anchor.data = np.frombuffer(b"\xff\xd8\xff garbage", np.uint8)
    pairs[1].anchor_msg = bad_anchor
    pairs[2].pose_msg = make_pose_stamped(types, int((layout.start_s + 2) * 1e9) + 2_000_000, ANCHOR_FRAME,
                                          (float("nan"), 0.0, 0.0))
    mcap = write_pair_bag(tmp_path / "in_mcap", pairs, layout)
    db3 = convert_bag(mcap, tmp_path / "in_db3", "sqlite3")
    assert list(db3.glob("*.db3")) and (db3 / "ground_truth.json").is_file()
    monkeypatch.setattr("psmnet_ros.estimator_factory.default_estimator_factory",
                        lambda checkpoint, device, options: GuessPlusDelta())
    rc = replay.main([str(db3), "--out", str(tmp_path / "out"), "--jsonl", str(tmp_path / "r.jsonl"),
                      "--no-progress"])
    assert rc == 0
    msgs = _read(tmp_path / "out")
    assert len(msgs["/psmnet/layout"]) == len(msgs["/psmnet/refined_pose"]) == 2
    lines = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert len(lines) == 4
    assert lines[1]["error_kind"] == "corrupt_compressed" and "could not be decoded" in lines[1]["error"]
    assert lines[2]["error_kind"] == "nan_pose"
    assert "pose" in lines[0] and "pose" in lines[3]


def test_replay_names_missing_topics_and_empty_bags(tmp_path, capsys):
    bag = write_pair_bag(tmp_path / "in", _pairs(1), BagLayout(compressed=False))
    with pytest.raises(replay.ReplayError) as err:
        replay.replay_bag(bag, tmp_path / "o1", GuessPlusDelta(),
                          replay.ReplayOptions(anchor_topic="/camera/front", progress=False))
    text = str(err.value)
    assert "/camera/front" in text and "/anchor/image [sensor_msgs/msg/Image" in text and "/pose_guess" in text
    assert not (tmp_path / "o1").exists()
    # raw images are found by default
    res = replay.replay_bag(bag, tmp_path / "o2", GuessPlusDelta(), replay.ReplayOptions(progress=False))
    assert res.topics["anchor"] == "/anchor/image" and len(res.pairs) == 1
    empty = write_pair_bag(tmp_path / "empty", [], BagLayout())
    rc = replay.main([str(empty), "--out", str(tmp_path / "o3"), "--no-progress"])
    assert rc == 2 and "empty" in capsys.readouterr().err
    with pytest.raises(replay.ReplayError, match="already exists"):
        replay.replay_bag(bag, tmp_path / "o2", GuessPlusDelta(), replay.ReplayOptions(progress=False))


def test_replay_pictures(tmp_path):
    pytest.importorskip("psmnet_core.viz", reason="psmnet_core.viz (pictures) not available yet")
    bag = write_pair_bag(tmp_path / "in", _pairs(2), BagLayout())
    res = replay.replay_bag(bag, tmp_path / "out", GuessPlusDelta(),
                            replay.ReplayOptions(pictures=tmp_path / "pics", progress=False))
    files = sorted((tmp_path / "pics").glob("*.png"))
    assert [f.name for f in files] == [f"{r.pair_id}.png" for r in res.pairs]
    img = cv2.imread(str(files[0]))
    assert img is not None and img.shape[0] == 64 and img.shape[1] > 64


@pytest.mark.skipif(not EXAMPLE_BAG.is_dir(), reason="msg_examples/example_bag not built yet "
                                                     "(python msg_examples/make_example_bag.py)")
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_the_example_bag(tmp_path, storage):
    bag = EXAMPLE_BAG if storage == "mcap" else convert_bag(EXAMPLE_BAG, tmp_path / "example_db3", "sqlite3")
    truth = json.loads((EXAMPLE_BAG / "ground_truth.json").read_text())
    res = replay.replay_bag(bag, tmp_path / "out", GuessPlusDelta(), replay.ReplayOptions(progress=False))
    n = len(truth["pairs"])
    assert n >= 4 and len(res.pairs) == n and all(r.estimate is not None for r in res.pairs)
    assert [r.stamp_ns for r in res.pairs] == [p["stamp_ns"] for p in truth["pairs"]]
    _check_output_bag(tmp_path / "out", n, ["/anchor/image/compressed", "/secondary/image/compressed", "/pose_guess"],
                      [[p["pose_guess"][k] for k in ("x", "y", "yaw")] for p in truth["pairs"]],
                      camera_height=truth["camera_height"])


@pytest.mark.skipif(not EXAMPLE_BAG.is_dir(), reason="example bag not built")
def test_demo_replay_summary_against_the_ground_truth(tmp_path, monkeypatch, capsys):
    """The demo's table and summary: a double that returns the truth for some pairs scores IoU 1 and no error."""
    from psmnet_ros import demo_replay

    truth = json.loads((EXAMPLE_BAG / "ground_truth.json").read_text())
    by_guess = {round(p["pose_guess"]["x"], 6): p for p in truth["pairs"]}

    class Oracle:
        """Returns the true pose and layout for even pairs, the guess and a shifted layout for odd ones."""

        def estimate(self, anchor, secondary, guess, camera_height):
            p = by_guess[round(float(guess[0]), 6)]
            layout = np.asarray(p["joint_layout"])
            pose = [p["pose_true"][k] for k in ("x", "y", "yaw")]
            if p["index"] % 2:
                pose, layout = np.asarray(guess), layout + [100.0, 0.0]
            return PairEstimate(pose=np.asarray(pose), covariance=np.eye(3), layout=layout,
                                topdown_prob=np.zeros((2, 2)))

    monkeypatch.setattr("psmnet_ros.estimator_factory.default_estimator_factory", lambda *a: Oracle())
    out = tmp_path / "demo"
    assert demo_replay.main(["--out", str(out), "--no-pictures"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["pairs"]
    assert len(rows) == len(truth["pairs"])
    for row, p in zip(rows, truth["pairs"]):
        if p["index"] % 2:
            assert row["iou"] == 0.0 and row["refined_error"] == row["guess_error"]
        else:
            assert row["iou"] == pytest.approx(1.0, abs=1e-6) and row["refined_error"]["m"] < 1e-9
            assert row["layout_area_m2"] == pytest.approx(row["true_area_m2"])
    assert summary["aggregate"]["refined_closer"] == sum(1 for p in truth["pairs"] if p["index"] % 2 == 0)
    text = capsys.readouterr().out
    assert "mean IoU" in text and rows[0]["id"] in text
    # a second run replaces the demo's own output bag
    assert demo_replay.main(["--out", str(out), "--no-pictures"]) == 0


def test_only_the_node_imports_rclpy():
    """psmnet_core and the bag tools work without ROS: importing them must not pull in rclpy."""
    import subprocess
    import sys

    code = ("import sys, importlib, pkgutil, psmnet_core\n"
            "mods = ['psmnet_core.' + m.name for m in pkgutil.walk_packages(psmnet_core.__path__) ]\n"
            "mods += ['psmnet_ros.replay', 'psmnet_ros.demo_replay', 'psmnet_ros.example_bag', 'psmnet_ros.sync',\n"
            "         'psmnet_ros.image_conversion', 'psmnet_ros.pose_conversion', 'psmnet_ros.pictures',\n"
            "         'psmnet_ros.estimator_worker', 'psmnet_ros.diagnostics', 'psmnet_ros.pair_processing']\n"
            "failed = []\n"
            "for m in mods:\n"
            "    try:\n"
            "        importlib.import_module(m)\n"
            "    except Exception as exc:\n"
            "        failed.append((m, repr(exc)))\n"
            "print([m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rcl_interfaces')])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_replay_estimator_options_from_the_command_line():
    parse = replay.build_parser().parse_args
    assert replay.estimator_options(parse(["bag", "--out", "o"])) == {}
    assert replay.estimator_options(parse(["bag", "--out", "o", "--no-two-way", "--pose-refinement", "sp2"])) == {
        "pose_refinement": "sp2", "two_way": False}
