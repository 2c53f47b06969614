"""psmnet-adapt: the label-free losses on a synthetic pair, exact resume after SIGTERM, the checkpoint it writes,
its inputs and its collapse check (tiny model, toy pairs)."""
from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from psmnet_core.layout import two_way
from psmnet_core.adapt import cli, losses
from psmnet_core.adapt.data import AdaptInputError, UnlabeledPair, UnlabeledSet, read_input
from psmnet_core.adapt.loop import AdaptOptions, AdaptPaths, AreaDriftError, adapt
from psmnet_core.checkpoint import load_checkpoint
from psmnet_core.datasets.common import record_to_item
from psmnet_core.datasets.synthetic import synth_pair_to_record
from psmnet_core.datasets.toy import toy_pair
from psmnet_core.geometry import pose2d
from psmnet_core.geometry.topdown import TopDownGrid
from psmnet_core.inference import PSMNetEstimator, line_yaw_from_images

GRID = TopDownGrid(64, 160.0)
H = 64


def _logits(mask: torch.Tensor) -> torch.Tensor:
    """A perfect, confident prediction of a binary mask."""
    return 20.0 * (2.0 * mask - 1.0)


@pytest.fixture(scope="module")
def pair():
    from psmnet_core.synth import make_pair

    rec = synth_pair_to_record(make_pair(2_000_003, width=256))
    item = record_to_item(rec, GRID, H)
    pose = torch.tensor(rec.pose, dtype=torch.float32)[None]
    joint_b = pose2d.apply_inverse(rec.pose, rec.joint_layout)  # the same floor in B's frame
    return {
        "rec": rec, "pose": pose,
        "a": item["anchor"][None], "b": item["secondary"][None],
        "equi_a": item["equi_mask_anchor"][None], "equi_b": item["equi_mask_secondary"][None],
        "td_a": torch.from_numpy(GRID.rasterize(rec.joint_layout)).float()[None, None],
        "td_b": torch.from_numpy(GRID.rasterize(joint_b)).float()[None, None],
    }


def _perturbed(pose: torch.Tensor, k: float) -> torch.Tensor:
    """The pose moved by k pixels of the grid along x and y and k degrees in yaw."""
    step = GRID.pixel_size
    return pose + torch.tensor([[k * step, -k * step, np.radians(k)]])


# ---- losses -------------------------------------------------------------------------------------------


def test_torch_warp_matches_the_numpy_owner(pair):
    prob_b = pair["td_b"][0, 0].numpy()
    ref = two_way.warp_topdown(prob_b, pair["pose"][0].double().numpy(), GRID)
    got, inside = losses.warp_topdown(pair["td_b"], pair["pose"], GRID)
    assert np.abs(got[0, 0].numpy() - ref).max() < 1e-3
    assert 0.2 < float(inside.mean()) < 1.0  # part of A's grid lies outside B's


def test_cross_view_loss_is_least_for_the_true_pose_and_masks(pair):
    pose, la, lb = pair["pose"], _logits(pair["td_a"]), _logits(pair["td_b"])
    at_truth = float(losses.cross_view_loss(la, lb, pose, pose2d.invert(pose), GRID))
    wrong = [float(losses.cross_view_loss(la, lb, p, pose2d.invert(p), GRID))
             for p in (_perturbed(pose, k) for k in (1, 2, 4, 8))]
    assert at_truth < 0.25 * wrong[0] and wrong == sorted(wrong)  # at the truth only resampled mask edges disagree
    assert wrong[-1] > 5 * at_truth
    bad = pair["td_b"].clone()
    bad[..., 20:44, 20:44] = 1.0 - bad[..., 20:44, 20:44]  # a wrong patch in B's map
    assert float(losses.cross_view_loss(la, _logits(bad), pose, pose2d.invert(pose), GRID)) > 5 * at_truth
    # unconfident maps are left out rather than pulled together
    assert float(losses.cross_view_loss(la * 0, lb * 0, pose, pose2d.invert(pose), GRID)) == 0.0


