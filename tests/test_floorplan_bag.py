"""psmnet-floorplan on a rosbag: a synthetic three-room tour written with rosbags' writer (panoramas + odometry),
keyframes by distance and turn, every output written; a panorama without odometry is skipped with a message.

The pair estimator is a test double that reads each panorama's index from its colour and answers with the true
relative pose and the anchor's true room, so what is tested is the reading, the keyframes and the wiring.
Also holds the synthetic tour shared with tests/test_floorplan_node.py.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from psmnet_core.estimate import PairEstimate
from psmnet_core.floorplan import cli
from psmnet_core.floorplan import metrics as fp_metrics
from psmnet_core.floorplan.graph import PairMeasurement
from psmnet_core.floorplan.incremental import KeyframeRule, KeyframeSelector
from psmnet_core.floorplan.tour import DriftModel, Tour, drift_poses
from psmnet_core.geometry import pose2d
from psmnet_core.geometry.polygons import ccw
from psmnet_core.image_decode import read_image_file

NS = 1_000_000_000
T0 = 1_700_000_000 * NS
STEP_NS = NS // 2  # a panorama every 0.5 s


def _rect(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


ROOMS: Dict[str, np.ndarray] = {"R0": _rect(0, 0, 4, 3), "R1": _rect(4, 0, 8, 3), "R2": _rect(4, 3, 8, 6)}
WAYPOINTS = np.array([[1.0, 1.5], [7.0, 1.5], [7.0, 4.5], [5.0, 4.5]])
DRIFT = DriftModel()  # the drift psmnet-floorplan and the node assume by default: 10 % of each step, 2 deg
RULE = KeyframeRule(1.5, 45.0)
H = 64  # rows of the test panoramas (the model's smallest input)


def tour_truth(step: float = 0.4) -> np.ndarray:
    """True poses (N, 3) every ``step`` metres along the waypoints, facing the way they go (plus 0.2 rad)."""
    out = []
    for a, b in zip(WAYPOINTS[:-1], WAYPOINTS[1:]):
        d = b - a
        length = float(np.hypot(*d))
        yaw = math.atan2(d[1], d[0]) + 0.2
        for s in np.arange(0.0, length - 1e-9, step):
            p = a + d * (s / length)
            out.append([p[0], p[1], pose2d.wrap_angle(yaw)])
    return np.array(out)


def odometry(true: np.ndarray, seed: int = 1) -> np.ndarray:
    return drift_poses(true, DRIFT, seed)


def room_of(xy: Sequence[float]) -> str:
    hits = [name for name, poly in ROOMS.items() if Polygon(poly).contains(Point(float(xy[0]), float(xy[1])))]
    assert len(hits) == 1, (xy, hits)
    return hits[0]


def pano_rgb(i: int, h: int = H) -> np.ndarray:
    """A panorama of one colour that codes its index (JPEG keeps a flat colour within a level or two)."""
    rgb = np.zeros((h, 2 * h, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 30 + 7 * (i % 30), 30 + 7 * (i // 30), 128
    return rgb


def pano_index(rgb: np.ndarray) -> int:
    r, g = (float(np.median(rgb[..., c])) for c in (0, 1))
    return int(round((r - 30) / 7)) + 30 * int(round((g - 30) / 7))


def expected_keyframes(odom: np.ndarray, rule: KeyframeRule = RULE, skip: Sequence[int] = ()) -> List[int]:
    sel = KeyframeSelector(rule)
    out = []
    for i, p in enumerate(odom):
        if i in skip:
            continue
        if sel.offer(p):
            sel.accept()
            out.append(i)
    return out


class TruthEstimator:
    """Test double: the true relative pose (sigma 1 cm / 0.6 deg) and the anchor's true room in its frame."""

    def __init__(self, true: np.ndarray) -> None:
        self.true = true
        self.calls: List[tuple] = []

    def estimate(self, anchor, secondary, guess, camera_height):
        ia, ib = pano_index(anchor), pano_index(secondary)
        self.calls.append((ia, ib, np.array(guess), camera_height))
        inv_a = pose2d.invert(self.true[ia])
        rel = pose2d.compose(inv_a, self.true[ib])
        layout = ccw(pose2d.apply(inv_a, ROOMS[room_of(self.true[ia, :2])]))
        return PairEstimate(pose=rel, covariance=np.diag([1e-4, 1e-4, 1e-4]), layout=layout,
                            topdown_prob=np.zeros((2, 2)), camera_height=camera_height)


