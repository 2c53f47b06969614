"""psmnet-eval --pictures: the worst pairs are picked by PSMNet's noisy-pose IoU and drawn where they project."""
from __future__ import annotations

import json

import numpy as np
import pytest

from psmnet_core.experiments import eval_pictures
from psmnet_core.experiments import evaluate
from psmnet_core.geometry import equirect, pose2d
from psmnet_core.geometry.topdown import TopDownGrid


def test_worst_pairs_ranks_by_the_noisy_pose_iou_and_skips_pairs_without_one():
    key = eval_pictures.WORST_BY
    rows = [{key: 0.9}, {key: 0.2}, {}, {key: float("nan")}, {key: 0.5}]
    assert eval_pictures.worst_pairs(rows, 2) == [1, 4]
    assert eval_pictures.worst_pairs(rows, 10) == [1, 4, 0]
    assert eval_pictures.worst_pairs(rows, 0) == []


def _on(img: np.ndarray, row: float, col: float, colour) -> bool:
    r, c = int(round(float(np.ravel(row)[0]))), int(round(float(np.ravel(col)[0])))
    patch = img[max(r - 2, 0): r + 3, max(c - 2, 0): c + 3].reshape(-1, 3)
    return bool((patch == np.array(colour, np.uint8)).all(1).any())


def test_the_layouts_are_drawn_on_both_panoramas_through_the_true_pose(toy_set):
    grid = TopDownGrid(128, 160.0)
    ds = evaluate.build_dataset({"kind": "cache", "path": str(toy_set)}, 128, grid, augment=None)
    res = evaluate.evaluate(ds, evaluate.oracle_psmnet, evaluate.oracle_union, grid, sweep_levels=0, delta=False,
                            progress=False, thresholds=(), keep_layouts=True)
    lay = res["layouts"]
    assert len(lay) == len(ds) == res["pairs"]
    item = ds[1]
    assert np.allclose(lay[1]["joint"], item["joint_layout"]) and np.allclose(lay[1]["pose_true"], item["pose_true"])
    assert {"psmnet/gt", "psmnet/noisy", "union/gt", "union/noisy", "pose_refined/noisy", "pose_guess/noisy"} <= set(lay[1])
    img = eval_pictures.pair_picture(item, lay[1], res["per_pair"][1])
    w = eval_pictures.PANO_WIDTH
    h = w // 2
    assert w >= 1024  # large enough to see the room
    assert img.shape == (2 * h, 2 * h + w, 3)
    # the oracle's noisy-pose layout is the truth, drawn last (magenta) over the ground truth:
    # a point on a wall's foot lands on its projection in A's panorama and, through the true pose, in B's
    joint = np.asarray(item["joint_layout"], np.float64)
    foot = 0.5 * (joint[0] + joint[1])
    col, row = equirect.floor_to_pixel(foot, w, h, 1.0)
    assert _on(img[:h, 2 * h:], row, col, eval_pictures.MAGENTA)
    col_b, row_b = equirect.floor_to_pixel(pose2d.apply_inverse(np.asarray(item["pose_true"], np.float64), foot), w, h, 1.0)
    assert _on(img[h:, 2 * h:], row_b, col_b, eval_pictures.MAGENTA)
    # a point well inside the room (not on a wall) stays unpainted in A's panorama
    inner = 0.5 * foot
    col_i, row_i = equirect.floor_to_pixel(inner, w, h, 1.0)
    assert not _on(img[:h, 2 * h:], row_i, col_i, eval_pictures.MAGENTA)
    with pytest.raises(ValueError, match="keep_layouts"):
        eval_pictures.worst_pairs_picture(ds, {k: v for k, v in res.items() if k != "layouts"}, 2)
    with pytest.raises(ValueError, match="panoramas must be"):
        eval_pictures.pair_picture(item, lay[1], res["per_pair"][1], panoramas=(np.zeros((128, 256, 3), np.uint8),) * 2)


def test_the_true_pose_layout_is_drawn_too_and_the_view_reach_when_the_room_passes_it(toy_set):
    grid = TopDownGrid(128, 160.0)
    ds = evaluate.build_dataset({"kind": "cache", "path": str(toy_set)}, 128, grid, augment=None)
    res = evaluate.evaluate(ds, evaluate.oracle_psmnet, evaluate.oracle_union, grid, sweep_levels=0, delta=False,
                            progress=False, thresholds=(), keep_layouts=True)
    item, lay = ds[0], dict(res["layouts"][0])
    w = eval_pictures.PANO_WIDTH
    h = w // 2
    # a true-pose layout of its own, a square of 0.8 camera heights around A, shows in blue where its wall foot projects
    square = np.array([[0.8, 0.8], [-0.8, 0.8], [-0.8, -0.8], [0.8, -0.8]])
    lay["psmnet/gt"] = square
    blank = (np.zeros((h, w, 3), np.uint8), np.zeros((h, w, 3), np.uint8))
    img = eval_pictures.pair_picture(item, lay, res["per_pair"][0], panoramas=blank)
    col, row = equirect.floor_to_pixel(np.array([0.8, 0.0]), w, h, 1.0)
    assert _on(img[:h, 2 * h:], row, col, eval_pictures.BLUE)
    # the grey square of A's top-down view is drawn only when the truth reaches past it
    def grey_pixels(pic):
        return int((pic[:, : 2 * h] == np.array(eval_pictures.GREY, np.uint8)).all(-1).sum())
    small = TopDownGrid(128, 2.0 * np.degrees(np.arctan(0.5 * np.abs(np.asarray(lay["joint"])).max())))
    with_reach = eval_pictures.pair_picture(item, lay, res["per_pair"][0], panoramas=blank, grid=small)
    without = eval_pictures.pair_picture(item, lay, res["per_pair"][0], panoramas=blank, grid=grid)
    assert grey_pixels(with_reach) > grey_pixels(without) + 100


