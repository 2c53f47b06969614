"""A picture of the appearance randomisation (psmnet_core/datasets/appearance.py) on synthetic panoramas.

    python scripts/appearance_sheet.py --out docs/img/appearance_randomisation.jpg [--seeds 10000003 ...]

One row per synthetic pair (its anchor panorama, rendered at --width): the render as it is, then each step
alone (sun patches on the floor, blown-out highlights, camera tone, stitching seam, sensor), then all of
them as the lever's training config draws them (psmnet_core/configs/psmnet_appearance.yaml). Each step runs
with probability 1 here, with the seed of its column, so the picture is the same on every run.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from psmnet_core.atomic_io import atomic_write_bytes  # noqa: E402
from psmnet_core.datasets import appearance as L  # noqa: E402
from psmnet_core.datasets import augment as A  # noqa: E402
from psmnet_core.datasets.synthetic import synth_pair_to_record  # noqa: E402
from psmnet_core.experiments.train import load_config  # noqa: E402
from psmnet_core.synth import make_pair  # noqa: E402

LEVER_CONFIG = Path(__file__).resolve().parents[1] / "psmnet_core" / "configs" / "psmnet_appearance.yaml"
COLUMNS = ("render", "sun patches", "highlights", "camera tone", "seam", "sensor", "all (the lever's config)")


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def row(seed: int, width: int) -> np.ndarray:
    rec = synth_pair_to_record(make_pair(seed, width=width))
    img = rec.anchor_rgb.astype(np.float32) / 255.0
    g = lambda k: np.random.default_rng([seed, k])  # noqa: E731
    steps = [img, L.sun_patches(img, rec.layout_anchor, g(1)), L.blown_highlights(img, g(2)),
             L.camera_tone(img, g(3)), L.stitch_seam(img, g(4)), L.sensor(img, g(5))]
    # the lever's own augmentations, without the geometric ones so that the column shows the same view
    lever = A.AugmentConfig.from_dict(load_config(LEVER_CONFIG)["augment"])
    cfg = dataclasses.replace(lever, swap_probability=0.0, mirror_probability=0.0, roll_anchor=False,
                              roll_secondary=False)
    tiles = [(np.clip(s, 0, 1) * 255 + 0.5).astype(np.uint8) for s in steps]
    tiles.append(A.augment_record(rec, cfg, g(6)).anchor_rgb)
    return np.concatenate([_label(t, c) for t, c in zip(tiles, COLUMNS)], 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="picture to write (.png or .jpg)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[10_000_003, 10_000_011, 10_000_017, 10_000_042])
    ap.add_argument("--width", type=int, default=384, help="panorama width in pixels (even)")
    args = ap.parse_args(argv)
    sheet = np.concatenate([row(s, args.width) for s in args.seeds], 0)
    ok, buf = cv2.imencode(args.out.suffix or ".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if not ok:
        raise SystemExit(f"could not encode {args.out}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out, buf.tobytes())
    print(f"wrote {args.out} ({sheet.shape[1]} x {sheet.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
