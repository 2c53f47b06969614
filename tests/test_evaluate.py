"""psmnet-eval: oracle gives IoU 1, real (tiny) checkpoints run end to end, the union baseline's warp."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from psmnet_core.synth import cli as synth_cli
from psmnet_core.experiments import evaluate
from psmnet_core.layout import metrics
from psmnet_core.checkpoint import save_checkpoint
from psmnet_core.datasets.toy import toy_pair
from psmnet_core.geometry import pose2d
from psmnet_core.geometry.topdown import TopDownGrid
from psmnet_core.model import PSMNet, PSMNetConfig
from psmnet_core.layout.postprocess import PolygonResult


def test_oracle_scores_one_with_the_true_pose(toy_set, tmp_path):
    out = tmp_path / "eval"
    assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(out), "--sweep-levels", "4"]) == 0
    res = json.loads((out / "results.json").read_text())
    t1 = res["table1"]
    assert res["pairs"] == 5 and res["counts"]["high"] == 5  # the toy rooms are convex: overlap 1
    assert t1["psmnet/gt"]["iou"]["overall"]["mean"] == pytest.approx(1.0, abs=1e-6)
    assert t1["psmnet/gt"]["delta1"]["overall"]["mean"] == pytest.approx(1.0, abs=1e-6)
    assert t1["union/gt"]["iou"]["overall"]["mean"] == pytest.approx(1.0, abs=1e-6)
    # the oracle union has no pose refinement: noise costs it IoU, more with more noise
    assert t1["union/noisy"]["iou"]["overall"]["mean"] < 0.97
    sweep = res["sweep"]["union"]["overall"]
    assert sweep[0] == pytest.approx(1.0) and sweep[3] < sweep[1] < 1.0
    assert res["sweep"]["psmnet"]["overall"] == pytest.approx([1.0] * 4)
    assert res["pose"]["noisy"]["refined_t_m"] == 0.0 and res["pose"]["noisy"]["guess_t_m"] > 0.1
    assert 0.2 < res["pose"]["noisy"]["guess_r_deg"] < 40
    assert res["postprocessing"]["gt/douglas_peucker"]["overall"]["mean"] == pytest.approx(1.0)
    md = (out / "results.md").read_text()
    assert "| true pose | PSMNet | 100.00 | 1.000 |" in md
    assert (out / "noise_sweep.png").stat().st_size > 1000


def test_the_same_noise_for_every_row_and_run():
    true = np.array([1.0, 0.5, 0.3])
    a = evaluate.noisy_guess(true, 1.5, 3, seed=0)
    assert np.array_equal(a, evaluate.noisy_guess(true, 1.5, 3, seed=0))
    assert not np.array_equal(a, evaluate.noisy_guess(true, 1.5, 4, seed=0))
    t, r = metrics.pose_errors(evaluate.sweep_guess(true, 1.5, 0, 0, level=5), true)
    assert t * 1.5 == pytest.approx(0.5) and r == pytest.approx(20.0)


def test_union_baseline_warps_b_into_a(toy_set):
    grid = TopDownGrid(128, 160.0)
    rec = toy_pair(7, 64)
    rec.layout_secondary = rec.layout_secondary * 0.6  # something smaller than A's view, to see it move
    prob_b = grid.rasterize(rec.layout_secondary).astype(np.float32)
    warped = evaluate.warp_topdown(prob_b, rec.pose, grid) > 0.5
    expect = grid.rasterize(pose2d.apply(rec.pose, rec.layout_secondary))
    iou = (warped & expect).sum() / (warped | expect).sum()
    assert iou > 0.95
    wrong = evaluate.warp_topdown(prob_b, rec.pose + np.array([0.0, 0.0, 0.5]), grid) > 0.5
    assert (wrong & expect).sum() / (wrong | expect).sum() < 0.9


def _tiny_checkpoints(tmp_path):
    paths = {}
    for sv in (False, True):
        cfg = PSMNetConfig.tiny(single_view=sv)
        torch.manual_seed(0)
        model = PSMNet(cfg)
        p = tmp_path / ("sv.pt" if sv else "psmnet.pt")
        save_checkpoint(p, cfg.to_dict(), model.state_dict(), {"note": "untrained, for tests"})
        paths[sv] = p
    return paths


def test_eval_runs_end_to_end_with_checkpoints_on_a_synthetic_set(tmp_path):
    data = tmp_path / "set"
    assert synth_cli.main(["--out", str(data), "--pairs", "2", "--seed", "2000000", "--width", "128",
                           "--format", "jsonl"]) == 0
    ck = _tiny_checkpoints(tmp_path)
    out = tmp_path / "eval"
    rc = evaluate.main(["--checkpoint", str(ck[False]), "--single-view-checkpoint", str(ck[True]), "--data", str(data),
                        "--out", str(out), "--sweep-levels", "2", "--threads", "1"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert res["pairs"] == 2 and res["meta"]["kind"] == "synthetic_set"
    for key in ("psmnet/gt", "psmnet/noisy", "union/gt", "union/noisy"):
        v = res["table1"][key]["iou"]["overall"]["mean"]
        assert 0.0 <= v <= 1.0
    assert set(res["pose"]["noisy"]) == {"guess_t_m", "guess_r_deg", "refined_t_m", "refined_r_deg"}
    # the true-pose layout rows keep the true pose (refinement removed), the pose row still shows refinement
    assert res["meta"]["true_pose_refinement"] == "none"
    assert res["pose"]["gt"]["guess_t_m"] == 0.0 and res["pose"]["gt"]["refined_t_m"] > 0.0
    out2 = tmp_path / "eval_refined"
    assert evaluate.main(["--checkpoint", str(ck[False]), "--single-view-checkpoint", str(ck[True]), "--data", str(data),
                          "--out", str(out2), "--sweep-levels", "0", "--threads", "1", "--true-pose-refinement",
                          "sp2+align"]) == 0
    res2 = json.loads((out2 / "results.json").read_text())
    assert res2["meta"]["true_pose_refinement"] == "sp2+align"
    assert res2["pose"]["gt"] == pytest.approx(res["pose"]["gt"])
    assert len(res["sweep"]["psmnet"]["overall"]) == 2
    # a single-view checkpoint where PSMNet's belongs is refused with a reason
    rc = evaluate.main(["--checkpoint", str(ck[True]), "--single-view-checkpoint", str(ck[True]), "--data", str(data),
                        "--out", str(out)])
    assert rc == 2


def test_true_pose_layout_rows_come_from_the_known_pose_predictor(toy_set):
    """The refining predictor here loses the layout (IoU 0) and moves the pose: the true-pose layout rows
    must come from the known-pose predictor, the pose rows and the noisy rows from the refining one."""
    seen = []

    def refining(batch):
        return [evaluate.Prediction(pose=g.double().numpy() + 0.1, polygon=np.zeros((0, 2))) for g in batch["pose_guess"]]

    def known(batch):
        seen.append(batch["pose_guess"].clone())
        return evaluate.oracle_psmnet(batch)

    ds = evaluate.build_dataset({"kind": "cache", "path": str(toy_set)}, 128, TopDownGrid(128, 160.0), augment=None)
    res = evaluate.evaluate(ds, refining, None, TopDownGrid(128, 160.0), sweep_levels=0, progress=False, psmnet_true=known)
    assert res["table1"]["psmnet/gt"]["iou"]["overall"]["mean"] == pytest.approx(1.0, abs=1e-6)
    assert res["table1"]["psmnet/noisy"]["iou"]["overall"]["mean"] == 0.0
    assert res["pose"]["gt"]["guess_t_m"] == 0.0 and res["pose"]["gt"]["refined_t_m"] > 0.0
    assert sum(len(s) for s in seen) == 5
    assert all(torch.equal(s, b["pose_true"].float()) for s, b in zip(seen, evaluate.DataLoader(
        ds, batch_size=4, collate_fn=evaluate.collate_pairs)))


def test_threshold_table_thresholds_each_map_at_each_column(toy_set):
    """Maps that are 0.65 (PSMNet) and 0.75 (single views) inside the true layouts and 0 outside:
    each method scores about 1 up to its level and 0 above it, so every column uses its own threshold."""
    grid = TopDownGrid(128, 160.0)

    def psmnet(batch):
        return [evaluate.Prediction(pose=p.double().numpy(), prob=0.65 * grid.rasterize(np.asarray(j)).astype(np.float32))
                for p, j in zip(batch["pose_true"], batch["joint_layout"])]

    def refining(batch):  # loses the layout: the true-pose rows must come from the known-pose predictor
        return [evaluate.Prediction(pose=g.double().numpy(), prob=np.zeros((128, 128), np.float32)) for g in batch["pose_guess"]]

    def union(batch):
        out = []
        for g, la, lb in zip(batch["pose_guess"].double().numpy(), batch["layout_anchor"], batch["layout_secondary"]):
            pa = 0.75 * grid.rasterize(np.asarray(la)).astype(np.float32)
            pb = 0.75 * grid.rasterize(np.asarray(lb)).astype(np.float32)
            out.append(evaluate.Prediction(pose=g, prob=np.maximum(pa, evaluate.warp_topdown(pb, g, grid)), views=(pa, pb)))
        return out

    ds = evaluate.build_dataset({"kind": "cache", "path": str(toy_set)}, 128, grid, augment=None)
    res = evaluate.evaluate(ds, refining, union, grid, sweep_levels=0, delta=False, progress=False,
                            thresholds=(0.6, 0.7, 0.8), psmnet_true=psmnet)
    tt = res["threshold_table"]
    assert set(tt) == {f"gt/{v}" for v in evaluate.THRESHOLD_VARIANTS} | {
        f"noisy/{v}" for v in evaluate.THRESHOLD_VARIANTS if v != "single_view"}
    assert tt["gt/psmnet"]["0.6"] > 0.95 and tt["gt/psmnet"]["0.7"] == 0.0 and tt["gt/psmnet"]["0.8"] == 0.0
    for v in ("union", "union_paper", "union_polygons", "single_view"):
        assert tt[f"gt/{v}"]["0.6"] > 0.95 and tt[f"gt/{v}"]["0.7"] > 0.95 and tt[f"gt/{v}"]["0.8"] == 0.0, v
    # with the noisy pose the union's B part lands in the wrong place, and PSMNet's rows come from the refining run
    assert tt["noisy/union_polygons"]["0.6"] < 0.97 and tt["noisy/union_paper"]["0.6"] < 0.97
    assert tt["noisy/psmnet"] == {"0.6": 0.0, "0.7": 0.0, "0.8": 0.0}
    # the other tables keep the main threshold (0.5 by default): both rows see floor there
    assert res["mask_threshold"] == 0.5 and res["table1"]["psmnet/gt"]["iou"]["overall"]["mean"] > 0.95
    high = evaluate.evaluate(ds, psmnet, union, grid, sweep_levels=0, delta=False, progress=False, mask_threshold=0.7,
                             thresholds=())
    assert high["table1"]["psmnet/gt"]["iou"]["overall"]["mean"] == 0.0
    assert high["table1"]["union/gt"]["iou"]["overall"]["mean"] > 0.95 and high["threshold_table"] == {}
    # the column at the main threshold reuses Table 1's polygons; the other columns still make their own
    both = evaluate.evaluate(ds, psmnet, union, grid, sweep_levels=0, delta=False, progress=False, mask_threshold=0.7,
                             thresholds=(0.6, 0.7))["threshold_table"]
    assert both["gt/psmnet"]["0.7"] == 0.0 and both["gt/psmnet"]["0.6"] > 0.95
    assert both["gt/union"]["0.7"] > 0.95 and both["gt/union"]["0.6"] > 0.95
    md = evaluate.to_markdown(res)
    assert "### Mask threshold" in md and "| PSMNet | 9" in md
    with pytest.raises(ValueError, match="mask thresholds"):
        evaluate.evaluate(ds, psmnet, union, grid, sweep_levels=0, progress=False, thresholds=(0.5, 1.2))


@pytest.mark.parametrize("flag", [["--mask-threshold", "1.5"], ["--threshold-table", "0.5,high"], ["--threshold-table", "0"]])
def test_bad_thresholds_are_refused_with_the_option_named(toy_set, tmp_path, capsys, flag):
    assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(tmp_path / "e"), *flag]) == 2
    err = capsys.readouterr().err
    other = {"--mask-threshold": "--threshold-table", "--threshold-table": "--mask-threshold"}[flag[0]]
    assert flag[0] in err and other not in err  # only the wrong option is blamed


def test_threshold_scores_merge_what_only_b_sees_through_the_pose(monkeypatch):
    """An L-shaped joint layout: A sees one arm, B (turned and moved) the other. Every union variant must
    carry B's arm into A's frame through the pose; the paper's variant post-processes the merged shape."""
    grid = TopDownGrid(128, 160.0)
    pose = np.array([3.0, 0.2, 0.3])
    la = np.array([[-2.0, -1.5], [2.0, -1.5], [2.0, 1.5], [-2.0, 1.5]])
    lb_in_a = np.array([[1.0, -0.5], [4.5, -0.5], [4.5, 3.5], [1.0, 3.5]])
    lb = pose2d.apply_inverse(pose, lb_in_a)
    joint = evaluate.polygon_union(la, lb_in_a)
    pa = 0.75 * grid.rasterize(la).astype(np.float32)
    pb = 0.75 * grid.rasterize(lb).astype(np.float32)
    pred = evaluate.Prediction(pose=pose, prob=np.maximum(pa, evaluate.warp_topdown(pb, pose, grid)), views=(pa, pb))
    batch = {"joint_layout": [joint], "layout_anchor": [la], "layout_secondary": [lb]}
    s = evaluate.threshold_scores(pred, "union", batch, 0, grid, (0.6, 0.8))
    a_alone = metrics.iou_2d(la, joint)
    assert a_alone < 0.7  # leaving B's arm out would be seen
    for v in ("union", "union_paper", "union_polygons", "single_view"):
        assert s[f"thr/gt/0.6/{v}"] > 0.95 and s[f"thr/gt/0.8/{v}"] == 0.0, v
    wrong = evaluate.threshold_scores(evaluate.Prediction(pose=pose2d.invert(pose), prob=pred.prob, views=(pa, pb)),
                                      "union", batch, 0, grid, (0.6,))
    assert wrong["thr/gt/0.6/union_polygons"] < 0.9 and wrong["thr/gt/0.6/union_paper"] < 0.9
    monkeypatch.setattr(evaluate, "polygon_to_mostly_manhattan",
                        lambda poly, g: PolygonResult(np.zeros((0, 2)), "stub"))
    s2 = evaluate.threshold_scores(pred, "union", batch, 0, grid, (0.6,))
    assert s2["thr/gt/0.6/union_paper"] == 0.0 and s2["thr/gt/0.6/union_polygons"] > 0.95


