"""The fixed halves of real tours for honest selection: disjoint by room and panorama, every pair in one part."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from torch.utils.data import Subset

from psmnet_core.experiments import evaluate
from psmnet_core.datasets import zind_split
from psmnet_core.datasets.zind import index_tours, tour_dirs
from psmnet_core.geometry.topdown import TopDownGrid


def _pano(room: str, partial: str, pano: str, tour: str = "t0"):
    return SimpleNamespace(tour_id=tour, floor="floor_01", complete_room=room, partial_room=partial, pano=pano)


def _room_pairs(room: str, partials: dict, tour: str = "t0") -> list:
    """Every pair of a complete room whose partial rooms hold the given numbers of panoramas."""
    panos = [_pano(room, pr, f"{pr}_p{k}", tour) for pr, n in partials.items() for k in range(n)]
    return [SimpleNamespace(a=a, b=b) for i, a in enumerate(panos) for b in panos[i + 1:]]


def test_the_rule_splits_a_big_room_by_partial_rooms_and_fills_the_smaller_half_with_whole_rooms():
    big = _room_pairs("complete_room_06", {"pr_09": 4, "pr_06": 3, "pr_10": 3, "pr_17": 2, "pr_12": 1})
    small = [p for r in ("complete_room_01", "complete_room_07") for p in _room_pairs(r, {f"{r}_only": 2})]
    pairs = small + big
    half_of = zind_split.assign_rooms(pairs)
    # largest partial room first to select, then each to the half holding fewer of the room's panoramas
    assert {r[2]: h for r, h in half_of.items() if r[2].startswith("pr_")} == {
        "pr_09": "select", "pr_06": "report", "pr_10": "report", "pr_17": "select", "pr_12": "select"}
    # the small rooms, whole, go to the half with fewer pairs (select 21, report 15)
    assert half_of[("t0", "floor_01", "complete_room_01_only")] == "report"
    parts = zind_split.split_pairs(pairs)
    assert [len(parts[p]) for p in zind_split.PARTS] == [21, 15 + 2, 78 - 36]
    # the rule does not depend on the order the pairs come in
    shuffled = [pairs[i] for i in np.random.default_rng(0).permutation(len(pairs))]
    assert zind_split.assign_rooms(shuffled) == half_of


def test_bad_input_is_refused_with_the_reason():
    a, b = _pano("complete_room_01", "pr_1", "p1"), _pano("complete_room_02", "pr_2", "p2")
    with pytest.raises(ValueError, match="not in one complete room"):
        zind_split.assign_rooms([SimpleNamespace(a=a, b=b)])
    with pytest.raises(ValueError, match="part must be one of"):
        zind_split.part_indices([], "test")


def test_sample_tour_halves_are_fixed_disjoint_by_room_and_cover_every_pair(zind_sample_dir):
    pairs = index_tours(tour_dirs(zind_sample_dir)).pairs
    parts = zind_split.split_pairs(pairs)
    every = sorted(i for p in zind_split.PARTS for i in parts[p])
    assert every == list(range(len(pairs))) == list(range(83))  # each pair in exactly one part
    assert (len(parts["select"]), len(parts["report"]), len(parts["across"])) == (21, 20, 42)
    rooms = {h: {q.partial_room for i in parts[h] for q in (pairs[i].a, pairs[i].b)} for h in zind_split.HALVES}
    panos = {h: {q.pano for i in parts[h] for q in (pairs[i].a, pairs[i].b)} for h in zind_split.HALVES}
    assert not rooms["select"] & rooms["report"] and not panos["select"] & panos["report"]
    # fixed: the rooms named in the code, and every across pair has one panorama in each half
    assert {h: tuple(sorted(r)) for h, r in rooms.items()} == zind_split.SAMPLE_TOUR_ROOMS
    for i in parts["across"]:
        assert {pairs[i].a.partial_room in rooms["select"], pairs[i].b.partial_room in rooms["select"]} == {True, False}


def test_a_part_of_a_set_gives_each_pair_the_noisy_guess_it_gets_in_the_whole_set(toy_set):
    grid = TopDownGrid(128, 160.0)
    ds = evaluate.build_dataset({"kind": "cache", "path": str(toy_set)}, 128, grid, augment=None)
    kw = dict(sweep_levels=0, delta=False, progress=False, thresholds=(), keep_layouts=True)
    whole = evaluate.evaluate(ds, evaluate.oracle_psmnet, None, grid, **kw)
    part = evaluate.evaluate(Subset(Subset(ds, [2, 1, 0]), [0, 2]), evaluate.oracle_psmnet, None, grid, **kw)
    assert [r["id"] for r in part["per_pair"]] == [whole["per_pair"][2]["id"], whole["per_pair"][0]["id"]]
    for k, j in ((0, 2), (1, 0)):
        assert np.allclose(part["layouts"][k]["pose_guess/noisy"], whole["layouts"][j]["pose_guess/noisy"])
    assert not np.allclose(whole["layouts"][0]["pose_guess/noisy"], whole["layouts"][2]["pose_guess/noisy"])


def test_cli_evaluates_one_half_and_refuses_it_for_other_data(zind_sample_dir, toy_set, tmp_path, capsys):
    assert evaluate.main(["--oracle", "--data", str(toy_set), "--out", str(tmp_path / "t"), "--zind-half", "select"]) == 2
    assert "--zind-half needs a ZInD tour" in capsys.readouterr().err
    out = tmp_path / "half"
    assert evaluate.main(["--oracle", "--data", str(zind_sample_dir), "--out", str(out), "--sweep-levels", "0",
                          "--no-delta", "--threshold-table", "", "--zind-half", "report"]) == 0
    res = json.loads((out / "results.json").read_text())
    pairs = index_tours(tour_dirs(zind_sample_dir)).pairs
    assert res["meta"]["zind_half"] == "report" and res["pairs"] == 20
    assert [r["id"] for r in res["per_pair"]] == [pairs[i].id for i in zind_split.part_indices(pairs, "report")]
