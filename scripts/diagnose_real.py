"""Why real rooms are harder: PSMNet's lost 2D IoU on a ZInD tour, pair by pair, split into failure kinds.

Reads an evaluation's outputs (``psmnet-eval --data TOUR --out EVAL --pictures N`` writes ``results.json``
and every pair's layouts to ``layouts.json``) and the tour's annotations (complete rooms, doors, windows,
openings), and prints a Markdown per-pair table and the summary tables of docs/results.md ("Why real
rooms are harder"). Nothing is run through a model here.

The rule. For a prediction P and the truth T (the joint visible layout), 1 - IoU = (|P \\ T| + |T \\ P|) /
|P u T| exactly, so the lost IoU of a pair splits into the areas of disjoint regions over |P u T|:

- floor called beyond the truth (P \\ T), outside the complete room C and seen from camera A or B through
  a door of the visible layouts ("through doors"), else through an opening ("through openings"), else
  through a window ("beyond windows"), else beyond a solid wall ("beyond walls": the floor-wall boundary
  placed too far);
- floor called beyond the truth but inside the complete room ("unseen floor of the room": parts of the
  room neither camera sees, which ZInD's visible layouts leave out);
- true floor missed (T \\ P): outside A's top-down view, which no one-pass prediction reaches ("outside
  the top-down view"); in thin parts of the truth (what an opening of T by 0.25 m removes: the wedges a
  visible layout has past door frames, "thin wedges"); the rest, where only B sees it (outside A's visible
  layout: the floor the merge with B has to add, "missed, only B sees it") or where A sees it too
  ("missed, A sees it").

With the noisy pose the lost IoU adds the pose's part, IoU(true pose) - IoU(noisy pose) per pair
("pose error"; negative where the noisy run happens to do better). Shares are of the lost IoU summed
over the pairs. The primary kind of a pair is its largest measured part; ``LOOKED`` holds what the
pictures show for the pairs looked at (the visual cause behind the measured parts), and the summary
gives the lost IoU of the pairs by their looked-at cause too.

    psmnet-eval --data ../shared/data/zind_sample_000 --out runs/eval_zind --threads 1 --sweep-levels 0 --pictures 50
    python scripts/diagnose_real.py --eval runs/eval_zind --data ../shared/data/zind_sample_000 \\
        [--picture docs/img/real_worst_topdown.png] [--pairs-table]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np
from shapely.geometry import MultiPolygon, Polygon, box
from shapely.ops import unary_union

from psmnet_core.layout import metrics
from psmnet_core.datasets.zind import complete_layout, index_tours, pair_geometry, pair_wall_items, tour_dirs
from psmnet_core.datasets.zind_split import split_pairs
from psmnet_core.viz import write_png

EXCESS = ("through doors", "through openings", "beyond windows", "beyond walls", "unseen floor of the room")
MISSED = ("outside the top-down view", "thin wedges", "missed, only B sees it", "missed, A sees it")
PARTS = EXCESS + MISSED
THIN_M = 0.25  # metres: the truth's parts narrower than twice this are its thin wedges
SHADOW_REACH = 60.0  # camera heights: how far a door's shadow (the region seen through it) is drawn
DEFAULT_HALF_EXTENT = math.tan(math.radians(80.0))  # the shipped models' 160-degree top-down view

# What the pictures show (the full psmnet-eval pictures of 41 pairs, the 31 worst among them, and this
# script's top-down tiles of all 83): the visual cause of most of a pair's lost IoU with the true pose, by
# the pair's short id (short_id); where two causes looked about equal, the one with the larger measured part.
# A pair not listed scores at least 80 % with the true pose ("fine"). The pose's own part is measured.
CAUSES = {
    "doorways": "floor called through open doors into the next room (hallway, bedrooms)",
    "merge": "one camera's floor dropped: the layout keeps what one view sees and loses the other's "
             "(pairs far apart across the open-plan room, mostly hallway with dining room)",
    "wedges": "long visible wedges and narrow arms of the truth cut off (past door frames, across the open plan)",
    "windows": "floor called past windows and glass doors (bright light, glass to the floor)",
    "mirror": "mirrored wardrobe doors: the reflected room taken for floor",
    "sun": "sunlit carpet patches taken for wall: the floor under them missed",
    "cabinets": "kitchen cabinets: walls placed behind the base cabinets, where the layout stops",
    "boundary": "boundary a little off all round, no single cause",
    "fine": "at least 80 % with the true pose",
}
_LABELS = """doorways: r10 p17 / r10 p22, r6 p12 / r10 p22, r10 p17 / r17 p7, r6 p12 / r10 p17, r6 p11 / r10 p22,
 r6 p12 / r10 p16, r10 p22 / r17 p7, r10 p16 / r10 p22, r6 p10 / r10 p17, r19 p27 / r19 p28, r10 p17 / r12 p3, r9 p6 / r10 p22,
 r9 p6 / r10 p17, r9 p5 / r10 p17, r9 p4 / r10 p17, r9 p5 / r10 p22, r9 p4 / r10 p22
