"""ZInD tours and Zillow pair files: the real sample tour and ZInD-format synthetic tours."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from psmnet_core.synth import cli as synth_cli
from psmnet_core.layout import metrics
from psmnet_core.datasets import build_dataset, detect_kind
from psmnet_core.datasets.common import equirect_floor_mask
from psmnet_core.datasets.pair_files import PairFileDataset, parse_pair_name, write_pair_files_for_tour
from psmnet_core.datasets.synthetic import SyntheticSetDataset
from psmnet_core.datasets.zind import ZindPairDataset, index_tours, load_pano_image, pair_geometry, tour_dirs
from psmnet_core.geometry import equirect, pose2d, zind_frames
from psmnet_core.geometry.topdown import TopDownGrid

GRID = TopDownGrid(64, 160.0)


@pytest.fixture(scope="module")
def zind_index(zind_sample_dir):
    return index_tours(tour_dirs(zind_sample_dir))


def test_sample_tour_pairs_and_skipped_panoramas(zind_index):
    # 83 pairs share a complete room; the 5 panoramas without layout_visible are each alone in their room
    assert len(zind_index.skipped_panos) == 5
    assert all("no layout_visible" in s for s in zind_index.skipped_panos)
    assert len(zind_index.pairs) + zind_index.skipped_pairs == 83
    assert zind_index.skipped_pairs == 0 and len(zind_index.pairs) == 83
    assert all(p.a.complete_room == p.b.complete_room for p in zind_index.pairs)


def test_sample_tour_ground_truth_geometry(zind_index):
    w, h = 256, 128
    for pair in zind_index.pairs:
        g = pair_geometry(pair)
        np.testing.assert_allclose(g["pose"], zind_frames.zind_relative_pose(pair.a.transform, pair.b.transform))
        # every vertex of A's visible layout is a floor point: it projects below the horizon
        _, row = equirect.floor_to_pixel(g["layout_anchor"], w, h)
        assert (row > h / 2).all()
        # the joint layout is the outline of the union of the two visible layouts (holes filled)
        union = metrics.to_shape(g["layout_anchor"]).union(metrics.to_shape(g["layout_secondary_in_anchor"]))
        joint = metrics.to_shape(g["joint_layout"])
        assert union.difference(joint).area < 1e-6
        outline = sum(Polygon(p.exterior).area for p in getattr(union, "geoms", [union]))
        assert joint.area == pytest.approx(outline, rel=1e-6) or union.geom_type == "MultiPolygon"
        assert 0.0 < metrics.spatial_overlap(g["layout_anchor"], g["layout_secondary_in_anchor"]) <= 1.0
        assert 1.2 < g["camera_height"] < 1.7 and g["ceiling_height"] > 1.0
    m = equirect_floor_mask(pair_geometry(zind_index.pairs[0])["layout_anchor"], h)
    assert m[-3:].all() and not m[: h // 2].any()


def _edge_strength(gray: np.ndarray, rows: np.ndarray, offset: int) -> float:
    gy = np.abs(cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3))
    r = np.clip(rows + offset, 0, gray.shape[0] - 1)
    return float(np.median(gy[r, np.arange(gray.shape[1])]))


def test_layouts_follow_the_floor_boundary_on_the_real_panoramas(zind_index):
    """The floor mask's top edge from layout_visible sits on an image edge (the wall-floor boundary)."""
    h = 256
    wins = 0
    pairs = zind_index.pairs[::9]
    for pair in pairs:
        img = load_pano_image(pair.a, h)
        gray = cv2.GaussianBlur(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32), (3, 3), 0)
        mask = equirect_floor_mask(pair_geometry(pair)["layout_anchor"], h)
        rows = np.argmax(mask, axis=0)  # first floor row of every column
        on = _edge_strength(gray, rows, 0)
        off = max(_edge_strength(gray, rows, d) for d in (-12, 12))
        wins += on > 1.5 * off
    assert wins >= len(pairs) - 1, f"boundary edges found on {wins} of {len(pairs)} panoramas"


def test_sample_tour_dataset_items(zind_sample_dir):
    ds = ZindPairDataset(zind_sample_dir, 64, GRID)
    assert len(ds) == 83 and detect_kind(zind_sample_dir) == "zind"
    it = ds[0]
    assert it["anchor"].shape == (3, 64, 128) and it["topdown_mask"].sum() > 50
    assert math.isfinite(it["covisibility"]) and 0.0 <= it["covisibility"] <= 1.0


def _synth(tmp_path, fmt: str, pairs: int = 3):
    out = tmp_path / fmt
    assert synth_cli.main(["--out", str(out), "--pairs", str(pairs), "--seed", "2000000", "--width", "128",
                           "--format", fmt]) == 0
    return out


@pytest.fixture(scope="module")
def synth_zind(tmp_path_factory):
    return _synth(tmp_path_factory.mktemp("synth"), "zind")


def test_synthetic_zind_tour_pairs_and_poses_equal_the_generators(synth_zind):
    ds = ZindPairDataset(synth_zind, 64, GRID)
    truth = [json.loads(line) for line in (synth_zind / "synth_pairs.jsonl").read_text().splitlines()]
    assert len(ds) == len(truth) == 3
    for i, t in enumerate(truth):
        rec = ds.record(i)
        h = t["camera_height"]
        assert rec.camera_height == pytest.approx(h)
        np.testing.assert_allclose(rec.pose * [h, h, 1], [t["pose"]["x"], t["pose"]["y"], t["pose"]["yaw"]], atol=1e-9)
        assert metrics.iou_2d(rec.joint_layout * h, np.asarray(t["joint_layout"])) > 0.999999
        assert rec.overlap == pytest.approx(t["overlap"]) and rec.covisibility == pytest.approx(t["covisibility"])


