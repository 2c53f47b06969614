"""Synthetic exports: the ZInD-format tour reads back through the ZInD formulas; JSONL files match CONVENTIONS 7."""
from __future__ import annotations

import hashlib
import json
import math

import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

from psmnet_core.geometry import pose2d, zind_frames
from psmnet_core.synth import make_pair
from psmnet_core.synth.cli import main
from psmnet_core.synth.export import pose_guess


def test_zind_export_reads_back_through_zind_formulas(tmp_path):
    assert main(["--out", str(tmp_path), "--pairs", "4", "--seed", "40", "--width", "64", "--format", "zind"]) == 0
    data = json.loads((tmp_path / "zind_data.json").read_text())
    smpc = data["scale_meters_per_coordinate"]["floor_01"]
    truth = [json.loads(l) for l in (tmp_path / "synth_pairs.jsonl").read_text().splitlines()]
    assert len(truth) == 4
    for rec in truth:
        pair = make_pair(rec["seed"], 64)
        room = data["merger"]["floor_01"][rec["complete_room"]][rec["partial_room"]]
        pa, pb = room[rec["anchor_pano"]], room[rec["secondary_pano"]]
        ta, tb = pa["floor_plan_transformation"], pb["floor_plan_transformation"]
        mpu = zind_frames.metres_per_unit(ta, smpc)
        assert abs(mpu - pair.camera_height) < 1e-9
        rel = zind_frames.zind_relative_pose(ta, tb)
        rel_m = np.array([rel[0] * mpu, rel[1] * mpu, rel[2]])
        assert np.allclose(rel_m[:2], pair.pose[:2], atol=1e-6)
        assert abs(pose2d.wrap_angle(rel_m[2] - pair.pose[2])) < 1e-6
        assert pa["camera_height"] == 1.0 and abs(pa["ceiling_height"] * mpu - pair.ceiling_height) < 1e-9
        vis_a = zind_frames.zind_local_to_pano(np.asarray(pa["layout_visible"]["vertices"])) * mpu
        assert np.allclose(vis_a, pair.layout_anchor, atol=1e-9)
        # B's visible layout, mapped into A through the ZInD transforms, rebuilds the joint layout
        vis_b = zind_frames.zind_local_to_pano(np.asarray(pb["layout_visible"]["vertices"]))
        vis_b_in_a = pose2d.apply(rel, vis_b) * mpu
        joint = Polygon(vis_a).union(Polygon(vis_b_in_a))
        assert abs(joint.area - Polygon(pair.joint_layout).area) < 1e-4
        # complete layouts agree across the two panoramas (as on the real sample tour)
        comp_a = Polygon(zind_frames.zind_local_to_pano(np.asarray(pa["layout_complete"]["vertices"])))
        comp_b = Polygon(pose2d.apply(rel, zind_frames.zind_local_to_pano(np.asarray(pb["layout_complete"]["vertices"]))))
        assert comp_a.symmetric_difference(comp_b).area < 1e-6 * comp_a.area
        for p in (pa, pb):
            raw = (tmp_path / p["image_path"]).read_bytes()
            assert hashlib.md5(raw).hexdigest() == p["checksum"]
            assert cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR).shape == (32, 64, 3)


def test_jsonl_export_matches_conventions(tmp_path):
    assert main(["--out", str(tmp_path), "--pairs", "3", "--seed", "7", "--width", "64",
                 "--pose-noise-m", "0.5", "--pose-noise-deg", "20"]) == 0
    lines = [json.loads(l) for l in (tmp_path / "pairs.jsonl").read_text().splitlines()]
    truth = {r["id"]: r for r in map(json.loads, (tmp_path / "ground_truth.jsonl").read_text().splitlines())}
    assert len(lines) == 3 and len(truth) == 3
    for ln in lines:
        assert set(ln) == {"id", "anchor_image", "secondary_image", "pose_guess", "camera_height"}
        for key in ("anchor_image", "secondary_image"):
            img = cv2.imread(str(tmp_path / ln[key]))
            assert img is not None and img.shape == (32, 64, 3)
        gt = truth[ln["id"]]
        pair = make_pair(gt["seed"], 64)
        assert np.allclose([gt["pose"][k] for k in ("x", "y", "yaw")], pair.pose)
        assert np.allclose(gt["joint_layout"], pair.joint_layout)
        assert abs(ln["camera_height"] - pair.camera_height) < 1e-12
        g = ln["pose_guess"]
        dt = math.hypot(g["x"] - pair.pose[0], g["y"] - pair.pose[1])
        dr = abs(pose2d.wrap_angle(g["yaw"] - pair.pose[2]))
        assert dt <= 0.5 + 1e-9 and dr <= math.radians(20) + 1e-9


