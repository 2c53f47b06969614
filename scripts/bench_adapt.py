"""Measure psmnet-adapt: 2D IoU and pose error before and after adapting, with psmnet-eval.

    python scripts/bench_adapt.py synthetic --out runs/bench_adapt [--steps 100] [--pairs 50]
    python scripts/bench_adapt.py building --out runs/bench_adapt [--steps 100]
    python scripts/bench_adapt.py zind --out runs/bench_adapt [--steps 100] [--tour ../shared/data/zind_sample_000]

``synthetic``: adapt the shipped model on the unlabeled pairs 50..99 of the synthetic test set (their noisy
guesses, no labels) and evaluate on its pairs 0..49 (held out), before and after.
``building``: the same on a copy of the test set in one fixed look that neither the generator nor the
training produces (psmnet_core/synth/building_look.py: hues turned, tungsten light, a flat tone curve, strong
JPEG), a synthetic "building" whose truth is known; the adapted model is also evaluated on the original
test pairs 0..49 (it must stay within a point).
``zind``: the real tour's two fixed halves (psmnet_core/datasets/zind_split.py): adapt on the pairs of one
half (same room), evaluate on the other half, and the other way round; the adapted models are also
evaluated on the synthetic test set (it must stay within a point). Adapted models go under ``--out``
(keep it under runs/, which git ignores): a ZInD-adapted model is for measurement only.

Every command runs with one torch thread (OMP_NUM_THREADS=1); the summary (summary.json, summary.md)
gives the figures, the adaptation's seconds per step and the exact commands.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


class Collapsed(RuntimeError):
    """psmnet-adapt's floor-area check stopped the run (exit status 3)."""


def run(cmd: List[str], log: Path) -> float:
    """Run a command (its output to ``log``); seconds it took; exits on failure (Collapsed for status 3)."""
    t0 = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, env=ENV, cwd=REPO)
    if rc == 3:
        raise Collapsed(log.read_text().strip().splitlines()[-1])
    if rc != 0:
        sys.exit(f"{' '.join(cmd)} failed with {rc}; see {log}")
    return time.perf_counter() - t0


def figures(results: Path) -> Dict[str, float]:
    r = json.loads((results / "results.json").read_text())
    t, p = r["table1"], r["pose"]
    return {
        "iou_noisy": 100 * t["psmnet/noisy"]["iou"]["overall"]["mean"],
        "iou_true": 100 * t["psmnet/gt"]["iou"]["overall"]["mean"],
        "pose_t_m": p["noisy"]["refined_t_m"], "pose_r_deg": p["noisy"]["refined_r_deg"],
        "pairs": r["meta"]["pairs"],
    }


def _current(results: Path) -> bool:
    """An earlier evaluation is reused only when it ran the estimator as it runs now (an evaluation from
    before the yaw from wall lines was the default would compare a different refinement)."""
    if not results.is_file():
        return False
    from psmnet_core.estimator_options import EstimatorOptions

    meta = json.loads(results.read_text()).get("meta", {})
    return meta.get("yaw_from_lines") == EstimatorOptions().yaw_from_lines


def evaluate(name: str, data: str, out: Path, checkpoint: str | None, extra: List[str], commands: List[str]) -> Dict[str, float]:
    dst = out / f"eval_{name}"
    if not _current(dst / "results.json"):
        cmd = [str(BIN / "psmnet-eval"), "--data", data, "--out", str(dst), "--sweep-levels", "0", "--no-delta",
               "--threads", "1"] + (["--checkpoint", checkpoint] if checkpoint else []) + extra
        commands.append(" ".join(cmd))
        run(cmd, out / f"eval_{name}.log")
    return figures(dst)