def test_synthetic_jsonl_set_reads_back_the_ground_truth(tmp_path, synth_zind):
    jsonl = _synth(tmp_path, "jsonl")
    a = SyntheticSetDataset(jsonl, 64, GRID)
    z = ZindPairDataset(synth_zind, 64, GRID)
    assert detect_kind(jsonl) == "synthetic_set"
    for i in range(3):
        ra, rz = a.record(i), z.record(i)
        np.testing.assert_allclose(ra.pose, rz.pose, atol=1e-9)
        assert metrics.iou_2d(ra.layout_secondary, rz.layout_secondary) > 0.999999
        assert ra.ceiling_height == pytest.approx(rz.ceiling_height)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "ground_truth.jsonl").write_text('{"id": "x", "camera_height": 1.5}\n')
    with pytest.raises(ValueError, match="pose"):
        SyntheticSetDataset(bad, 64, GRID).record(0)


def test_pair_files_round_trip_through_the_sample_tour(tmp_path, zind_sample_dir):
    files = write_pair_files_for_tour(zind_sample_dir, tmp_path / "pairs")
    assert len(files) == 83
    home, s1, s2 = parse_pair_name(files[0].name)
    assert home == "0000" and s1.startswith("floor_01_partial_room_")
    ds = PairFileDataset(tmp_path / "pairs", zind_sample_dir, 64, GRID)  # the root is the tour itself
    z = ZindPairDataset(zind_sample_dir, 64, GRID)
    zrecs = {r.id.split("_", 3)[-1]: r for r in (z.record(i) for i in range(0, 83, 10))}
    checked = 0
    for i in range(len(ds)):
        rec = ds.record(i) if any(k in ds.files[i].name for k in zrecs) else None
        if rec is None:
            continue
        key = next(k for k in zrecs if k in ds.files[i].name)
        ref = zrecs[key]
        np.testing.assert_allclose(rec.pose, ref.pose, atol=1e-9)
        assert metrics.iou_2d(rec.joint_layout, ref.joint_layout) > 0.999999
        assert metrics.iou_2d(rec.layout_anchor, ref.layout_anchor) > 0.999999  # from the tour's zind_data.json
        checked += 1
    assert checked >= 5


def test_pair_files_without_the_tour_json_use_the_joint_layout(tmp_path, synth_zind):
    import shutil

    home = tmp_path / "zind" / "0007"
    shutil.copytree(synth_zind / "panos", home / "panos")
    pairs = tmp_path / "pairs"
    written = write_pair_files_for_tour(synth_zind, tmp_path / "tmp_pairs")
    pairs.mkdir()
    for f in written:
        _, s1, s2 = parse_pair_name(f.name)
        (pairs / f"home_0007_{s1}_{s2}.json").write_text(f.read_text())
    (pairs / "home_0007_notapano.json").write_text("{}")
    ds = build_dataset({"kind": "pair_files", "path": str(pairs), "zind_root": str(tmp_path / "zind")}, 64, GRID)
    assert len(ds) == 3 and len(ds.bad) == 1
    truth = [json.loads(line) for line in (synth_zind / "synth_pairs.jsonl").read_text().splitlines()]
    for i, t in enumerate(truth):
        rec = ds.record(i)
        assert rec.extra["single_layouts"].startswith("joint layout")
        h = t["camera_height"]
        np.testing.assert_allclose(rec.pose * [h, h, 1], [t["pose"]["x"], t["pose"]["y"], t["pose"]["yaw"]], atol=1e-6)
        np.testing.assert_allclose(pose2d.apply(rec.pose, rec.layout_secondary), rec.joint_layout, atol=1e-9)
    broken = pairs / sorted(p.name for p in pairs.glob("home_0007_floor*.json"))[0]
    broken.write_text(json.dumps({"joint_visible_layout": []}))
    with pytest.raises(ValueError, match="missing field"):
        ds.record(0)


def test_sample_tour_doors_windows_openings_and_complete_room_in_the_anchor_frame(zind_index, zind_sample_dir):
    from psmnet_core.datasets.zind import complete_layout, pair_wall_items

    ds = ZindPairDataset(zind_sample_dir, 64, GRID)
    counts = {"doors": 0, "windows": 0, "openings": 0}
    for pair in zind_index.pairs:
        g = pair_geometry(pair)
        items = pair_wall_items(pair)
        room = metrics.to_shape(complete_layout(pair))
        # the complete room holds both visible layouts (CONVENTIONS 6: one room, one frame)
        assert metrics.to_shape(g["joint_layout"]).difference(room).area < 1e-3 * room.area
        for kind, entries in items.items():
            counts[kind] += len(entries)
            for p0, p1, (z0, z1) in entries:
                # an item stands on the complete room's boundary, its heights ordered
                assert room.exterior.distance(Point(*p0)) < 0.05 and room.exterior.distance(Point(*p1)) < 0.05
                assert z0 < z1
    assert min(counts.values()) > 0  # the tour has all three kinds
    # pictures read the panoramas again at the size asked for, the same images as the model's input
    a, b = ds.panoramas(0, 256)
    assert a.shape == b.shape == (256, 512, 3) and a.dtype == np.uint8
    small = cv2.resize(a, (128, 64), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    assert np.abs(small - ds[0]["anchor"].permute(1, 2, 0).numpy()).mean() < 0.03