def test_cycle_gate_keeps_the_layout_part_for_consistent_poses_only(pair):
    pose, la, lb = pair["pose"], _logits(pair["td_a"]), _logits(pair["td_b"])
    good, bad = pose2d.invert(pose), pose2d.add_delta(pose2d.invert(pose), torch.tensor([[0.0, 0.0, 0.2]]))
    assert losses.cycle_gate(torch.cat([pose, pose]), torch.cat([good, bad]), 0.1, 3.0).tolist() == [1.0, 0.0]
    assert losses.cycle_gate(pose, bad, 0.1, 0.0).tolist() == [1.0]  # yaw unchecked
    shifted = _perturbed(pose, 2)
    full = float(losses.cross_view_loss(la, lb, shifted, pose2d.invert(shifted), GRID))
    gated = float(losses.cross_view_loss(la, lb, shifted, pose2d.invert(shifted), GRID, layout_gate=torch.zeros(1)))
    assert 0 < gated < full  # the pose part stays


def test_cycle_loss_is_zero_for_inverse_poses_and_grows(pair):
    pose = pair["pose"]
    assert float(losses.cycle_loss(pose, pose2d.invert(pose))) < 1e-6
    wrong = [float(losses.cycle_loss(_perturbed(pose, k), pose2d.invert(pose))) for k in (1, 2, 4)]
    assert 0 < wrong[0] < wrong[1] < wrong[2]


def test_photometric_loss_is_least_for_the_true_pose_and_floor(pair):
    pose, a, b = pair["pose"], pair["a"], pair["b"]
    la, lb = _logits(pair["equi_a"]), _logits(pair["equi_b"])
    at_truth = float(losses.photometric_loss(a, b, la, lb, pose, GRID))
    wrong = [float(losses.photometric_loss(a, b, la, lb, _perturbed(pose, k), GRID)) for k in (1, 2, 4, 8)]
    # it grows while the floors still overlap, then stays high (unrelated floor patterns differ about equally)
    assert wrong[0] < wrong[1] and 2 * at_truth < min(wrong)
    # a floor mask that calls the walls floor compares walls, which the two views see differently
    below = torch.zeros_like(pair["equi_a"])
    below[..., H // 2 + 2:, :] = 1.0
    assert float(losses.photometric_loss(a, b, _logits(below), _logits(below), pose, GRID)) > 1.2 * at_truth


def test_pose_gradients_reach_the_pose(pair):
    pose = _perturbed(pair["pose"], 2).requires_grad_(True)
    loss = (losses.cross_view_loss(_logits(pair["td_a"]), _logits(pair["td_b"]), pose, pose2d.invert(pose), GRID)
            + losses.photometric_loss(pair["a"], pair["b"], _logits(pair["equi_a"]), _logits(pair["equi_b"]), pose, GRID))
    loss.backward()
    assert pose.grad is not None and float(pose.grad.abs().sum()) > 0


def test_weight_pull_and_floor_area(pair):
    from psmnet_core.model import PSMNet, PSMNetConfig

    torch.manual_seed(0)
    m = PSMNet(PSMNetConfig.tiny())
    start = {k: v.detach().clone() for k, v in m.named_parameters()}
    assert float(losses.weight_pull_loss(m, start)) == 0.0
    with torch.no_grad():
        next(m.parameters()).add_(0.1)
    assert float(losses.weight_pull_loss(m, start)) == pytest.approx(0.01 * next(m.parameters()).numel(), rel=1e-4)
    area = float(losses.floor_area(_logits(pair["td_a"]), GRID))
    assert area == pytest.approx(float(pair["td_a"].sum()) * GRID.pixel_size ** 2, rel=1e-6)


# ---- the run ------------------------------------------------------------------------------------------


def _toy_set(n: int = 4) -> UnlabeledSet:
    pairs = []
    for s in range(n):
        rec = toy_pair(3_000_000 + s, H)
        img = lambda x: torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))  # noqa: E731
        guess = pose2d.add_delta(rec.pose, np.array([0.1, -0.05, 0.08]))
        lines = line_yaw_from_images(rec.anchor_rgb, rec.secondary_rgb)  # as the readers keep them
        pairs.append(UnlabeledPair(rec.id, img(rec.anchor_rgb), img(rec.secondary_rgb), guess, rec.camera_height, rec.pose,
                                   lines))
    return UnlabeledSet(pairs, "toy", "pairs")


def _options(steps: int, **over) -> AdaptOptions:
    base = dict(steps=steps, batch_size=2, lr=1e-3, synthetic_ratio=0.5, check_every=2, probe_pairs=2,
                checkpoint_every=100, max_area_change=100.0)
    base.update(over)
    return AdaptOptions(**base)