merge: r10 p22 / r17 p8, r10 p17 / r17 p8, r6 p11 / r17 p8, r6 p10 / r17 p8, r10 p16 / r17 p8, r10 p22 / r12 p3, r6 p10 / r10 p22,
 r9 p2 / r10 p17, r6 p12 / r17 p8, r9 p2 / r10 p22, r10 p16 / r12 p3, r6 p11 / r10 p17
wedges: r10 p16 / r10 p17, r9 p4 / r17 p8, r9 p6 / r17 p8, r9 p2 / r9 p4, r9 p4 / r9 p5, r9 p4 / r12 p3, r9 p4 / r17 p7
windows: r7 p18 / r7 p19, r1 p14 / r1 p15, r6 p10 / r6 p11, r12 p3 / r17 p7, r9 p2 / r9 p5, r9 p5 / r12 p3
mirror: r11 p24 / r11 p25
sun: r9 p2 / r17 p8, r12 p3 / r17 p8, r9 p2 / r9 p6, r9 p2 / r12 p3, r17 p7 / r17 p8, r9 p2 / r10 p16
cabinets: r6 p11 / r6 p12
boundary: r9 p6 / r10 p16, r6 p10 / r10 p16, r6 p12 / r9 p6, r9 p5 / r10 p16, r6 p10 / r6 p12, r9 p2 / r17 p7, r6 p11 / r10 p16,
 r9 p6 / r17 p7, r6 p12 / r17 p7, r6 p10 / r17 p7, r6 p10 / r9 p4, r9 p5 / r17 p8, r6 p10 / r9 p2, r6 p10 / r12 p3, r9 p6 / r12 p3,
 r10 p16 / r17 p7"""
LOOKED_TOUR = "zind_sample_000"  # the tour LOOKED describes
LOOKED: Dict[str, str] = {pair.strip(): cause for line in _LABELS.replace("\n ", " ").splitlines()
                          for cause, pairs in [line.split(":", 1)] for pair in pairs.split(",")}


def _shape(poly) -> Polygon:
    s = metrics.to_shape(np.asarray(poly, np.float64).reshape(-1, 2)) if len(np.asarray(poly).reshape(-1, 2)) >= 3 else None
    return Polygon() if s is None else s


def shadow(camera: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> Polygon:
    """The region seen from ``camera`` through the segment p0-p1 (beyond it), as far as SHADOW_REACH."""
    d0, d1 = p0 - camera, p1 - camera
    if abs(d0[0] * d1[1] - d0[1] * d1[0]) < 1e-9:  # seen edge-on: it shows nothing behind it
        return Polygon()
    far0 = camera + d0 / max(np.linalg.norm(d0), 1e-9) * SHADOW_REACH
    far1 = camera + d1 / max(np.linalg.norm(d1), 1e-9) * SHADOW_REACH
    return Polygon([p0, p1, far1, far0]).buffer(0)


def thin_part(truth: Polygon, r: float) -> Polygon:
    """What a morphological opening by ``r`` removes from ``truth``: parts narrower than about 2 r."""
    if truth.is_empty:
        return Polygon()
    return truth.difference(truth.buffer(-r, join_style=2).buffer(r, join_style=2))


def lost_parts(pred, truth, room, cameras: Sequence[np.ndarray], items: Mapping[str, list], half_extent: float,
               metres_per_unit: float, seen_by_a) -> Dict[str, float]:
    """The lost IoU of one prediction split into PARTS (they sum to 1 - IoU), and ``iou`` itself."""
    p, t = _shape(pred), _shape(truth)
    c = _shape(room) if room is not None else t
    union = p.union(t).area
    out = {k: 0.0 for k in PARTS}
    if union <= 0:
        return {**out, "iou": 0.0}
    out["iou"] = p.intersection(t).area / union
    excess = p.difference(t)
    rest = excess.difference(c)
    out["unseen floor of the room"] = excess.intersection(c).area / union
    for name, kind in (("through doors", "doors"), ("through openings", "openings"), ("beyond windows", "windows")):
        seen = unary_union([shadow(cam, e0, e1) for cam in cameras for e0, e1, _ in items.get(kind, [])] or [Polygon()])
        part = rest.intersection(seen)
        out[name] = part.area / union
        rest = rest.difference(seen)
    out["beyond walls"] = rest.area / union
    missed = t.difference(p)
    e = half_extent
    outside = missed.difference(box(-e, -e, e, e))
    out["outside the top-down view"] = outside.area / union
    inside = missed.difference(outside)
    thin = inside.intersection(thin_part(t, THIN_M / metres_per_unit))
    out["thin wedges"] = thin.area / union
    other = inside.difference(thin)
    only_b = other.difference(_shape(seen_by_a))
    out["missed, only B sees it"] = only_b.area / union
    out["missed, A sees it"] = other.difference(only_b).area / union
    return out


def diagnose(eval_dir: Path, data: Path, half_extent: float = DEFAULT_HALF_EXTENT) -> List[Dict[str, object]]:
    """One row per pair of the evaluation: ids, IoUs, lost parts with the true and the noisy pose, split part."""
    results = json.loads((eval_dir / "results.json").read_text())
    lay_file = eval_dir / "layouts.json"
    if not lay_file.is_file():
        raise FileNotFoundError(f"{lay_file} not found: run psmnet-eval with --pictures N (N >= 1) to write it")
    layouts = {r["id"]: r for r in json.loads(lay_file.read_text())}
    pairs = index_tours(tour_dirs(data)).pairs
    by_id = {p.id: p for p in pairs}
    part_of = {pairs[i].id: part for part, idx in split_pairs(pairs).items() for i in idx}
    rows = []
    for r in results["per_pair"]:
        pid = r["id"]
        if pid not in by_id or pid not in layouts:
            raise ValueError(f"pair {pid} of {eval_dir} is not a pair of {data} with saved layouts: wrong --data?")
        pair, lay = by_id[pid], layouts[pid]
        items = pair_wall_items(pair)
        room = complete_layout(pair)
        truth = np.asarray(lay["joint"])
        cams = [np.zeros(2), np.asarray(lay["pose_true"], np.float64)[:2]]
        mpu = float(r["camera_height_m"])
        seen_by_a = pair_geometry(pair)["layout_anchor"]
        known = lost_parts(lay["psmnet/gt"], truth, room, cams, items, half_extent, mpu, seen_by_a)
        noisy = lost_parts(lay["psmnet/noisy"], truth, room, cams, items, half_extent, mpu, seen_by_a)
        for name, mine in (("gt", known["iou"]), ("noisy", noisy["iou"])):
            theirs = float(r[f"psmnet/{name}/mostly_manhattan/iou"])
            if abs(mine - theirs) > 1e-6:
                raise ValueError(f"pair {pid}: IoU {mine:.6f} here against {theirs:.6f} in results.json ({name} pose)")
        rows.append({"id": pid, "part": part_of[pid], "overlap": float(r["overlap"]), "known": known, "noisy": noisy,
                     "pose": known["iou"] - noisy["iou"], "cause": cause_of(pid, known["iou"]), "camera_height_m": mpu,
                     "room": room, "items": items, "layouts": lay})
    ids = {short_id(r["id"]) for r in rows if r["id"].startswith(LOOKED_TOUR + "_")}
    if ids and len(rows) == len(pairs) and set(LOOKED) - ids:  # the whole sample tour: every label names a pair
        raise ValueError(f"LOOKED names pairs the tour does not have: {sorted(set(LOOKED) - ids)}")
    return rows


def cause_of(pid: str, iou_true_pose: float) -> str:
    """The looked-at cause of a pair of the sample tour (LOOKED; "fine" when unlisted and at 80 % or more with the
    true pose); "" for a pair not looked at (other tours)."""
    if not pid.startswith(LOOKED_TOUR + "_"):
        return "fine" if iou_true_pose >= 0.8 else ""
    cause = LOOKED.get(short_id(pid), "fine" if iou_true_pose >= 0.8 else "")
    if cause and cause not in CAUSES:
        raise ValueError(f"LOOKED: unknown cause {cause!r} for {short_id(pid)}")
    return cause


def primary(parts: Mapping[str, float]) -> str:
    return max(PARTS, key=lambda k: parts[k])


def short_id(pid: str) -> str:
    """floor_01_partial_room_10_pano_17_floor_01_partial_room_10_pano_22 -> r10 p17 / r10 p22."""
    bits = pid.split("_floor_")[1:]
    out = []
    for b in bits:
        t = b.split("_")
        out.append(f"r{int(t[3])} p{int(t[5])}")
    return " / ".join(out) if out else pid


def summary_markdown(rows: Sequence[Mapping[str, object]]) -> str:
    n = len(rows)
    lost_t = sum(1.0 - r["known"]["iou"] for r in rows)
    lost_n = sum(1.0 - r["noisy"]["iou"] for r in rows)
    pose = sum(r["pose"] for r in rows)
    lines = [f"{n} pairs; mean 2D IoU with the true pose {100 * (1 - lost_t / n):.2f} %, with the noisy pose "
             f"{100 * (1 - lost_n / n):.2f} %; lost IoU (mean of 1 - IoU) {100 * lost_t / n:.2f} and {100 * lost_n / n:.2f} points.",
             "", "| failure kind (measured) | lost IoU, true pose: points (share) | lost IoU, noisy pose: points (share) | pairs where it is the largest part (true pose) |",
             "|---|---|---|---|"]
    for k in PARTS:
        t = sum(r["known"][k] for r in rows)
        lines.append(f"| {k} | {100 * t / n:.2f} ({100 * t / lost_t:.0f} %) | {100 * t / n:.2f} ({100 * t / lost_n:.0f} %) | "
                     f"{sum(1 for r in rows if primary(r['known']) == k)} |")
    lines.append(f"| pose error (IoU true - noisy pose) | - | {100 * pose / n:.2f} ({100 * pose / lost_n:.0f} %) | - |")
    lines.append(f"| all | {100 * lost_t / n:.2f} (100 %) | {100 * lost_n / n:.2f} (100 %) | {n} |")
    looked = [r for r in rows if r["cause"]]
    if looked:
        lines += ["", f"By the cause the pictures show ({len(looked)} of {n} pairs with a cause; lost IoU summed over the "
                  "pairs of each cause, as points of the tour's mean and as a share of all the lost IoU):", "",
                  "| cause (looked at) | pairs | lost IoU, true pose: points (share) | lost IoU, noisy pose: points (share) |",
                  "|---|---|---|---|"]
        for c, text in CAUSES.items():
            rs = [r for r in looked if r["cause"] == c]
            if not rs:
                continue
            t = sum(1.0 - r["known"]["iou"] for r in rs)
            u = sum(1.0 - r["noisy"]["iou"] for r in rs)
            lines.append(f"| {text} | {len(rs)} | {100 * t / n:.2f} ({100 * t / lost_t:.0f} %) | {100 * u / n:.2f} ({100 * u / lost_n:.0f} %) |")
        rest = [r for r in rows if not r["cause"]]
        if rest:
            t = sum(1.0 - r["known"]["iou"] for r in rest)
            u = sum(1.0 - r["noisy"]["iou"] for r in rest)
            lines.append(f"| not looked at | {len(rest)} | {100 * t / n:.2f} ({100 * t / lost_t:.0f} %) | {100 * u / n:.2f} ({100 * u / lost_n:.0f} %) |")
    return "\n".join(lines)


def parts_markdown(rows: Sequence[Mapping[str, object]]) -> str:
    """IoU with each pose by split part and the whole tour, from the same per-pair figures."""
    lines = ["| part | pairs | PSMNet, true pose, IoU % | PSMNet, noisy pose, IoU % |", "|---|---|---|---|"]
    for part in ("select", "report", "across", "whole tour"):
        rs = [r for r in rows if part == "whole tour" or r["part"] == part]
        if rs:
            lines.append(f"| {part} | {len(rs)} | {100 * np.mean([r['known']['iou'] for r in rs]):.2f} | "
                         f"{100 * np.mean([r['noisy']['iou'] for r in rs]):.2f} |")
    return "\n".join(lines)


def pairs_markdown(rows: Sequence[Mapping[str, object]]) -> str:
    head = ["pair (room, pano)", "part", "IoU true / noisy %", "pose part"] + list(PARTS) + ["largest part", "cause seen"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in sorted(rows, key=lambda r: r["noisy"]["iou"]):
        k = r["known"]
        cells = [short_id(r["id"]), r["part"], f"{100 * k['iou']:.0f} / {100 * r['noisy']['iou']:.0f}", f"{100 * r['pose']:.0f}"]
        cells += [f"{100 * k[p]:.0f}" for p in PARTS] + [primary(k), r["cause"] or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---- the committed picture: top-down only (the tour's panoramas stay out of the repository) --------

COLOURS = {"truth": (30, 170, 30), "known": (40, 90, 230), "noisy": (220, 30, 200), "room": (120, 120, 120),
           "doors": (150, 75, 0), "windows": (0, 180, 230), "openings": (240, 180, 0), "reach": (190, 190, 190)}


def tile(row: Mapping[str, object], size: int, half_extent: float) -> np.ndarray:
    """One pair from above, in metres: complete room (grey), A's top-down view (light grey), truth, PSMNet's
    layouts with the true and the noisy pose, doors, windows and openings, cameras A and B."""
    lay, h = row["layouts"], float(row["camera_height_m"])
    polys = {"truth": np.asarray(lay["joint"]), "known": np.asarray(lay["psmnet/gt"]).reshape(-1, 2),
             "noisy": np.asarray(lay["psmnet/noisy"]).reshape(-1, 2)}
    room = row["room"] if row["room"] is not None else polys["truth"]
    pts = np.concatenate([room] + [p for p in polys.values() if len(p)]) * h
    lo, hi = pts.min(0), pts.max(0)
    centre, span = 0.5 * (lo + hi), max(float((hi - lo).max()), 2.0) * 1.1
    scale = size / span

    def px(p) -> np.ndarray:
        p = np.asarray(p, np.float64).reshape(-1, 2) * h
        return np.round(np.stack([size / 2 - (p[:, 1] - centre[1]) * scale, size / 2 - (p[:, 0] - centre[0]) * scale], -1) * 16).astype(np.int32)

    img = np.full((size, size, 3), 255, np.uint8)
    e = half_extent
    cv2.polylines(img, [px([[e, e], [-e, e], [-e, -e], [e, -e]])], True, COLOURS["reach"], 1, cv2.LINE_AA, 4)
    cv2.polylines(img, [px(room)], True, COLOURS["room"], 1, cv2.LINE_AA, 4)
    for kind in ("doors", "openings", "windows"):
        for p0, p1, _ in row["items"][kind]:
            cv2.polylines(img, [px([p0, p1])], False, COLOURS[kind], 5, cv2.LINE_AA, 4)
    for key in ("truth", "known", "noisy"):
        if len(polys[key]) >= 3:
            cv2.polylines(img, [px(polys[key])], True, COLOURS[key], 2, cv2.LINE_AA, 4)
    for name, cam in (("A", np.zeros(3)), ("B", np.asarray(lay["pose_true"], np.float64))):
        c = px(cam[:2])[0] / 16.0
        cv2.circle(img, (int(c[0]), int(c[1])), 4, (0, 0, 0), -1, cv2.LINE_AA)
        cv2.putText(img, name, (int(c[0]) + 5, int(c[1]) - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    k = row["known"]
    text = [f"{short_id(row['id'])}  ({row['part']})", f"IoU true {100 * k['iou']:.0f}%  noisy {100 * row['noisy']['iou']:.0f}%",
            f"largest: {primary(k)}" + (f"; seen: {row['cause']}" if row["cause"] else "")]
    width = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.48, 1)[0][0] for t in text) + 10
    panel = img.copy()
    cv2.rectangle(panel, (2, 2), (min(size - 2, width), 8 + 18 * len(text)), (255, 255, 255), -1)
    img[:] = cv2.addWeighted(panel, 0.8, img, 0.2, 0.0)  # the text stays readable over the drawing
    for j, t in enumerate(text):
        cv2.putText(img, t, (6, 18 + 18 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.48, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (size - 10 - int(scale), size - 12), (size - 10, size - 12), (0, 0, 0), 2)
    cv2.putText(img, "1 m", (size - 10 - int(scale), size - 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (0, 0), (size - 1, size - 1), (200, 200, 200), 1)
    return img


def sheet(rows: Sequence[Mapping[str, object]], n: int, cols: int = 4, size: int = 360,
          half_extent: float = DEFAULT_HALF_EXTENT) -> np.ndarray:
    """The ``n`` pairs worst with the noisy pose, as tiles, with a legend strip on top."""
    picks = sorted(rows, key=lambda r: r["noisy"]["iou"])[:n]
    tiles = [tile(r, size, half_extent) for r in picks]
    while len(tiles) % cols:
        tiles.append(np.full((size, size, 3), 255, np.uint8))
    grid = np.concatenate([np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)], 0)
    legend = np.full((34, grid.shape[1], 3), 255, np.uint8)
    x = 8
    for name, key in (("truth (joint visible layout)", "truth"), ("PSMNet, true pose", "known"), ("PSMNet, noisy pose", "noisy"),
                      ("complete room", "room"), ("door", "doors"), ("opening", "openings"), ("window", "windows"),
                      ("A's top-down view", "reach")):
        cv2.line(legend, (x, 17), (x + 26, 17), COLOURS[key], 4, cv2.LINE_AA)
        cv2.putText(legend, name, (x + 32, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x += 40 + cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0]
    return np.concatenate([legend, grid], 0)


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--eval", required=True, type=Path, help="psmnet-eval output folder (results.json, layouts.json)")
    ap.add_argument("--data", required=True, type=Path, help="the ZInD tour it evaluated")
    ap.add_argument("--picture", type=Path, help="write a top-down sheet of the worst pairs (PNG) here")
    ap.add_argument("--picture-pairs", type=int, default=12)
    ap.add_argument("--pairs-table", action="store_true", help="also print the per-pair table")
    args = ap.parse_args(argv)
    try:
        rows = diagnose(args.eval, args.data)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        print(f"diagnose_real: {exc}", file=sys.stderr)
        return 2
    print(summary_markdown(rows))
    print()
    print(parts_markdown(rows))
    if args.pairs_table:
        print()
        print(pairs_markdown(rows))
    if args.picture:
        write_png(args.picture, sheet(rows, args.picture_pairs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