class _MapsAsLogits(torch.nn.Module):
    """A stand-in single-view model whose top-down output is a given floor mask per image (by image index)."""

    def __init__(self, grid, masks):
        super().__init__()
        self.cfg = type("Cfg", (), {"grid": grid})()
        self.masks = masks

    def forward(self, imgs):
        m = torch.as_tensor(np.stack(self.masks[: len(imgs)]), dtype=torch.float32)[:, None]
        return {"topdown_logits": 20.0 * (m - 0.5), "equi_logits_anchor": torch.zeros(len(imgs), 1, *imgs.shape[-2:])}


def test_union_on_the_canvas_reaches_past_a_s_view():
    """A room longer than A's view: the union merged in A's grid is cut at its edge, on the canvas it is whole,
    and every table reads the map on the grid it lives on."""
    from psmnet_core.layout.two_way import canvas_grid

    grid = TopDownGrid(128, 160.0)
    room = np.array([[-2.0, -1.5], [8.0, -1.5], [8.0, 1.5], [-2.0, 1.5]])  # A's view ends at x = 5.67
    pose = np.array([4.0, 0.5, 0.4])
    masks = [grid.rasterize(room), grid.rasterize(pose2d.apply_inverse(pose, room))]  # A's image, then B's
    batch = {"id": ["p0"], "anchor": torch.zeros(1, 3, 8, 16), "secondary": torch.zeros(1, 3, 8, 16),
             "pose_guess": torch.as_tensor(pose[None]), "joint_layout": [room]}
    ious = {}
    for extend in (False, True):
        pred = evaluate.SingleViewUnionPredictor(_MapsAsLogits(grid, masks), extend=extend)(batch)[0]
        assert (pred.grid is not None) == extend and pred.prob.shape == ((256, 256) if extend else (128, 128))
        poly = evaluate.polygons_of(pred, grid, ["mostly_manhattan"])["mostly_manhattan"]
        ious[extend] = metrics.iou_2d(poly, room)
        batch.update(layout_anchor=[room], layout_secondary=[pose2d.apply_inverse(pose, room)])
        t = evaluate.threshold_scores(pred, "union", batch, 0, grid, (0.5,))
        assert t["thr/gt/0.5/union"] == pytest.approx(ious[extend])
    assert ious[False] < 0.8 and ious[True] > 0.95
    assert canvas_grid(grid).half_extent == pytest.approx(2 * grid.half_extent)


