"""Synthetic multi-room tours with exact ground truth, from the scene generator (docs/floorplan.md).

One connected space of several rooms: an outer rectangle split into rectangular rooms (binary space
partition), rooms joined along shared walls by doors (0.8-1.0 m, a header above) or wide openings
(1.2-2.5 m, a header or none), every room reachable (a random spanning tree of the shared walls, plus
now and then a door that closes a loop). The space is one :class:`synth.scene.Scene`: its footprint
is the union of the rooms, the walls between rooms are its partitions (full-height walls, cut at the
gaps), the headers its lintels; decor, furniture, lights and the look come from the synth package's
own functions, and the panoramas from its renderer (``render.render_linear``, ``camera.develop``).

Cameras: N of them, at least one per room, the rest by room area, at least ``min_camera_distance``
apart in the free space (clear of walls and furniture, inside their room); capture order walks the
rooms depth first through their doors and, inside a room, goes to the nearest camera not yet taken.
Guesses come from :func:`tour.drift_poses` (the one owner of drift).

Writes DIR/tour.jsonl (CONVENTIONS 8: ``pose_guess``, ``pose_true``, ``room_true`` with the room's true
polygon, map frame = the space's frame, metres) and DIR/images/pano_NN.jpg, each file atomically, so
``psmnet-floorplan DIR/tour.jsonl`` reads it. Every draw comes from ``numpy.random.Generator([seed, k])``:
the same arguments give the same tour, byte for byte.

    python -m psmnet_core.floorplan.synth_tour --out DIR --cameras 12 --rooms 4 --seed 0 [--width 512]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon, box
from shapely.ops import unary_union

from .. import cli_io
from ..atomic_io import atomic_write_bytes, atomic_write_text
from ..synth.config import SynthConfig
from ..synth.footprints import Footprint, _clean
from ..synth.scene import Scene, _add_openings, _lights, _place_furniture, _sample_decor, _sample_points
from .tour import DriftModel, Tour, TourPano, drift_poses

MIN_CAMERAS, MAX_CAMERAS = 5, 25
MIN_ROOMS, MAX_ROOMS = 1, 8
TOUR_FILE, IMAGE_DIR = "tour.jsonl", "images"
DOOR, OPENING = "door", "opening"


@dataclass
class Connection:
    """A gap in the wall between rooms ``a`` and ``b``: its two ends (2, 2), metres, and its kind."""

    a: int
    b: int
    ends: np.ndarray
    kind: str  # DOOR or OPENING
    header: Optional[float]  # bottom of the header above it, metres above the floor; None: open to the ceiling


@dataclass
class TourGeometry:
    """Everything of a synthetic tour but pixels. Poses are (x, y, yaw) of the pano frame in the space's frame."""

    seed: int
    scene: Scene
    rooms: List[Polygon]  # the true rooms, CCW
    connections: List[Connection]
    poses_true: np.ndarray  # (N, 3) in capture order
    camera_rooms: np.ndarray  # (N,) the room index of each camera
    guesses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def room_ids(self) -> List[str]:
        return [f"room_{k:02d}" for k in range(len(self.rooms))]

    @property
    def pano_ids(self) -> List[str]:
        return [f"pano_{k:02d}" for k in range(len(self.poses_true))]

    def room_array(self, k: int) -> np.ndarray:
        return np.asarray(self.rooms[k].exterior.coords)[:-1].astype(np.float64)


# ------------------------------------------------------------------------------------------------ layout


def _split_rooms(rng: np.random.Generator, n_rooms: int, min_side: float = 2.4) -> List[Tuple[float, float, float, float]]:
    """An outer rectangle cut into ``n_rooms`` rectangles (x0, y0, x1, y1): the largest one is cut across its
    longer side until there are enough, no side under ``min_side``."""
    area = sum(rng.uniform(9.0, 24.0) for _ in range(n_rooms))
    aspect = rng.uniform(1.0, 1.8)
    w = math.sqrt(area * aspect)
    rects = [(0.0, 0.0, w, area / w)]
    while len(rects) < n_rooms:
        rects.sort(key=lambda r: -(r[2] - r[0]) * (r[3] - r[1]))
        for i, (x0, y0, x1, y1) in enumerate(rects):
            horizontal = (x1 - x0) >= (y1 - y0)
            lo, hi = (x0, x1) if horizontal else (y0, y1)
            if hi - lo < 2 * min_side:
                continue
            cut = float(np.clip(lo + rng.uniform(0.35, 0.65) * (hi - lo), lo + min_side, hi - min_side))
            a, b = ((x0, y0, cut, y1), (cut, y0, x1, y1)) if horizontal else ((x0, y0, x1, cut), (x0, cut, x1, y1))
            rects[i:i + 1] = [a, b]
            break
        else:
            raise RuntimeError(f"cannot split the space into {n_rooms} rooms of at least {min_side} m")
    return rects


