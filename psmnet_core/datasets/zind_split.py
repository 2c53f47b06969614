"""Honest selection on real tours: two fixed halves that share no panorama and no room.

Anything chosen by looking at real-tour figures (a checkpoint, a threshold, a training change) is chosen
on the ``select`` half and reported on the ``report`` half, so the reported figure was not used to
choose it. Both halves are fixed by the rule below; pairs whose two panoramas fall in different halves
form a third part, ``across``, that neither half holds (it would tie the halves together). Every pair
of a tour is in exactly one of the three parts.

Why the unit is ZInD's *partial* room and not its complete room: a pair is two panoramas of the same
complete room, so a complete-room split would be the natural one, but on the sample tour one complete
room (the open-plan kitchen, dining room, hallway and living room, 13 panoramas) holds 78 of the 83
pairs; split by complete room, one half would have 78 pairs and the other 5. Its partial rooms (the
rooms ZInD labels inside it: kitchen, dining room, ...) are the finest unit that keeps every panorama
of a room on one side.

The rule (deterministic, no randomness; panoramas without a visible layout form no pair and do not
count):

1. Complete rooms are taken in order of falling pair count, ties by (tour, floor, room id in natural
   order).
2. Inside a complete room its partial rooms are taken in order of falling panorama count, ties by
   natural id, and each goes whole to the half that holds fewer of this complete room's panoramas so
   far; on a tie, to the half with fewer pairs so far (all rooms counted); on a tie again, ``select``.
   A complete room of one partial room thus goes whole to the half with fewer pairs.
3. A pair belongs to the half holding both its panoramas, else to ``across``.

On the sample tour this gives 21 ``select`` pairs, 20 ``report`` pairs and 42 ``across`` pairs
(:data:`SAMPLE_TOUR_ROOMS` lists the partial rooms; a test checks that the rule still gives them). The
halves of one home are not alike: ``select`` is open-plan living and dining room only, ``report`` holds the
kitchen, the hallway and every small room, so a change chosen on ``select`` is tested on other kinds of room.
"""
from __future__ import annotations

import re
from typing import Dict, List, Sequence, Tuple

HALVES = ("select", "report")
PARTS = ("select", "report", "across")

RoomKey = Tuple[str, str, str]  # (tour id, floor, partial room): one partial room of one tour

# What the rule gives on the shared ZInD sample tour (tour folder zind_sample_000, floor_01).
SAMPLE_TOUR_ROOMS: Dict[str, Tuple[str, ...]] = {
    # living room (partial_room_09, 4 panoramas), dining room (17), living room seen from outside (12)
    "select": ("partial_room_09", "partial_room_12", "partial_room_17"),
    # kitchen (06), hallway (10), and the five complete rooms of two panoramas each: bonus room (01),
    # bedrooms (07, 11, 19), garage (15)
    "report": ("partial_room_01", "partial_room_06", "partial_room_07", "partial_room_10", "partial_room_11",
               "partial_room_15", "partial_room_19"),
}


def _natural(key: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", key)]


def _room(p) -> RoomKey:
    return (p.tour_id, p.floor, p.partial_room)


def _pano_key(p) -> Tuple[str, str, str]:
    return (p.tour_id, p.floor, p.pano)


def assign_rooms(pairs: Sequence) -> Dict[RoomKey, str]:
    """The half ("select" or "report") of every partial room that holds a panorama of ``pairs``
    (:class:`psmnet_core.datasets.zind.ZindPair`, or anything with ``.a`` and ``.b`` panoramas
    carrying ``tour_id``, ``floor``, ``complete_room``, ``partial_room`` and ``pano``), by the module's rule."""
    complete: Dict[Tuple[str, str, str], Dict[RoomKey, set]] = {}  # complete room -> partial room -> panoramas
    pair_count: Dict[Tuple[str, str, str], int] = {}
    for pair in pairs:
        if pair.a.complete_room != pair.b.complete_room or (pair.a.tour_id, pair.a.floor) != (pair.b.tour_id, pair.b.floor):
            raise ValueError(f"pair {pair.a.pano} / {pair.b.pano}: its panoramas are not in one complete room")
        key = (pair.a.tour_id, pair.a.floor, pair.a.complete_room)
        pair_count[key] = pair_count.get(key, 0) + 1
        for p in (pair.a, pair.b):
            complete.setdefault(key, {}).setdefault(_room(p), set()).add(_pano_key(p))
    order = sorted(complete, key=lambda k: (-pair_count[k], k[0], _natural(k[1]), _natural(k[2])))
    half_of: Dict[RoomKey, str] = {}

    def pairs_in(half: str) -> int:
        # pairs whose both panoramas are in ``half`` (pairs never cross complete rooms)
        n = 0
        for k in complete:
            members = [q for r, qs in complete[k].items() for q in qs if half_of.get(r) == half]
            n += len(members) * (len(members) - 1) // 2
        return n

    for k in order:
        partials = sorted(complete[k], key=lambda r: (-len(complete[k][r]), _natural(r[2])))
        here = {h: 0 for h in HALVES}  # this complete room's panoramas in each half so far
        for r in partials:
            totals = {h: pairs_in(h) for h in HALVES}
            half = min(HALVES, key=lambda h: (here[h], totals[h], HALVES.index(h)))
            half_of[r] = half
            here[half] += len(complete[k][r])
    return half_of


def part_of(pair, half_of: Dict[RoomKey, str]) -> str:
    """"select" or "report" when both panoramas of ``pair`` are in that half, else "across"."""
    ha, hb = half_of[_room(pair.a)], half_of[_room(pair.b)]
    return ha if ha == hb else "across"


def split_pairs(pairs: Sequence) -> Dict[str, List[int]]:
    """Indices into ``pairs`` of each part ("select", "report", "across"), each list in the pairs' order."""
    half_of = assign_rooms(pairs)
    out: Dict[str, List[int]] = {p: [] for p in PARTS}
    for i, pair in enumerate(pairs):
        out[part_of(pair, half_of)].append(i)
    return out


def part_indices(pairs: Sequence, part: str) -> List[int]:
    """Indices into ``pairs`` of one part; a clear error for a part that does not exist."""
    if part not in PARTS:
        raise ValueError(f"ZInD split: part must be one of {PARTS}, got {part!r}")
    return split_pairs(pairs)[part]


__all__ = ["HALVES", "PARTS", "SAMPLE_TOUR_ROOMS", "assign_rooms", "part_of", "split_pairs", "part_indices"]