def adapt(name: str, inp: str, out: Path, args: argparse.Namespace, extra: List[str], commands: List[str]) -> Dict:
    ck = out / f"{name}.pt"
    cmd = [str(BIN / "psmnet-adapt"), inp, "--out", str(ck), "--steps", str(args.steps), "--num-threads", "1",
           "--no-progress", "--synthetic", args.synthetic, "--resume"] + extra + shlex.split(args.adapt_args)
    commands.append(" ".join(cmd))
    seconds = run(cmd, out / f"{name}.log")
    summary = json.loads((out / f"{name}.log").read_text().strip().splitlines()[-1])
    return {"checkpoint": str(ck), "seconds": seconds, "seconds_per_step": summary["seconds_per_step"]}


def synthetic(args: argparse.Namespace, out: Path, commands: List[str]) -> Dict:
    test = Path(args.test_set)
    lines = (test / "pairs.jsonl").read_text().splitlines()
    n = args.pairs
    if len(lines) < 2 * n:
        sys.exit(f"{test} has {len(lines)} pairs; --pairs {n} needs {2 * n}")
    unlabeled = out / "synthetic_unlabeled.jsonl"
    rows = []
    for line in lines[n:2 * n]:  # the unlabeled pairs; their labels are never read
        rec = json.loads(line)
        for k in ("anchor_image", "secondary_image"):
            rec[k] = str((test / rec[k]).resolve())
        rows.append(json.dumps(rec))
    unlabeled.write_text("\n".join(rows) + "\n")
    held = ["--max-pairs", str(n)]
    before = evaluate("synthetic_before", str(test), out, None, held, commands)
    ad = adapt("synthetic_adapted", str(unlabeled), out, args, [], commands)
    after = evaluate("synthetic_after", str(test), out, ad["checkpoint"], held, commands)
    return {"adapt": ad, "before": before, "after": after}


def sheet(original: Path, look_set: Path, path: Path, pairs=("synth_02000003", "synth_02000010")) -> None:
    """Two anchors of the test set beside the same panoramas in the building's look (docs/img/building_look.jpg)."""
    import cv2
    import numpy as np

    rows = []
    for p in pairs:
        files = [f / "images" / f"{p}_anchor.jpg" for f in (original, look_set)]
        ims = [cv2.imread(str(f)) for f in files]
        if any(im is None for im in ims):  # another test set than runs/test_synth_v6: no picture, the rest goes on
            print(f"no picture of the look: {files[0]} is not in the set", file=sys.stderr)
            return
        rows.append(np.hstack([cv2.resize(im, (768, 384), interpolation=cv2.INTER_CUBIC) for im in ims]))
    cv2.imwrite(str(path), np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 85])


def building(args: argparse.Namespace, out: Path, commands: List[str]) -> Dict:
    """The synthetic protocol on a copy of the test set in one fixed look the training never saw
    (psmnet_core/synth/building_look.py), plus the adapted model on the original test pairs."""
    from psmnet_core.synth.building_look import BuildingLook, write_building

    look_set = out / "building_set"
    if not (look_set / "look.json").is_file():
        write_building(args.test_set, look_set, BuildingLook())
        commands.append(f"python -c 'from psmnet_core.synth.building_look import write_building; "
                        f"write_building(\"{args.test_set}\", \"{look_set}\")'")
    sheet(Path(args.test_set), look_set, out / "building_look.jpg")
    res = synthetic(argparse.Namespace(**{**vars(args), "test_set": str(look_set)}), out, commands)
    held = ["--max-pairs", str(args.pairs)]
    res["original_before"] = evaluate("original_before", args.test_set, out, None, held, commands)
    res["original_after"] = evaluate("original_after", args.test_set, out, res["adapt"]["checkpoint"], held, commands)
    return res