def truth_measure(est: TruthEstimator):
    """A psmnet-floorplan ``measure`` reading the tour's keyframe images from disk."""
    def measure(tour: Tour, a: int, b: int, guess: np.ndarray) -> PairMeasurement:
        ra = read_image_file(tour.panos[a].image, what="panorama")
        rb = read_image_file(tour.panos[b].image, what="panorama")
        r = est.estimate(ra, rb, guess, tour.panos[a].camera_height)
        return PairMeasurement(a, b, r.pose, r.covariance, r.layout)
    return measure


def room_ious(polys: Sequence[np.ndarray], est_first: np.ndarray, true_first: np.ndarray) -> Dict[str, float]:
    """Per true room, the best IoU of a predicted room, after the first-pose alignment of metrics.py."""
    align = fp_metrics.first_pose_alignment(est_first[None], true_first[None])
    per = fp_metrics.per_room_iou(fp_metrics.align_polygons(polys, align), ROOMS)
    return {name: v["iou"] for name, v in per.items()}


# ------------------------------------------------------------------------------------------------ bags


def write_tour_bag(path: Path, odom: np.ndarray, compressed: bool = False, no_odom_for: Sequence[int] = (),
                   storage: str = "mcap", pose_stamped: bool = False) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from psmnet_ros.image_conversion import rgb_to_compressed_fields, rgb_to_image_fields
    from psmnet_ros.msg_types import typestore_types
    from psmnet_ros.pose_conversion import make_header, make_pose, make_pose_stamped

    ts = get_typestore(Stores.ROS2_JAZZY)
    types = typestore_types(ts)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    odom_type = "geometry_msgs/msg/PoseStamped" if pose_stamped else "nav_msgs/msg/Odometry"
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        c_img = writer.add_connection("/pano/image" + ("/compressed" if compressed else ""), image_type, typestore=ts)
        c_odom = writer.add_connection("/odom", odom_type, typestore=ts)
        Vec = types["geometry_msgs/msg/Vector3"]
        for i, pose in enumerate(odom):
            stamp = T0 + i * STEP_NS
            if i not in no_odom_for:
                if pose_stamped:
                    msg = make_pose_stamped(types, stamp, "odom", pose)
                else:
                    msg = types[odom_type](
                        header=make_header(types, stamp, "odom"), child_frame_id="pano",
                        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=make_pose(types, pose),
                                                                           covariance=np.zeros(36)),
                        twist=types["geometry_msgs/msg/TwistWithCovariance"](
                            twist=types["geometry_msgs/msg/Twist"](linear=Vec(x=0.0, y=0.0, z=0.0),
                                                                   angular=Vec(x=0.0, y=0.0, z=0.0)),
                            covariance=np.zeros(36)))
                writer.write(c_odom, stamp, ts.serialize_cdr(msg, odom_type))
            rgb = pano_rgb(i)
            fields = rgb_to_compressed_fields(rgb, "jpeg", 95) if compressed else rgb_to_image_fields(rgb)
            img = types[image_type](header=make_header(types, stamp, "pano"), **fields)
            writer.write(c_img, stamp + 1000, ts.serialize_cdr(img, image_type))
    return path


def _run_cli(bag: Path, out: Path, est: TruthEstimator, *extra: str) -> int:
    return cli.main([str(bag), "--out", str(out), "--keyframe-distance", str(RULE.distance_m),
                     "--keyframe-turn-deg", str(RULE.turn_deg), "--camera-height", "1.4", "--no-progress", *extra],
                    measure=truth_measure(est))