def test_cli_writes_the_picture_and_keeps_layouts_out_of_the_json(toy_set, tmp_path, capsys):
    out = tmp_path / "eval"
    assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(out), "--sweep-levels", "0", "--no-delta",
                          "--pictures", "2"]) == 0
    import cv2

    img = cv2.imread(str(out / "worst_pairs.png"))
    h = eval_pictures.PANO_WIDTH // 2
    assert img.shape == (2 * 2 * h, 2 * h + 2 * h, 3)  # two rows; each a square plot beside two stacked panoramas
    results = json.loads((out / "results.json").read_text())
    assert "layouts" not in results
    # one file per row, worst first, the same rows as the stacked picture
    files = sorted((out / eval_pictures.PICTURE_DIR).glob("*.png"))
    worst = eval_pictures.worst_pairs(results["per_pair"], 2)
    assert [f.name[:3] for f in files] == ["01_", "02_"]
    assert results["per_pair"][worst[0]]["id"] in files[0].name
    assert (cv2.imread(str(files[0])) == img[: 2 * h]).all() and (cv2.imread(str(files[1])) == img[2 * h:]).all()
    # every pair's layouts, by id, for scripts: the oracle's PSMNet layout is the truth
    saved = json.loads((out / eval_pictures.LAYOUTS_FILE).read_text())
    assert [r["id"] for r in saved] == [r["id"] for r in results["per_pair"]]
    assert np.allclose(saved[0]["psmnet/gt"], saved[0]["joint"]) and len(saved[0]["pose_true"]) == 3
    # a rerun without pictures leaves no picture (nor layouts) that belongs to the earlier tables
    assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(out), "--sweep-levels", "0", "--no-delta"]) == 0
    assert not (out / "worst_pairs.png").exists() and not (out / eval_pictures.PICTURE_DIR).exists()
    assert not (out / eval_pictures.LAYOUTS_FILE).exists()
    for bad in ("-1", str(evaluate.MAX_PICTURES + 1)):
        assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(tmp_path / "e2"), "--pictures", bad]) == 2
        assert "--pictures" in capsys.readouterr().err


def _diagnose_real():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "diagnose_real.py"
    spec = importlib.util.spec_from_file_location("diagnose_real", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_real_room_diagnosis_splits_the_lost_iou_into_parts_that_sum_to_it():
    d = _diagnose_real()
    # a 4 x 4 room (camera heights) around A, the truth its left half; a door in the room's far wall (x = 2)
    room = np.array([[2.0, 2.0], [-2.0, 2.0], [-2.0, -2.0], [2.0, -2.0]])
    truth = np.array([[2.0, 2.0], [-2.0, 2.0], [-2.0, 0.0], [2.0, 0.0]])
    door = (np.array([2.0, 0.5]), np.array([2.0, 1.5]), (-1.0, 1.0))
    items = {"doors": [door], "windows": [], "openings": []}
    cams = [np.zeros(2), np.array([-1.0, 1.0])]
    # the prediction: the truth, less a strip along the left wall (missed, A sees it), plus a tongue through the
    # door (x 2..3, y 0.75..1.25), plus a strip inside the room's right half (unseen floor of the room)
    pred = np.array([[2.0, 1.8], [2.0, 1.25], [3.0, 1.25], [3.0, 0.75], [2.0, 0.75], [2.0, -0.5],
                     [-2.0, -0.5], [-2.0, 1.8]])
    parts = d.lost_parts(pred, truth, room, cams, items, half_extent=10.0, metres_per_unit=1.0, seen_by_a=truth)
    union = 8.0 + 0.5 + 2.0  # truth 8, tongue 0.5, strip in the right half 2 (4 x 0.5)
    assert parts["iou"] == pytest.approx((8.0 - 0.8) / union)
    assert parts["through doors"] == pytest.approx(0.5 / union)
    assert parts["unseen floor of the room"] == pytest.approx(2.0 / union)
    assert parts["missed, A sees it"] == pytest.approx(0.8 / union)
    assert sum(parts[k] for k in d.PARTS) == pytest.approx(1.0 - parts["iou"])
    # without the door the tongue is floor beyond a solid wall; a small top-down view turns missed floor into reach
    no_door = d.lost_parts(pred, truth, room, cams, {"doors": [], "windows": [], "openings": []}, 10.0, 1.0, truth)
    assert no_door["beyond walls"] == pytest.approx(0.5 / union) and no_door["through doors"] == 0.0
    small = d.lost_parts(pred, truth, room, cams, items, half_extent=1.5, metres_per_unit=1.0, seen_by_a=truth)
    assert small["outside the top-down view"] == pytest.approx(0.8 / union)  # the missed strip lies past y = 1.5
    assert small["missed, A sees it"] == 0.0
    assert sum(small[k] for k in d.PARTS) == pytest.approx(1.0 - small["iou"])