def zind(args: argparse.Namespace, out: Path, commands: List[str]) -> Dict:
    res = {}
    synth_held = ["--max-pairs", str(args.pairs)]
    res["synthetic_before"] = evaluate("synthetic_before", args.test_set, out, None, synth_held, commands)
    for half, other in (("select", "report"), ("report", "select")):
        if half not in args.halves.split(","):
            continue
        before = evaluate(f"zind_{other}_before", args.tour, out, None, ["--zind-half", other], commands)
        try:
            ad = adapt(f"zind_adapted_on_{half}", args.tour, out, args, ["--zind-half", half, "--same-room"], commands)
        except Collapsed as exc:
            res[f"adapt_on_{half}"] = {"collapsed": str(exc), "eval_on": other, "before": before}
            continue
        after = evaluate(f"zind_{other}_after_{half}", args.tour, out, ad["checkpoint"], ["--zind-half", other], commands)
        synth = evaluate(f"synthetic_after_{half}", args.test_set, out, ad["checkpoint"], synth_held, commands)
        res[f"adapt_on_{half}"] = {"adapt": ad, "eval_on": other, "before": before, "after": after,
                                   "synthetic_after": synth}
    return res


def table(res: Dict) -> str:
    rows = ["| adapted on | evaluated on | model | 2D IoU % noisy pose | 2D IoU % true pose | refined t (m) | "
            "refined rot (deg) | s/step |", "|---|---|---|---|---|---|---|---|"]

    def row(a: str, e: str, m: str, f: Dict, sps: str = "") -> None:
        rows.append(f"| {a} | {e} ({f['pairs']} pairs) | {m} | {f['iou_noisy']:.2f} | {f['iou_true']:.2f} | "
                    f"{f['pose_t_m']:.3f} | {f['pose_r_deg']:.2f} | {sps} |")

    if "before" in res:
        sps = f"{res['adapt']['seconds_per_step']:.2f}"
        where = "building 50.." if "original_before" in res else "synthetic 50.."
        held = "building 0.." if "original_before" in res else "synthetic 0.."
        row(where, held, "shipped", res["before"])
        row(where, held, "adapted", res["after"], sps)
    if "original_before" in res:
        row("building 50..", "synthetic 0.. (original look)", "shipped", res["original_before"])
        row("building 50..", "synthetic 0.. (original look)", "adapted", res["original_after"], sps)
    for k, v in res.items():
        if not k.startswith("adapt_on_"):
            continue
        half = k[len("adapt_on_"):]
        row(half, v["eval_on"], "shipped", v["before"])
        if "collapsed" in v:
            rows.append(f"| {half} | {v['eval_on']} | adapted | stopped by the floor-area check: {v['collapsed']} |")
            continue
        sps = f"{v['adapt']['seconds_per_step']:.2f}"
        row(half, v["eval_on"], "adapted", v["after"], sps)
        row(half, "synthetic test", "shipped", res["synthetic_before"])
        row(half, "synthetic test", "adapted", v["synthetic_after"], sps)
    return "\n".join(rows) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=("synthetic", "building", "zind"))
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_adapt")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--pairs", type=int, default=50, help="held-out synthetic test pairs (the first N)")
    ap.add_argument("--test-set", default=str(REPO / "runs" / "test_synth_v6"))
    ap.add_argument("--synthetic", default=str(REPO / "runs" / "cache_128_v6"),
                    help="labelled synthetic pairs mixed in (a training pair cache, or 'render')")
    ap.add_argument("--adapt-args", default="", help="more psmnet-adapt options, e.g. \"--gate-yaw-deg 3\"")
    ap.add_argument("--halves", default="select,report", help="zind: the halves to adapt on")
    ap.add_argument("--tour", default=str(REPO.parent / "shared" / "data" / "zind_sample_000"))
    args = ap.parse_args()
    out = args.out / args.mode
    out.mkdir(parents=True, exist_ok=True)
    commands: List[str] = []
    t0 = time.time()
    res = {"synthetic": synthetic, "building": building, "zind": zind}[args.mode](args, out, commands)
    load = os.getloadavg()
    summary = {"mode": args.mode, "steps": args.steps, "results": res, "commands": commands,
               "wall_s": time.time() - t0, "load_average": load}
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    md = table(res) + "\nCommands:\n\n" + "\n".join(f"    {c}" for c in commands) + "\n"
    (out / "summary.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