def _shared_wall(a: Polygon, b: Polygon) -> Optional[LineString]:
    g = a.boundary.intersection(b.boundary)
    if isinstance(g, MultiLineString):
        g = shapely.line_merge(g)
    return g if isinstance(g, LineString) and g.length > 0 else None


def _connect(rng: np.random.Generator, rooms: List[Polygon], ceiling: float, loop_prob: float = 0.25) -> List[Connection]:
    """Doors and openings so that every room is reachable: a random spanning tree over the walls rooms share
    (at least 1.2 m of wall), and with ``loop_prob`` a door on another shared wall."""
    walls = {}
    for i in range(len(rooms)):
        for j in range(i + 1, len(rooms)):
            s = _shared_wall(rooms[i], rooms[j])
            if s is not None and s.length >= 1.2:
                walls[(i, j)] = s
    parent = list(range(len(rooms)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    keys = sorted(walls)
    out = []
    for idx in rng.permutation(len(keys)):
        i, j = keys[int(idx)]
        tree = find(i) != find(j)
        if not tree and rng.random() >= loop_prob:
            continue
        parent[find(i)] = find(j)
        seg = walls[(i, j)]
        p0, p1 = np.asarray(seg.coords[0]), np.asarray(seg.coords[-1])
        length = seg.length
        if rng.random() < 0.3 and length >= 1.7:  # a wide opening (a living room onto a dining room or a hall)
            width, kind = rng.uniform(1.2, min(2.5, length - 0.4)), OPENING
            header = None if rng.random() < 0.4 else min(rng.uniform(2.0, 2.4), ceiling - 0.05)
        else:
            width, kind = rng.uniform(0.8, min(1.0, length - 0.4)), DOOR
            header = min(rng.uniform(2.0, 2.15), ceiling - 0.05)
        s0 = rng.uniform(0.2, length - 0.2 - width)
        e = (p1 - p0) / length
        out.append(Connection(int(i), int(j), np.stack([p0 + e * s0, p0 + e * (s0 + width)]), kind, header))
    if len({find(i) for i in range(len(rooms))}) > 1:
        raise RuntimeError("the rooms do not share enough wall to be joined")
    return sorted(out, key=lambda c: (c.a, c.b))


def _interior_walls(rooms: List[Polygon], outline: Polygon, connections: Sequence[Connection]) -> np.ndarray:
    """The walls between rooms (P, 4), straight pieces, with the gaps of the connections cut out."""
    lines = unary_union([r.exterior for r in rooms]).difference(outline.exterior.buffer(1e-6))
    for c in connections:
        lines = lines.difference(LineString(c.ends).buffer(1e-6, cap_style="flat"))
    parts = lines.geoms if hasattr(lines, "geoms") else [lines]
    segs = []
    for g in parts:
        if g.geom_type != "LineString" or g.length < 1e-3:
            continue
        xy = np.asarray(g.coords)
        for p, q in zip(xy[:-1], xy[1:]):
            if np.linalg.norm(q - p) >= 1e-3:
                segs.append(np.r_[p, q])
    return np.asarray(segs, np.float64).reshape(-1, 4)


def _keep_out(connections: Sequence[Connection]) -> np.ndarray:
    """Segments across and beside every gap (P, 4): handed to the furniture placement as walls, so that no
    piece stands in a doorway (the placement keeps furniture off walls)."""
    segs = []
    for c in connections:
        p, q = c.ends
        e = (q - p) / np.linalg.norm(q - p)
        n = np.array([-e[1], e[0]])
        for off in (-1.0, -0.5, 0.0, 0.5, 1.0):
            segs.append(np.r_[p - 0.3 * e + off * n, q + 0.3 * e + off * n])
        for t in np.linspace(0.0, 1.0, 4):
            m = p + t * (q - p)
            segs.append(np.r_[m - n, m + n])
    return np.asarray(segs, np.float64).reshape(-1, 4)


def _space_scene(rng: np.random.Generator, cfg: SynthConfig, rooms: List[Polygon], connections: List[Connection],
                 ceiling: float, cam_h: float) -> Scene:
    """The rooms as one Scene (make_scene's steps, on a footprint of several rooms)."""
    outline = _clean(unary_union(rooms))
    parts = _interior_walls(rooms, outline, connections)
    lintels = np.asarray([np.r_[c.ends[0], c.ends[1], c.header] for c in connections if c.header is not None],
                         np.float64).reshape(-1, 5)
    fp = Footprint(polygon=outline, partitions=parts, lintels=lintels, kind="open_plan")
    walls = fp.wall_segments()
    nb = len(fp.boundary_segments())
    decor = _sample_decor(rng, walls, nb, ceiling, cfg.doorway_share)
    decor, annexes = _add_openings(rng.spawn(1)[0], cfg, fp, walls, nb, decor, ceiling)
    furnishing = Footprint(outline, np.concatenate([parts, _keep_out(connections)]), lintels, "open_plan")
    prisms = _place_furniture(rng, cfg, furnishing, walls, nb, decor, ceiling)
    lights = np.concatenate([_lights(rng, r) for r in rooms])  # every room gets its own fixtures
    obstacles = [LineString([p[:2], p[2:]]).buffer(cfg.wall_clearance) for p in parts]
    obstacles += [Polygon(q).buffer(cfg.furniture_clearance) for q, z0 in zip(prisms.polys, prisms.z0) if z0 < cam_h]
    free = outline.buffer(-cfg.wall_clearance)
    if obstacles:
        free = free.difference(unary_union(obstacles))
    return Scene(fp, walls, nb, ceiling, cam_h, prisms, decor, lights, free, annexes)


# ------------------------------------------------------------------------------------------------ cameras


def _cameras_per_room(rng: np.random.Generator, rooms: List[Polygon], n: int) -> np.ndarray:
    counts = np.ones(len(rooms), np.int64)
    area = np.array([r.area for r in rooms])
    extra = rng.multinomial(n - len(rooms), area / area.sum()) if n > len(rooms) else 0
    return counts + extra


def _room_order(rooms: List[Polygon], connections: Sequence[Connection]) -> List[int]:
    """Depth first through the doors from room 0, lower room index first."""
    nbrs = {i: sorted({c.b for c in connections if c.a == i} | {c.a for c in connections if c.b == i})
            for i in range(len(rooms))}
    order, stack = [], [0]
    while stack:
        i = stack.pop()
        if i in order:
            continue
        order.append(i)
        stack.extend(reversed([j for j in nbrs[i] if j not in order]))
    return order


def _place_cameras(rng: np.random.Generator, scene: Scene, rooms: List[Polygon], connections: Sequence[Connection],
                   n: int, cfg: SynthConfig) -> Tuple[np.ndarray, np.ndarray]:
    """True poses (N, 3) in capture order and the room of each."""
    counts = _cameras_per_room(rng, rooms, n)
    poses, where = [], []
    last = None
    for r in _room_order(rooms, connections):
        region = scene.free_space.intersection(rooms[r].buffer(-cfg.wall_clearance))
        pts = _sample_points(rng, region, 400)
        if not len(pts):
            raise RuntimeError(f"room {r} has no free floor for a camera")
        chosen: List[np.ndarray] = []
        for min_d in (max(cfg.min_camera_distance, 1.0), cfg.min_camera_distance, 0.3):
            for p in pts:
                if len(chosen) >= counts[r]:
                    break
                if all(np.linalg.norm(p - q) >= min_d for q in chosen):
                    chosen.append(p)
        if len(chosen) < counts[r]:
            raise RuntimeError(f"room {r} has room for {len(chosen)} cameras, not {counts[r]}")
        # walk: from where the tour came in, always to the nearest camera not yet taken
        here = chosen[0] if last is None else last
        left = list(chosen)
        while left:
            k = int(np.argmin([np.linalg.norm(p - here) for p in left]))
            here = left.pop(k)
            poses.append(np.array([here[0], here[1], rng.uniform(-math.pi, math.pi)]))
            where.append(r)
        last = here
    return np.asarray(poses), np.asarray(where, np.int64)


# ------------------------------------------------------------------------------------------------ public


def sample_tour_geometry(seed: int, cameras: int = 12, rooms: int = 4, config: Optional[SynthConfig] = None,
                         drift: DriftModel = DriftModel(), drift_seed: Optional[int] = None) -> TourGeometry:
    """The rooms, the scene and the cameras of tour ``seed`` (no pixels); guesses drawn with ``drift`` and
    ``drift_seed`` (default: ``seed``)."""
    if not MIN_CAMERAS <= int(cameras) <= MAX_CAMERAS:
        raise ValueError(f"synthetic tour: cameras must be in [{MIN_CAMERAS}, {MAX_CAMERAS}], got {cameras}")
    if not MIN_ROOMS <= int(rooms) <= MAX_ROOMS:
        raise ValueError(f"synthetic tour: rooms must be in [{MIN_ROOMS}, {MAX_ROOMS}], got {rooms}")
    if int(rooms) > int(cameras):
        raise ValueError(f"synthetic tour: {rooms} rooms need at least as many cameras, got {cameras}")
    cfg = config or SynthConfig()
    last_error = None
    for attempt in range(8):  # a space whose rooms leave no floor for their cameras is drawn again
        rng = np.random.default_rng([int(seed), 100 + attempt])
        ceiling = float(rng.uniform(*cfg.ceiling_height_range))
        cam_h = float(rng.uniform(*cfg.camera_height_range))
        try:
            polys = [_clean(box(*r)) for r in _split_rooms(rng, int(rooms))]
            conns = _connect(rng, polys, ceiling)
            scene = _space_scene(rng, cfg, polys, conns, ceiling, cam_h)
            poses, where = _place_cameras(rng, scene, polys, conns, int(cameras), cfg)
        except RuntimeError as exc:
            last_error = exc
            continue
        guesses = drift_poses(poses, drift, int(seed) if drift_seed is None else int(drift_seed))
        return TourGeometry(int(seed), scene, polys, conns, poses, where, guesses)
    raise RuntimeError(f"seed {seed}: no synthetic tour after 8 tries ({last_error})")


def render_tour(geo: TourGeometry, width: int = 512, config: Optional[SynthConfig] = None) -> List[np.ndarray]:
    """The panoramas (H, W, 3) uint8 of a tour, W = ``width``, as ``synth.pair.render_geometry`` renders a pair."""
    from ..synth.appearance import build_atlas
    from ..synth.camera import develop
    from ..synth.pair import default_texel
    from ..synth.render import render_linear

    if width < 16 or width % 2:
        raise ValueError(f"synthetic tour: width must be an even number >= 16 (W = 2H), got {width}")
    cfg = config or SynthConfig()
    rng = np.random.default_rng([geo.seed, 1])
    atlas = build_atlas(geo.scene, rng, cfg.texel_m or default_texel(width), cfg.sun_prob)
    ang = rng.uniform(-math.pi, math.pi)
    key = np.array([math.cos(ang), math.sin(ang)])
    bias = rng.uniform(0.8, 1.3)  # one camera for the whole tour, each shot metering itself
    warm = rng.normal(0.05, 0.06)
    wb = np.array([1.0 + warm, 1.0, 1.0 - 1.3 * warm]) * rng.normal(1.0, 0.02, 3)
    out = []
    for cam, pose in enumerate(geo.poses_true):
        lin, _ = render_linear(geo.scene, atlas, pose, width, key)
        crng = np.random.default_rng([geo.seed, 2 + cam])
        out.append(develop(lin, crng, cfg, bias * math.exp(crng.normal(0, 0.12)), wb * crng.normal(1.0, 0.015, 3)))
    return out


def geometry_to_tour(geo: TourGeometry, folder: Path | str) -> Tour:
    """The Tour of a geometry, its images named as :func:`write_tour` writes them under ``folder``."""
    folder = Path(folder)
    tour = Tour([], str(folder / TOUR_FILE))
    ids = geo.room_ids
    for k, room in enumerate(ids):
        if k in set(geo.camera_rooms.tolist()):
            tour.rooms_true[room] = geo.room_array(k)
    for i, pid in enumerate(geo.pano_ids):
        r = int(geo.camera_rooms[i])
        tour.panos.append(TourPano(pid, folder / IMAGE_DIR / f"{pid}.jpg", geo.guesses[i].copy(),
                                   geo.scene.camera_height, geo.poses_true[i].copy(), ids[r], geo.room_array(r)))
    return tour


def _pose_json(p: np.ndarray) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "yaw": float(p[2])}


def tour_lines(geo: TourGeometry) -> List[str]:
    """The tour JSONL lines (CONVENTIONS 8) of a geometry; images as ``images/<id>.jpg``."""
    lines = []
    for i, pid in enumerate(geo.pano_ids):
        r = int(geo.camera_rooms[i])
        rec = {"id": pid, "image": f"{IMAGE_DIR}/{pid}.jpg", "pose_guess": _pose_json(geo.guesses[i]),
               "camera_height": float(geo.scene.camera_height), "pose_true": _pose_json(geo.poses_true[i]),
               "room_true": {"id": geo.room_ids[r], "polygon": geo.room_array(r).tolist()}}
        lines.append(json.dumps(rec, allow_nan=False))
    return lines


def write_tour(out: Path | str, geo: TourGeometry, images: Sequence[np.ndarray], jpeg_quality: int = 95) -> Path:
    """Write the images and DIR/tour.jsonl (last, so a tour file always has its images). Returns its path."""
    from ..synth.export import encode_jpeg

    out = Path(out)
    if len(images) != len(geo.poses_true):
        raise ValueError(f"synthetic tour: {len(images)} images for {len(geo.poses_true)} cameras")
    (out / IMAGE_DIR).mkdir(parents=True, exist_ok=True)
    for pid, rgb in zip(geo.pano_ids, images):
        atomic_write_bytes(out / IMAGE_DIR / f"{pid}.jpg", encode_jpeg(rgb, jpeg_quality))
    plan = {"seed": geo.seed, "camera_height": geo.scene.camera_height, "ceiling_height": geo.scene.ceiling_height,
            "rooms": {rid: geo.room_array(k).tolist() for k, rid in enumerate(geo.room_ids)},
            "connections": [{"rooms": [geo.room_ids[c.a], geo.room_ids[c.b]], "kind": c.kind,
                             "ends": c.ends.tolist(), "header": c.header} for c in geo.connections]}
    atomic_write_text(out / "plan.json", json.dumps(plan, indent=1) + "\n")
    path = out / TOUR_FILE
    atomic_write_text(path, "".join(line + "\n" for line in tour_lines(geo)))
    return path


def make_tour(seed: int, cameras: int = 12, rooms: int = 4, width: int = 512, out: Path | str | None = None,
              drift: DriftModel = DriftModel(), drift_seed: Optional[int] = None,
              config: Optional[SynthConfig] = None, jpeg_quality: int = 95) -> Tuple[Tour, TourGeometry]:
    """A synthetic tour: its geometry, and with ``out`` its images and tour.jsonl written there; returns the
    Tour (what ``read_tour_jsonl(out / 'tour.jsonl')`` reads, up to the JPEG round trip of the images)."""
    geo = sample_tour_geometry(seed, cameras, rooms, config, drift, drift_seed)
    if out is None:
        return geometry_to_tour(geo, Path(".")), geo
    write_tour(out, geo, render_tour(geo, width, config), jpeg_quality)
    return geometry_to_tour(geo, out), geo


# ------------------------------------------------------------------------------------------------ command line


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m psmnet_core.floorplan.synth_tour", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder (tour.jsonl, plan.json, images/)")
    ap.add_argument("--cameras", type=cli_io.int_in(MIN_CAMERAS, MAX_CAMERAS), default=12)
    ap.add_argument("--rooms", type=cli_io.int_in(MIN_ROOMS, MAX_ROOMS), default=4)
    ap.add_argument("--seed", type=cli_io.int_in(0, 2 ** 63 - 1), default=0)
    ap.add_argument("--width", type=cli_io.int_in(64, 4096), default=512, help="panorama width, even (height = width / 2)")
    ap.add_argument("--drift-translation", type=cli_io.float_in(0.0, 1.0), default=DriftModel.translation_fraction)
    ap.add_argument("--drift-yaw-deg", type=cli_io.float_in(0.0, 45.0), default=DriftModel.yaw_sigma_deg)
    ap.add_argument("--drift-seed", type=cli_io.int_in(0, 2 ** 32 - 1), default=None, help="default: --seed")
    ap.add_argument("--jpeg-quality", type=cli_io.int_in(1, 100), default=95)
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if args.width % 2:
        print(f"synth_tour: --width must be even, got {args.width}", file=sys.stderr)
        return 2
    if args.rooms > args.cameras:
        print(f"synth_tour: --rooms {args.rooms} needs at least as many --cameras, got {args.cameras}", file=sys.stderr)
        return 2
    try:
        cli_io.check_writable_dir("--out", args.out)
    except cli_io.OutputPathError as exc:
        print(f"synth_tour: {exc}", file=sys.stderr)
        return 2
    if (args.out / TOUR_FILE).exists() or (args.out / IMAGE_DIR).exists():
        print(f"synth_tour: {args.out} already holds a tour; tours are never overwritten", file=sys.stderr)
        return 2
    try:
        tour, geo = make_tour(args.seed, args.cameras, args.rooms, args.width, args.out,
                              DriftModel(args.drift_translation, args.drift_yaw_deg), args.drift_seed,
                              jpeg_quality=args.jpeg_quality)
    except RuntimeError as exc:
        print(f"synth_tour: {exc}", file=sys.stderr)
        return 1
    print(f"{len(tour)} panoramas in {len(geo.rooms)} rooms ({len(geo.connections)} doors and openings): "
          f"{args.out / TOUR_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