def test_pose_guess_noise_is_uniform_in_magnitude():
    pose = np.array([1.0, 2.0, 0.3])
    g = np.stack([pose_guess(s, pose, 1.0, 40.0) for s in range(3000)])
    trans = np.linalg.norm(g[:, :2] - pose[:2], axis=1)
    rot = np.degrees(pose2d.wrap_angle(g[:, 2] - pose[2]))
    assert trans.max() <= 1.0 and abs(trans.mean() - 0.5) < 0.03
    assert np.abs(rot).max() <= 40.0 and abs(np.abs(rot).mean() - 20.0) < 1.0
    assert 0.45 < np.mean(rot > 0) < 0.55
    assert abs(np.mean(np.arctan2(*(g[:, 1::-1] - pose[1::-1]).T))) < 0.15  # no preferred direction


# Produced by pose_guess as it was before its noise moved to datasets.augment (its own rng stream then);
# published synthetic sets carry these guesses, so any change to the stream or the formula shows here.
_PUBLISHED_GUESSES = {
    0: [0.6777291646276201, 0.18810049973755594, 3.124361951312057],
    1: [1.2408033499010709, -0.5106465122925127, 2.581683633396929],
    7: [0.5203725377769458, 0.14678759824908938, 2.7380540869167396],
    123456: [0.27247674893739715, -0.4842055128294443, 2.587016481089199],
    2**31 - 1: [2.1533055528317764, -0.8266947737475399, 2.295331476307161],
}


def test_pose_guess_stream_is_pinned():
    pose = np.array([1.25, -0.5, 2.9])
    for seed, want in _PUBLISHED_GUESSES.items():
        assert pose_guess(seed, pose).tolist() == want, seed  # bit for bit: floats' repr round-trips
    assert pose_guess(42, pose, 0.25, 5.0).tolist() == [1.3013306740918837, -0.4808712241279444, 2.8249761780364095]


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # argparse checks the range
        main(["--out", str(tmp_path), "--pairs", "0"])
    assert exc.value.code == 2 and "--pairs" in capsys.readouterr().err
    assert main(["--out", str(tmp_path), "--pairs", "1", "--width", "63"]) == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("no_such_field: 1\n")
    assert main(["--out", str(tmp_path), "--pairs", "1", "--config", str(bad)]) == 2
    assert "no_such_field" in capsys.readouterr().err


def test_cli_skips_a_failing_seed_and_goes_on(tmp_path, monkeypatch, capsys):
    import psmnet_core.synth.cli as cli

    real = cli.make_pair

    def flaky(seed, width, cfg):
        if seed == 101:
            raise RuntimeError("no room with space for two cameras")
        return real(seed, width, cfg)

    monkeypatch.setattr(cli, "make_pair", flaky)
    assert cli.main(["--out", str(tmp_path), "--pairs", "3", "--seed", "100", "--width", "32"]) == 0
    lines = [json.loads(l) for l in (tmp_path / "pairs.jsonl").read_text().splitlines()]
    assert [l["id"] for l in lines] == ["synth_00000100", "synth_00000102"]
    out = capsys.readouterr()
    assert "seed 101 failed" in out.out + out.err and "1 failed" in out.out


def _items(layout: dict, mpu: float) -> list:
    """A ZInD layout's wall items back in the pano frame, metres: (key, ends (2, 2), z0, z1) above the floor."""
    out = []
    for key in ("doors", "windows", "openings"):
        t = layout[key]
        assert len(t) % 3 == 0
        for i in range(0, len(t), 3):
            ends = zind_frames.zind_local_to_pano(np.asarray(t[i:i + 2])) * mpu
            out.append((key, ends, (t[i + 2][0] + 1.0) * mpu, (t[i + 2][1] + 1.0) * mpu))
    return out