def test_sigterm_mid_run_then_resume_gives_the_same_weights(tmp_path, tiny_ckpt, toy_set):
    data = _toy_set()
    full = AdaptPaths.beside(tmp_path / "full" / "m.pt", pictures=False)
    res = adapt(data, tiny_ckpt, full, _options(4), synthetic=str(toy_set), progress=False)
    assert res.done == 4 and not res.stopped

    part = AdaptPaths.beside(tmp_path / "part" / "m.pt", pictures=False)

    def term_at_two(done: int) -> None:
        if done == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    res = adapt(data, tiny_ckpt, part, _options(4), synthetic=str(toy_set), progress=False, on_step=term_at_two)
    assert res.stopped and res.done == 2
    assert load_checkpoint(part.out).metadata["step"] == 2
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL or callable(signal.getsignal(signal.SIGTERM))
    res = adapt(data, tiny_ckpt, part, _options(4), synthetic=str(toy_set), progress=False, resume=True)
    assert res.start == 2 and res.done == 4
    a, b = load_checkpoint(full.out).state_dict, load_checkpoint(part.out).state_dict
    start = load_checkpoint(tiny_ckpt).state_dict
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs after resume"
    assert any(not torch.equal(a[k], start[k]) for k in a if a[k].is_floating_point())  # it did adapt
    logs = [json.loads(x) for x in full.log.read_text().splitlines()]
    assert [r["step"] for r in logs] == [1, 2, 3, 4]
    assert {"cross_view", "cycle", "photometric", "synthetic", "weight_pull"} <= set(logs[-1])
    # other options than the run's own are refused on resume
    with pytest.raises(ValueError, match="other options"):
        adapt(data, tiny_ckpt, part, _options(6, lr=1e-4), synthetic=str(toy_set), progress=False, resume=True)


def test_losses_switch_off(tmp_path, tiny_ckpt):
    p = AdaptPaths.beside(tmp_path / "m.pt", pictures=False)
    adapt(_toy_set(2), tiny_ckpt, p, _options(1, photometric=0.0, synthetic_ratio=0.0, weight_pull=0.0), progress=False)
    rec = json.loads(p.log.read_text().splitlines()[-1])
    assert "photometric" not in rec and "synthetic" not in rec and "weight_pull" not in rec
    assert "cross_view" in rec and "cycle" in rec
    with pytest.raises(ValueError, match="every label-free loss is off"):
        AdaptOptions(cross_view=0, cycle=0, photometric=0)


def test_floor_area_drift_stops_the_run(tmp_path, tiny_ckpt):
    p = AdaptPaths.beside(tmp_path / "m.pt", pictures=False)
    with pytest.raises(AreaDriftError, match="floor area .* drifted.*no checkpoint was written"):
        adapt(_toy_set(2), tiny_ckpt, p, _options(4, lr=0.05, check_every=1, max_area_change=1e-4,
                                                   synthetic_ratio=0.0), progress=False)
    assert not p.out.exists()  # nothing was written before the check fired at step 1