@pytest.mark.parametrize("compressed,storage", [(False, "mcap"), (True, "sqlite3")], ids=["raw-mcap", "jpeg-db3"])
def test_floorplan_cli_on_a_bag_writes_every_output(tmp_path, capsys, compressed, storage):
    pytest.importorskip("rosbags")
    true = tour_truth()
    odom = odometry(true)
    bag = write_tour_bag(tmp_path / "tour_bag", odom, compressed=compressed, storage=storage)
    est = TruthEstimator(true)
    out = tmp_path / "out"
    assert _run_cli(bag, out, est) == 0, capsys.readouterr().err
    for name in cli.OUTPUTS:
        assert (out / name).is_file(), name
    keys = expected_keyframes(odom)
    assert 6 <= len(keys) < len(true)  # the rule keeps some panoramas, not all
    lines = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    assert [int(rec["id"].split("_")[-1]) for rec in lines] == [T0 + i * STEP_NS for i in keys]
    for rec, i in zip(lines, keys):
        assert Path(rec["image"]).is_file() and Path(rec["image"]).parent == out / "keyframes"
        g = rec["pose_guess"]
        np.testing.assert_allclose([g["x"], g["y"], g["yaw"]], odom[i], atol=1e-9)  # the odometry at its stamp
    poses = np.array([[r["pose"]["x"], r["pose"]["y"], r["pose"]["yaw"]] for r in lines])
    odom_t, odom_r = pose2d.pose_error(odom[keys], true[keys])
    assert odom_t.max() > 0.15 and odom_r.max() > 2.0  # the odometry drifts ...
    # ... and the pose graph puts the keyframes back (to the variance floor of the pair factors, 5 cm / 1 deg,
    # against the odometry's own sigmas)
    trans, rot = pose2d.pose_error(poses, true[keys])
    assert trans.max() < 0.02 and rot.max() < 0.5
    assert {pano_index(read_image_file(Path(r["image"]))) for r in lines} == set(keys)
    assert all(c[3] == 1.4 for c in est.calls)
    geo = json.loads((out / "floorplan.geojson").read_text())
    polys = [np.array(f["geometry"]["coordinates"][0][:-1]) for f in geo["features"]]
    assert len(polys) == 3
    ious = room_ious(polys, poses[0], true[keys[0]])
    assert min(ious.values()) > 0.95, ious
    summary = json.loads((out / "summary.json").read_text())
    assert summary["panoramas"] == len(keys) and summary["skipped"] == []


def test_a_panorama_without_odometry_is_skipped_with_a_message(tmp_path, capsys):
    pytest.importorskip("rosbags")
    true = tour_truth()
    odom = odometry(true)
    keys = expected_keyframes(odom)
    missing = keys[2]  # a panorama that would have been a keyframe
    bag = write_tour_bag(tmp_path / "bag", odom, no_odom_for=[missing], pose_stamped=True)
    out = tmp_path / "out"
    assert _run_cli(bag, out, TruthEstimator(true)) == 0
    err = capsys.readouterr().err
    stamp = T0 + missing * STEP_NS
    assert f"/pano/image message {missing + 1} at {stamp} ns: no odometry on /odom within 0.1 s" in err
    lines = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    got = [int(rec["id"].split("_")[-1]) for rec in lines]
    want = [T0 + i * STEP_NS for i in expected_keyframes(odom, skip=[missing])]
    assert got == want and stamp not in got and len(got) >= len(keys) - 1
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["skipped"]) == 1 and "no odometry" in summary["skipped"][0]


def test_a_bag_without_an_odometry_topic_is_refused_clearly(tmp_path, capsys):
    pytest.importorskip("rosbags")
    from psmnet_ros.floorplan_bag import BagTourError, BagTourOptions, read_bag_tour

    true = tour_truth()[:4]
    bag = write_tour_bag(tmp_path / "bag", odometry(true), no_odom_for=range(4))
    with pytest.raises(BagTourError, match=r"no odometry topic \(nav_msgs/msg/Odometry or "
                                           r"geometry_msgs/msg/PoseStamped\).*--odom-topic"):
        read_bag_tour(bag, tmp_path / "kf", BagTourOptions())
    assert cli.main([str(bag), "--out", str(tmp_path / "out"), "--no-progress"],
                    measure=truth_measure(TruthEstimator(true))) == 2
    assert "--odom-topic" in capsys.readouterr().err
    with pytest.raises(BagTourError, match="image topic /nope not found"):
        read_bag_tour(bag, tmp_path / "kf", BagTourOptions(image_topic="/nope"))


def test_floorplan_cli_on_a_bag_with_the_tiny_model(tmp_path, tiny_ckpt):
    """The real estimator reads the keyframe panoramas written from the bag (a random tiny model: the wiring only)."""
    pytest.importorskip("rosbags")
    odom = odometry(tour_truth())[:10]
    folder = write_tour_bag(tmp_path / "bag", odom, compressed=True)
    bag = folder / "bag.mcap"  # the single .mcap file, without its folder's metadata.yaml
    assert bag.is_file()
    out = tmp_path / "out"
    assert cli.main([str(bag), "--out", str(out), "--checkpoint", str(tiny_ckpt), "--num-threads", "1",
                     "--no-progress", "--keyframe-distance", "1.5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    n = len(expected_keyframes(odom, KeyframeRule(1.5, 30.0)))
    assert summary["panoramas"] == n >= 3
    assert summary["pairs"]["selected"] == summary["pairs"]["estimated"] == n * (n - 1) // 2
    assert len(list((out / "keyframes").glob("keyframe_*.jpg"))) == n  # the messages' own JPEG bytes