def test_zind_export_lists_doors_windows_and_openings(tmp_path):
    from shapely.geometry import LineString, Point

    from psmnet_core.synth import SynthConfig
    from psmnet_core.synth.export import ZindWriter
    from psmnet_core.synth.scene import DOOR, DOORWAY, OPENING, WINDOW, sample_pair_geometry

    cfg = SynthConfig(opening_prob=1.0)
    seeds = [40, 41, 42, 43, 44, 45]
    writer = ZindWriter(str(tmp_path))
    pairs = [make_pair(s, 32, cfg) for s in seeds]
    for p in pairs:
        writer.add(p)
    writer.close()
    data = json.loads((tmp_path / "zind_data.json").read_text())
    truth = [json.loads(l) for l in (tmp_path / "synth_pairs.jsonl").read_text().splitlines()]
    seen = {"doors": 0, "windows": 0, "openings": 0}
    for seed, pair, rec in zip(seeds, pairs, truth):
        scene = sample_pair_geometry(seed, cfg).scene
        kinds = scene.decor[:, 5].astype(int)
        on_boundary = scene.decor[:, 0] < scene.n_boundary
        want = {"doors": int(np.sum(on_boundary & np.isin(kinds, (DOOR, DOORWAY)))),
                "windows": int(np.sum(on_boundary & (kinds == WINDOW))),
                "openings": int(np.sum(on_boundary & (kinds == OPENING)))}
        room = data["merger"]["floor_01"][rec["complete_room"]][rec["partial_room"]]
        pa, pb = room[rec["anchor_pano"]], room[rec["secondary_pano"]]
        mpu = pair.camera_height
        rel = zind_frames.zind_relative_pose(pa["floor_plan_transformation"], pb["floor_plan_transformation"])
        rel_m = np.array([rel[0] * mpu, rel[1] * mpu, rel[2]])
        comp_a = _items(pa["layout_complete"], mpu)
        # every item of the room is on its complete layout, once, with its true ends and heights
        assert {k: sum(1 for it in comp_a if it[0] == k) for k in want} == want
        assert len(comp_a) == len(pair.wall_items)
        for (key, ends, z0, z1), (tkey, tends, tz0, tz1) in zip(comp_a, sorted(pair.wall_items, key=lambda t: list(want).index(t[0]))):
            assert key == tkey and np.allclose(ends, tends, atol=1e-9) and abs(z0 - tz0) < 1e-9 and abs(z1 - tz1) < 1e-9
        room_poly = Polygon(pair.footprint)
        for key, ends, z0, z1 in comp_a:
            seen[key] += 1
            assert z1 > z0 >= 0.0
            if key == "doors":
                assert z0 == 0.0  # doors and doorways reach the floor
            # ZInD's order (its windows on the sample tour): the room lies left of right -> left
            d = (ends[0] - ends[1]) / np.linalg.norm(ends[0] - ends[1])
            inward = np.array([-d[1], d[0]])
            mid = ends.mean(0)
            assert room_poly.contains(Point(mid + 0.05 * inward)) and not room_poly.contains(Point(mid - 0.05 * inward))
        # B lists the same items in its own frame
        comp_b = _items(pb["layout_complete"], mpu)
        assert len(comp_b) == len(comp_a)
        for (_, ea, *_), (_, eb, *_) in zip(comp_a, comp_b):
            assert np.allclose(pose2d.apply(rel_m, eb), ea, atol=1e-6)
        # the visible layouts list the parts of the items on their own boundary: each part lies on the
        # boundary, inside one of the room's items of the same kind and height, in the same left-right
        # order; every point of an item that is on the boundary is in a listed part
        for p, layout_m in ((pa, pair.layout_anchor), (pb, pair.layout_secondary)):
            vis = _items(p["layout_visible"], mpu)
            comp = _items(p["layout_complete"], mpu)
            edge = Polygon(layout_m).exterior
            for key, ends, z0, z1 in vis:
                assert all(edge.distance(Point(q)) < 1e-6 for q in (ends[0], ends.mean(0), ends[1]))
                d = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
                assert any(k == key and abs(z0 - c0) < 1e-9 and abs(z1 - c1) < 1e-9
                           and LineString(ce).distance(Point(ends[0])) < 1e-6 and LineString(ce).distance(Point(ends[1])) < 1e-6
                           and d @ (ce[1] - ce[0]) / np.linalg.norm(ce[1] - ce[0]) > 1 - 1e-9
                           for k, ce, c0, c1 in comp), (key, ends)
                seen["visible " + key] = seen.get("visible " + key, 0) + 1
            for key, ce, *_ in comp:
                for f in np.linspace(0.02, 0.98, 25):
                    q = ce[0] + f * (ce[1] - ce[0])
                    if edge.distance(Point(q)) < 1e-7:
                        assert any(k == key and LineString(ends).distance(Point(q)) < 1e-6 for k, ends, *_ in vis), (key, q)
                    else:
                        assert not any(LineString(ends).distance(Point(q)) < 1e-9 for k, ends, *_ in vis if k == key)
    assert min(seen.values()) > 0 and len(seen) == 6, seen