def _write_images(folder: Path, n: int) -> list:
    out = []
    for s in range(n):
        rec = toy_pair(3_100_000 + s, 128)
        names = (f"a{s}.png", f"b{s}.png")
        for name, img in zip(names, (rec.anchor_rgb, rec.secondary_rgb)):
            cv2.imwrite(str(folder / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        out.append((names, rec))
    return out


def test_cli_pairs_jsonl_writes_a_checkpoint_the_estimator_loads(tmp_path, tiny_ckpt, toy_set):
    lines = []
    for (na, nb), rec in _write_images(tmp_path, 3):
        h = rec.camera_height
        lines.append(json.dumps({"id": rec.id, "anchor_image": na, "secondary_image": nb, "camera_height": h,
                                 "pose_guess": {"x": rec.pose[0] * h + 0.1, "y": rec.pose[1] * h, "yaw": rec.pose[2]}}))
    lines.append('{"id": "broken", "anchor_image": "missing.png"}')
    (tmp_path / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    out = tmp_path / "adapted" / "m.pt"
    argv = [str(tmp_path / "pairs.jsonl"), "--out", str(out), "--checkpoint", str(tiny_ckpt), "--steps", "2",
            "--synthetic", str(toy_set), "--check-every", "1", "--num-threads", "1", "--no-progress", "--probe-pairs", "2"]
    assert cli.main(argv) == 0
    ck = load_checkpoint(out)
    assert ck.metadata["trainer"] == "psmnet_core.adapt" and ck.metadata["step"] == 2
    assert (tmp_path / "adapted" / "m.before_after.png").stat().st_size > 1000
    est = PSMNetEstimator(out, pose_refinement="sp2")
    rec = toy_pair(3_100_000, 128)
    res = est.estimate(rec.anchor_rgb, rec.secondary_rgb, rec.pose * [rec.camera_height, rec.camera_height, 1],
                       rec.camera_height)
    assert np.isfinite(res.pose).all()
    # an existing output is not overwritten without --resume; --resume of a finished run changes nothing
    assert cli.main(argv) == 2
    before = load_checkpoint(out).state_dict
    assert cli.main(argv + ["--resume"]) == 0
    after = load_checkpoint(out).state_dict
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_tour_input_and_a_broken_bag(tmp_path):
    lines = []
    for (na, nb), rec in _write_images(tmp_path, 1):
        h = rec.camera_height
        b = rec.pose * [h, h, 1]
        lines.append(json.dumps({"id": "p0", "image": na, "camera_height": h, "pose_guess": {"x": 0, "y": 0, "yaw": 0}}))
        lines.append(json.dumps({"id": "p1", "image": nb, "camera_height": h,
                                 "pose_guess": {"x": b[0] + 0.2, "y": b[1], "yaw": b[2]}}))
    (tmp_path / "tour.jsonl").write_text("\n".join(lines) + "\n")
    data = read_input(tmp_path / "tour.jsonl", H)
    assert data.kind == "tour" and len(data) == 1
    p = data.pairs[0]
    assert p.anchor.shape == (3, H, 2 * H) and p.anchor.dtype == torch.uint8
    assert p.pose_guess[0] == pytest.approx((rec.pose[0] * h + 0.2) / h, abs=1e-9)
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    with pytest.raises(AdaptInputError, match="cannot read bag"):
        read_input(bag, H)
    with pytest.raises(AdaptInputError, match="does not exist"):
        read_input(tmp_path / "nothing.jsonl", H)


def test_bag_input_gives_the_replays_pairs():
    pytest.importorskip("rosbags")
    from pathlib import Path

    from psmnet_ros.replay import ReplayOptions, iter_bag_pairs

    bag = Path(__file__).resolve().parents[1] / "msg_examples" / "example_bag"
    if not bag.is_dir():
        pytest.skip("msg_examples/example_bag not built (python msg_examples/make_example_bag.py)")
    truth = json.loads((bag / "ground_truth.json").read_text())
    data = read_input(bag, H)
    assert data.kind == "bag" and len(data) == len(truth["pairs"]) == 5
    replayed = list(iter_bag_pairs(bag, ReplayOptions(progress=False)))
    h = truth["camera_height"]
    for p, r, t in zip(data.pairs, replayed, truth["pairs"]):
        assert p.id == r.pair_id and p.camera_height == h
        assert p.anchor.shape == (3, H, 2 * H) and p.anchor.dtype == torch.uint8
        assert np.allclose(p.pose_guess, [r.guess[0] / h, r.guess[1] / h, r.guess[2]])
        assert r.stamp_ns == int(t["stamp_ns"])
        g = t["pose_guess"]  # the guess the bag's PoseStamped carries, as the bag's writer recorded it
        assert np.allclose(r.guess, [g["x"], g["y"], g["yaw"]], atol=1e-6)


# ---- pseudo-labels (the teacher) ----------------------------------------------------------------------


def test_teacher_layout_loss_is_least_for_the_teachers_decision_and_grows(pair):
    td = pair["td_a"]
    teacher = 0.05 + 0.9 * td[:, 0]  # a confident teacher: 0.95 on its floor, 0.05 elsewhere
    perfect = float(losses.teacher_layout_loss(_logits(td), teacher, 0.6))
    assert perfect < 1e-6
    wrong = td.clone()
    wrong[..., 20:30, 20:30] = 1.0 - wrong[..., 20:30, 20:30]
    worse = float(losses.teacher_layout_loss(_logits(wrong), teacher, 0.6))
    assert worse > 0.1
    # cells where the teacher sits at the threshold teach nothing
    unsure = torch.full_like(teacher, 0.6)
    assert float(losses.teacher_layout_loss(_logits(wrong), unsure, 0.6)) == 0.0


def test_teacher_pose_loss_is_zero_for_the_teachers_pose_and_only_where_registered(pair):
    pose = pair["pose"]
    yes, no = torch.tensor([True]), torch.tensor([False])
    assert float(losses.teacher_pose_loss(pose, pose, yes)) == 0.0
    a = float(losses.teacher_pose_loss(_perturbed(pose, 1.0), pose, yes))
    b = float(losses.teacher_pose_loss(_perturbed(pose, 3.0), pose, yes))
    assert 0.0 < a < b
    assert float(losses.teacher_pose_loss(_perturbed(pose, 3.0), pose, no)) == 0.0
    # a yaw just across +-pi is a small difference, not a full turn
    p1 = torch.tensor([[0.0, 0.0, np.pi - 0.01]])
    p2 = torch.tensor([[0.0, 0.0, -np.pi + 0.01]])
    assert float(losses.teacher_pose_loss(p1, p2, yes)) == pytest.approx(0.5 * 0.02, abs=1e-5)


def test_teacher_targets_are_the_estimators_answer_in_both_orders(tiny_ckpt):
    from psmnet_core.adapt.teacher import teacher_targets

    data = _toy_set(3)
    t = teacher_targets(data, load_checkpoint(tiny_ckpt))
    s = GRID.size
    assert t.prob.shape == (3, 2, s, s) and t.pose.shape == (3, 2, 3) and t.registered.shape == (3, 2)
    assert float(t.prob.min()) >= 0.0 and float(t.prob.max()) <= 1.0
    est = PSMNetEstimator(tiny_ckpt)
    p = data.pairs[1]
    img = lambda x: x.permute(1, 2, 0).numpy()  # noqa: E731
    e = est.estimate(img(p.anchor), img(p.secondary), p.pose_guess * np.array([p.camera_height, p.camera_height, 1.0]),
                     p.camera_height)
    np.testing.assert_allclose(t.prob[1, 0].numpy(), e.topdown_prob, atol=1e-5)
    np.testing.assert_allclose(t.pose[1, 0].numpy() * np.array([p.camera_height, p.camera_height, 1.0]), e.pose, atol=1e-4)
    # the B-anchored order: B and A swapped, the guess inverted, the line candidates of the inverted yaw
    hs = np.array([p.camera_height, p.camera_height, 1.0])
    back = est.estimate(img(p.secondary), img(p.anchor), pose2d.invert(p.pose_guess) * hs, p.camera_height)
    np.testing.assert_allclose(t.prob[1, 1].numpy(), back.topdown_prob, atol=1e-5)
    np.testing.assert_allclose(t.pose[1, 1].numpy() * hs, back.pose, atol=1e-4)
    # the same targets again (a resumed run makes them anew)
    u = teacher_targets(data, load_checkpoint(tiny_ckpt))
    assert torch.equal(t.prob, u.prob) and torch.equal(t.pose, u.pose)


def test_a_run_with_the_teacher_logs_its_terms(tmp_path, tiny_ckpt):
    p = AdaptPaths.beside(tmp_path / "m.pt", pictures=False)
    res = adapt(_toy_set(2), tiny_ckpt, p, _options(2, cross_view=0.0, cycle=0.0, photometric=0.0, teacher=1.0,
                                                   teacher_pose=1.0, synthetic_ratio=0.0), progress=False)
    assert res.done == 2
    rec = json.loads(p.log.read_text().splitlines()[-1])
    assert "teacher" in rec and "teacher_pose" in rec and "cross_view" not in rec
    assert np.isfinite(rec["teacher"]) and rec["teacher"] > 0.0


def test_the_readers_keep_the_line_yaw_of_the_images_as_read(tmp_path):
    from psmnet_core.inference import line_yaw_from_images
    from psmnet_core.synth import make_pair

    sp = make_pair(2_000_004, width=512)
    d = tmp_path / "imgs"
    d.mkdir()
    cv2.imwrite(str(d / "a.png"), cv2.cvtColor(sp.anchor_rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(d / "b.png"), cv2.cvtColor(sp.secondary_rgb, cv2.COLOR_RGB2BGR))
    line = {"id": "p0", "anchor_image": "imgs/a.png", "secondary_image": "imgs/b.png",
            "pose_guess": {"x": float(sp.pose[0]), "y": float(sp.pose[1]), "yaw": float(sp.pose[2])},
            "camera_height": float(sp.camera_height)}
    (tmp_path / "pairs.jsonl").write_text(json.dumps(line) + "\n")
    data = read_input(tmp_path / "pairs.jsonl", H)
    want = line_yaw_from_images(sp.anchor_rgb, sp.secondary_rgb)
    assert want is not None  # a synthetic room has clear walls
    np.testing.assert_allclose(data.pairs[0].line_candidates, want, atol=1e-9)
