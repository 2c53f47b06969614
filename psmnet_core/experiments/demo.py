"""Geometry demo: a panorama pair, its true relative pose, layouts drawn on the panoramas, E2P and CP2 views.

    python -m psmnet_core.experiments.demo [--zind TOUR_DIR] [--pair A B] [--out out/demo] [--width 1024] [--size 512] [--fov 160]

With a ZInD tour folder (default: the shared sample tour next to the repository) it takes two panoramas
of one complete room; without one it renders a pair of a textured box room analytically. It writes
``pano_a.png`` and ``pano_b.png`` (both visible layouts drawn on each panorama: floor and ceiling lines)
and ``topdown.png`` (E2P of A, CP2 of B through the true pose, and their blend, with the layouts and
cameras). If the top-down views line up, the frames, the pose and the projections agree.
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch

from psmnet_core.datasets import toy
from psmnet_core.geometry import TopDownGrid
from psmnet_core.geometry import equirect as E
from psmnet_core.geometry import pose2d as P
from psmnet_core.geometry import projections as PR
from psmnet_core.geometry import zind_frames as Z
from psmnet_core.viz import draw_layout_on_pano, label, write_png

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_ZIND = (REPO_ROOT / ".." / "shared" / "data" / "zind_sample_000").resolve()

COLOUR_A = (40, 220, 60)  # RGB
COLOUR_B = (255, 140, 0)


@dataclass
class DemoPair:
    """Two panoramas (RGB uint8, W = 2H) with the pose of B in A and both visible layouts, camera-height units."""

    name_a: str
    name_b: str
    image_a: np.ndarray
    image_b: np.ndarray
    pose: np.ndarray  # (x, y, yaw) of B in A
    layout_a: np.ndarray  # A's visible layout in A's frame
    layout_b: np.ndarray  # B's visible layout in B's frame
    ceiling_a: float  # floor-to-ceiling height in A's camera heights
    ceiling_b: float
    metres_per_unit: Optional[float]
    source: str


# ---------------------------------------------------------------------------------------------- inputs


def _read_rgb(path: Path, width: int) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read panorama {path}")
    h, w = img.shape[:2]
    E.check_equirect_shape(w, h, str(path))
    if w != width:
        img = cv2.resize(img, (width, width // 2), interpolation=cv2.INTER_AREA if w > width else cv2.INTER_LINEAR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _visible_iou(a: dict, b: dict) -> float:
    from shapely.geometry import Polygon

    pose = Z.zind_relative_pose(a["floor_plan_transformation"], b["floor_plan_transformation"])
    pa = Polygon(Z.zind_local_to_pano(np.asarray(a["layout_visible"]["vertices"]))).buffer(0)
    pb = Polygon(P.apply(pose, Z.zind_local_to_pano(np.asarray(b["layout_visible"]["vertices"])))).buffer(0)
    union = pa.union(pb).area
    return pa.intersection(pb).area / union if union > 0 else 0.0


def load_zind_pair(tour: Path, width: int, pair: Optional[Sequence[str]] = None) -> DemoPair:
    """Two panoramas of one complete room of a ZInD tour; ``pair`` names them ("partial_room_06/pano_12").

    Without ``pair`` it takes, among pairs whose cameras stand at least 1.5 camera heights apart, the one
    with the largest spatial overlap of medium size (IoU of the visible layouts in 0.5..0.9, the paper's
    Overlap-Medium), so the two views share floor and still differ; failing that, the most overlapping pair.
    """
    path = tour / "zind_data.json"
    data = json.loads(path.read_text())
    scales = data.get("scale_meters_per_coordinate", {})
    candidates: List[Tuple[float, float, str, dict, str, dict, str]] = []
    by_name = {}
    for floor, rooms in data.get("merger", {}).items():
        for complete, partials in rooms.items():
            panos = [(f"{partial}/{key}", pano) for partial, pp in partials.items() for key, pano in pp.items()]
            for name, pano in panos:
                by_name[name] = (pano, floor)
            with_layout = [(n, p) for n, p in panos if "layout_visible" in p]
            for (na, a), (nb, b) in itertools.combinations(with_layout, 2):
                pose = Z.zind_relative_pose(a["floor_plan_transformation"], b["floor_plan_transformation"])
                candidates.append((_visible_iou(a, b), math.hypot(pose[0], pose[1]), na, a, nb, b, floor))
    if pair:
        missing = [n for n in pair if n not in by_name]
        if missing:
            raise ValueError(f"{path}: no panorama named {missing} (names look like {next(iter(by_name), '?')})")
        (a, floor), (b, _) = by_name[pair[0]], by_name[pair[1]]
        na, nb = pair
        for n, p in ((na, a), (nb, b)):
            if "layout_visible" not in p:
                raise ValueError(f"{path}: panorama {n} has no layout_visible")
    else:
        if not candidates:
            raise ValueError(f"{path}: no two panoramas of one complete room both have layout_visible")
        medium = [c for c in candidates if 0.5 <= c[0] <= 0.9 and c[1] >= 1.5]
        _, _, na, a, nb, b, floor = max(medium or candidates, key=lambda c: c[0])
    ta, tb = a["floor_plan_transformation"], b["floor_plan_transformation"]
    return DemoPair(
        name_a=na,
        name_b=nb,
        image_a=_read_rgb(tour / a["image_path"], width),
        image_b=_read_rgb(tour / b["image_path"], width),
        pose=Z.zind_relative_pose(ta, tb),
        layout_a=Z.zind_local_to_pano(np.asarray(a["layout_visible"]["vertices"])),
        layout_b=Z.zind_local_to_pano(np.asarray(b["layout_visible"]["vertices"])),
        ceiling_a=float(a["ceiling_height"]),
        ceiling_b=float(b["ceiling_height"]),
        metres_per_unit=Z.metres_per_unit(ta, scales.get(floor)),
        source=f"ZInD tour {tour}",
    )


def _floor_texture_rgb(xy: np.ndarray) -> np.ndarray:
    """A smooth colourful floor pattern (..., 3) in [0, 1] at floor points in camera heights."""
    x, y = xy[..., 0], xy[..., 1]
    r = 0.55 + 0.25 * np.sin(2.1 * x + 0.7 * y) + 0.15 * np.sin(3.7 * x - 2.3 * y + 2.0)
    g = 0.50 + 0.25 * np.sin(-1.3 * x + 2.9 * y + 1.0) + 0.12 * np.sin(0.4 * x - 5.6 * y)
    b = 0.45 + 0.2 * np.sin(5.1 * x + 2.6 * y + 4.0) + 0.2 * np.sin(1.1 * x + 1.7 * y)
    return np.clip(np.stack([r, g, b], -1), 0.0, 1.0)


def _demo_shade(rays: toy.BoxRoomRays, ceiling: float) -> np.ndarray:
    """Smooth colourful floor, white ceiling, softly striped walls (RGB in [0, 1])."""
    floor_xy = rays.floor_xy
    floor_rgb = _floor_texture_rgb(np.where(np.isfinite(floor_xy), floor_xy, 0.0))
    z_wall = np.clip(rays.wall_z, 0.0, ceiling)
    stripes = 0.5 + 0.5 * np.cos(rays.phi * 12.0)
    wall_rgb = np.stack([0.75 + 0.1 * stripes, 0.72 + 0.05 * z_wall / ceiling, 0.65 + 0.0 * z_wall], -1)
    ceil_rgb = np.full(rays.eps.shape + (3,), 0.93)
    return np.where(rays.floor[..., None], floor_rgb, np.where(rays.ceiling[..., None], ceil_rgb, wall_rgb))


def render_box_room(height: int, pose: np.ndarray, box, ceiling: float, supersample: int = 2) -> np.ndarray:
    """Equirectangular RGB (H, 2H) uint8 of a box room (world frame, camera heights) from a camera at ``pose``."""
    rgb = toy.render_box_room(box, pose, height, ceiling, lambda rays: _demo_shade(rays, ceiling),
                              supersample=supersample)
    return toy.to_uint8(rgb)


def synthetic_pair(width: int) -> DemoPair:
    """A box room 6 x 4 camera heights rendered from two cameras, for when no ZInD tour is at hand."""
    box = (-2.5, 3.5, -1.8, 2.2)  # x0, x1, y0, y1 in A's frame
    ceiling = 1.8
    pose = np.array([1.4, -0.6, math.radians(35.0)])
    room = np.array([[box[0], box[2]], [box[1], box[2]], [box[1], box[3]], [box[0], box[3]]])
    return DemoPair(
        name_a="synthetic_a",
        name_b="synthetic_b",
        image_a=render_box_room(width // 2, np.zeros(3), box, ceiling),
        image_b=render_box_room(width // 2, pose, box, ceiling),
        pose=pose,
        layout_a=room,  # a convex room is seen whole from inside
        layout_b=P.apply_inverse(pose, room),
        ceiling_a=ceiling,
        ceiling_b=ceiling,
        metres_per_unit=None,
        source="analytic box room",
    )


# --------------------------------------------------------------------------------------------- drawing


def draw_layout(img: np.ndarray, poly: np.ndarray, ceiling: float, colour, thickness: int = 2) -> np.ndarray:
    """Floor and ceiling outline of a layout (this pano's frame, camera heights) on an equirect image."""
    return draw_layout_on_pano(img, poly, camera_height=1.0, ceiling_height=ceiling, color=colour, thickness=thickness)


def _draw_topdown_overlay(view: np.ndarray, grid: TopDownGrid, layouts, pose: np.ndarray) -> np.ndarray:
    out = view.copy()
    shift = 4
    for poly, colour in layouts:
        r, c = grid.floor_to_pixel(np.asarray(poly, dtype=np.float64))
        pts = np.round(np.stack([c, r], -1) * (1 << shift)).astype(np.int32)
        cv2.polylines(out, [pts], True, colour, 2, cv2.LINE_AA, shift)
    # cameras: a dot and an arrow along each camera's forward (+x) axis
    for cam, colour in ((np.zeros(3), COLOUR_A), (pose, COLOUR_B)):
        tip = P.apply(cam, np.array([[0.6, 0.0]]))[0]
        (r0, c0), (r1, c1) = (grid.floor_to_pixel(np.asarray(p)) for p in (cam[:2], tip))
        cv2.circle(out, (int(round(c0)), int(round(r0))), 5, colour, -1, cv2.LINE_AA)
        cv2.arrowedLine(out, (int(round(c0)), int(round(r0))), (int(round(c1)), int(round(r1))), colour, 2,
                        cv2.LINE_AA, tipLength=0.3)
    return out


def _to_tensor(rgb: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(rgb, dtype=torch.float32).permute(2, 0, 1)[None] / 255.0


def _to_image(t: torch.Tensor) -> np.ndarray:
    return (t[0].permute(1, 2, 0).clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)


def topdown_views(pair: DemoPair, grid: TopDownGrid, pose: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
    """E2P of A and CP2 of B (through ``pose``, default the true one) as (S, S, 3) uint8 RGB images."""
    pose = pair.pose if pose is None else pose
    with torch.no_grad():
        top_a = PR.e2p(_to_tensor(pair.image_a), grid)
        top_b = PR.cp2(_to_tensor(pair.image_b), torch.as_tensor(pose, dtype=torch.float32)[None], grid)
    return _to_image(top_a), _to_image(top_b)


def floor_agreement(pair: DemoPair, grid: TopDownGrid) -> dict:
    """Mean |E2P(A) - CP2(B)| (RGB in [0, 1]) on the floor both cameras see, for the true and perturbed poses.

    The true pose should agree clearly better than one off by 0.3 camera heights or 10 degrees.
    """
    shared = grid.rasterize(pair.layout_a) & grid.rasterize(P.apply(pair.pose, pair.layout_b))
    out = {"pixels": int(shared.sum())}
    if not shared.any():
        return out
    for name, off in (("true pose", (0.0, 0.0, 0.0)), ("x + 0.3", (0.3, 0.0, 0.0)),
                      ("yaw + 10 deg", (0.0, 0.0, math.radians(10.0)))):
        top_a, top_b = topdown_views(pair, grid, pair.pose + np.asarray(off))
        diff = np.abs(top_a.astype(np.float32) - top_b.astype(np.float32)).mean(-1) / 255.0
        out[name] = float(diff[shared].mean())
    return out


# ------------------------------------------------------------------------------------------------ main



def run(pair: DemoPair, out_dir: Path, grid: TopDownGrid) -> List[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    layout_b_in_a = P.apply(pair.pose, pair.layout_b)
    layout_a_in_b = P.apply_inverse(pair.pose, pair.layout_a)

    pano_a = draw_layout(pair.image_a, layout_b_in_a, pair.ceiling_a, COLOUR_B)
    pano_a = draw_layout(pano_a, pair.layout_a, pair.ceiling_a, COLOUR_A)
    label(pano_a, f"A = {pair.name_a}: A's visible layout (green), B's in A's frame (orange)")
    pano_b = draw_layout(pair.image_b, layout_a_in_b, pair.ceiling_b, COLOUR_A)
    pano_b = draw_layout(pano_b, pair.layout_b, pair.ceiling_b, COLOUR_B)
    label(pano_b, f"B = {pair.name_b}: B's visible layout (orange), A's in B's frame (green)")

    top_a, top_b = topdown_views(pair, grid)
    blend = ((top_a.astype(np.float32) + top_b.astype(np.float32)) / 2.0 + 0.5).astype(np.uint8)
    layouts = [(pair.layout_a, COLOUR_A), (layout_b_in_a, COLOUR_B)]
    panels = [_draw_topdown_overlay(v, grid, layouts, pair.pose) for v in (top_a, top_b, blend)]
    for panel, text in zip(panels, ("E2P(A)", "CP2(B, true pose)", "blend")):
        label(panel, text)
    sep = np.full((grid.size, 6, 3), 255, np.uint8)
    topdown = np.concatenate([panels[0], sep, panels[1], sep, panels[2]], 1)

    written = []
    for name, img in (("pano_a.png", pano_a), ("pano_b.png", pano_b), ("topdown.png", topdown)):
        path = out_dir / name
        write_png(path, img)
        written.append(path)
    return written


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m psmnet_core.experiments.demo", description="Geometry demo on a panorama pair: layouts "
                                 "drawn on the panoramas, E2P of A and CP2 of B through the true pose.")
    ap.add_argument("--zind", type=Path, default=DEFAULT_ZIND,
                    help="ZInD tour folder (with zind_data.json); default: the shared sample tour")
    ap.add_argument("--pair", nargs=2, metavar=("A", "B"),
                    help="panorama names in the tour, e.g. partial_room_06/pano_12 partial_room_06/pano_11")
    ap.add_argument("--synthetic", action="store_true", help="use the analytic box room even if a tour exists")
    ap.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo/)")
    ap.add_argument("--width", type=int, default=1024, help="panorama width to work at (height = width / 2)")
    ap.add_argument("--size", type=int, default=512, help="top-down view size in pixels")
    ap.add_argument("--fov", type=float, default=160.0, help="top-down field of view in degrees")
    args = ap.parse_args(argv)
    if args.width < 16 or args.width % 2:
        ap.error(f"--width must be an even number >= 16, got {args.width}")
    grid = TopDownGrid(args.size, args.fov)

    if not args.synthetic and (args.zind / "zind_data.json").is_file():
        pair = load_zind_pair(args.zind, args.width, args.pair)
    else:
        if not args.synthetic:
            print(f"[geometry-demo] no ZInD tour at {args.zind}; rendering an analytic pair instead")
        pair = synthetic_pair(args.width)

    x, y, yaw = (float(v) for v in pair.pose)
    unit = "camera heights"
    print(f"[geometry-demo] source: {pair.source}")
    print(f"[geometry-demo] pair: A = {pair.name_a}, B = {pair.name_b}")
    print(f"[geometry-demo] true pose of B in A: x = {x:.3f}, y = {y:.3f} {unit}, yaw = {math.degrees(yaw):.2f} deg")
    if pair.metres_per_unit is not None:
        m = pair.metres_per_unit
        print(f"[geometry-demo]   in metres: x = {x * m:.3f} m, y = {y * m:.3f} m (camera height {m:.3f} m)")
    # only the analytic floor is textured and lit alike from both cameras; real floors (carpet, shadows,
    # per-camera exposure) do not tell poses apart photometrically
    agree = floor_agreement(pair, grid) if pair.source.startswith("analytic") else {"pixels": 0}
    if agree["pixels"]:
        parts = ", ".join(f"{k} {v:.3f}" for k, v in agree.items() if k != "pixels")
        print(f"[geometry-demo] mean |E2P(A) - CP2(B)| on the shared floor ({agree['pixels']} px): {parts}")
    for path in run(pair, args.out, grid):
        print(f"[geometry-demo] wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