def test_the_threshold_column_at_the_main_threshold_reuses_table1s_polygons(toy_set, monkeypatch):
    """A column at the main threshold costs no post-processing of the row's map; one elsewhere costs one per row."""
    grid = TopDownGrid(128, 160.0)
    ds = evaluate.build_dataset({"kind": "cache", "path": str(toy_set)}, 128, grid, augment=None)
    calls = {"n": 0}
    real = evaluate.mask_to_polygon

    def counting(*args, **kwargs):
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate, "mask_to_polygon", counting)

    def psmnet(batch):
        return [evaluate.Prediction(pose=p.double().numpy(), prob=0.9 * grid.rasterize(np.asarray(j)).astype(np.float32))
                for p, j in zip(batch["pose_true"], batch["joint_layout"])]

    def run(thresholds):
        calls["n"] = 0
        res = evaluate.evaluate(ds, psmnet, None, grid, sweep_levels=0, delta=False, progress=False,
                                mask_threshold=0.5, thresholds=thresholds)
        return calls["n"], res

    base, _ = run(())
    same, res = run((0.5,))
    other, _ = run((0.6,))
    rows = len(ds) * 2  # each pair, with the true and the noisy pose
    assert same == base and other == base + rows
    assert res["threshold_table"]["gt/psmnet"]["0.5"] == pytest.approx(res["table1"]["psmnet/gt"]["iou"]["overall"]["mean"])
