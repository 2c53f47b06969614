"""Scene sampling: a room, its furniture and wall openings, and a camera pair in a target overlap stratum.

Everything here is geometry (no pixels) so ground truth for thousands of pairs is
cheap: :func:`sample_pair_geometry` is the fast path, rendering comes after.
All coordinates are metres in the room frame; camera poses are (x, y, yaw) of a
pano frame in the room frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from ..geometry import pose2d
from .config import SynthConfig
from .footprints import Footprint, sample_footprint
from .visibility import covisibility, spatial_overlap, visibility_polygon

STRATA = ("high", "medium", "low")

# prism kinds
FURNITURE, HALF_WALL, ISLAND, LINTEL = 0, 1, 2, 3
# wall decor kinds; DOORWAY (an open door) and OPENING (a wide gap in the wall) are see-through
DOOR, WINDOW, DOORWAY, PICTURE, OUTLET, SWITCH, TV, OPENING = range(8)
SEE_THROUGH = (DOORWAY, OPENING)
# ZInD's lists of wall items (open and shut doors are both "doors")
ZIND_ITEM_KEYS = {DOOR: "doors", DOORWAY: "doors", WINDOW: "windows", OPENING: "openings"}


def stratum_of(overlap: float) -> str:
    """The paper's overlap strata: High > 0.9, Medium 0.5-0.9, Low < 0.5."""
    return "high" if overlap > 0.9 else ("medium" if overlap >= 0.5 else "low")


@dataclass
class Prisms:
    """Vertical prisms: convex quads (P, 4, 2) CCW extruded from z0 to z1 (metres above the floor)."""

    polys: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    z0: np.ndarray = field(default_factory=lambda: np.zeros(0))
    z1: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    color: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    material: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # 0 wood, 1 fabric, 2 paint, 3 metal

    def __len__(self) -> int:
        return len(self.z0)


@dataclass
class Scene:
    footprint: Footprint
    walls: np.ndarray  # (S, 4) full-height walls: boundary edges first, then partitions
    n_boundary: int
    ceiling_height: float
    camera_height: float
    prisms: Prisms
    decor: np.ndarray  # (D, 6) wall, s0, s1, z0, z1, kind (s along the wall from its start, metres)
    lights: np.ndarray  # (L, 2) ceiling light positions
    free_space: Polygon  # where a camera may stand
    # the space behind each see-through decor item, seen through it but outside the layout:
    # decor index, wall, s0, s1 (the gap along the wall), top (m), a0, a1 (the space's extent
    # along the wall), depth (m, away from the room)
    annexes: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))

    def annex_quads(self) -> np.ndarray:
        """(O, 4, 2) corners of each annex (room frame): the wall line at a0, a1, then depth away."""
        out = np.zeros((len(self.annexes), 4, 2))
        for i, (_, k, _, _, _, a0, a1, depth) in enumerate(self.annexes):
            a, e, n = _wall_frame(self.walls[int(k)])
            out[i] = [a + e * a0, a + e * a1, a + e * a1 - n * depth, a + e * a0 - n * depth]
        return out

    def solid_segments(self) -> np.ndarray:
        """(S', 4) walls as built: the room's walls with the see-through gaps cut out, plus the
        annexes' three far sides (what light and contact shadows meet)."""
        segs = []
        gaps: dict = {}
        for _, k, s0, s1, *_ in self.annexes:
            gaps.setdefault(int(k), []).append((s0, s1))
        for k, w in enumerate(self.walls):
            a, e, _ = _wall_frame(w)
            start = 0.0
            for s0, s1 in sorted(gaps.get(k, [])):
                if s0 > start:
                    segs.append(np.r_[a + e * start, a + e * s0])
                start = max(start, s1)
            length = float(np.linalg.norm(w[2:] - w[:2]))
            if length > start:
                segs.append(np.r_[a + e * start, a + e * length])
        for q in self.annex_quads():
            segs += [np.r_[q[1], q[2]], np.r_[q[2], q[3]], np.r_[q[3], q[0]]]
        return np.asarray(segs, np.float64).reshape(-1, 4)

    def wall_items(self) -> List[Tuple[str, np.ndarray, float, float]]:
        """Doors (shut or open), windows and openings on the boundary walls, as ZInD lists them:
        (key, ends (2, 2): left then right, z bottom, z top) in the room frame, metres above the floor.

        Left and right are as seen from inside the room facing the wall (ZInD's windows are
        listed so on the sample tour); on a CCW boundary the left end is the one further along
        the wall."""
        out = []
        for k, s0, s1, z0, z1, kind in self.decor:
            key = ZIND_ITEM_KEYS.get(int(kind))
            if key is None or int(k) >= self.n_boundary:
                continue
            a, e, _ = _wall_frame(self.walls[int(k)])
            out.append((key, np.stack([a + e * s1, a + e * s0]), float(z0), float(z1)))
        return out

    @property
    def polygon(self) -> Polygon:
        return self.footprint.polygon


@dataclass
class PairGeometry:
    """A scene and two cameras in it: everything but pixels."""

    seed: int
    scene: Scene
    pose_a: np.ndarray  # (3,) anchor pano frame in the room frame
    pose_b: np.ndarray
    visible_a: Polygon  # room frame
    visible_b: Polygon
    overlap: float
    covisibility: float
    target_stratum: str

    @property
    def stratum(self) -> str:
        return stratum_of(self.overlap)

    @property
    def pose(self) -> np.ndarray:
        """True pose of B in A (metres, radians)."""
        return pose2d.compose(pose2d.invert(self.pose_a), self.pose_b)


def _wall_frame(w: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start point, unit direction and inward normal (for boundary walls of a CCW room) of a wall."""
    a = np.asarray(w[:2], np.float64)
    e = (w[2:4] - w[:2]) / np.linalg.norm(w[2:4] - w[:2])
    return a, e, np.array([-e[1], e[0]])


def _rect(p0: np.ndarray, e: np.ndarray, length: float, depth: float) -> np.ndarray:
    """Quad with one side from p0 along unit e (length) and depth along the left normal; CCW."""
    n = np.array([-e[1], e[0]])
    return np.stack([p0, p0 + e * length, p0 + e * length + n * depth, p0 + n * depth])


_WOODS = np.array([[0.55, 0.36, 0.2], [0.42, 0.27, 0.15], [0.7, 0.52, 0.32], [0.3, 0.2, 0.13], [0.78, 0.68, 0.52]])
_FABRICS = np.array([[0.45, 0.45, 0.47], [0.25, 0.28, 0.35], [0.6, 0.55, 0.48], [0.35, 0.22, 0.2], [0.7, 0.7, 0.68],
                     [0.2, 0.3, 0.25]])
_PAINTS = np.array([[0.92, 0.92, 0.9], [0.85, 0.85, 0.83], [0.2, 0.2, 0.22], [0.75, 0.8, 0.85]])


def _countertop(rng) -> Tuple[np.ndarray, int]:
    stones = np.array([[0.85, 0.84, 0.8], [0.25, 0.24, 0.24], [0.6, 0.55, 0.48], [0.75, 0.74, 0.72]])
    return np.clip(stones[rng.integers(len(stones))] * rng.uniform(0.9, 1.1), 0, 1), 2


def _material(rng, kind: str) -> Tuple[np.ndarray, int]:
    if kind == "box":  # moving boxes, bins, baskets
        c, m = np.array([0.62, 0.48, 0.32]) if rng.random() < 0.6 else rng.uniform(0.15, 0.8, 3), 2
    elif kind in ("sofa", "bed", "chair", "armchair"):
        c, m = _FABRICS[rng.integers(len(_FABRICS))], 1
    elif kind in ("appliance",):
        c, m = np.array([0.8, 0.8, 0.82]) * rng.uniform(0.3, 1.1), 3
    elif rng.random() < 0.6:
        c, m = _WOODS[rng.integers(len(_WOODS))], 0
    else:
        c, m = _PAINTS[rng.integers(len(_PAINTS))], 2
    return np.clip(c * rng.uniform(0.85, 1.15, 3), 0, 1), m


class _PrismBuilder:
    def __init__(self) -> None:
        self.polys: List[np.ndarray] = []
        self.z0: List[float] = []
        self.z1: List[float] = []
        self.kind: List[int] = []
        self.color: List[np.ndarray] = []
        self.material: List[int] = []

    def add(self, quad, z0, z1, kind, color, material) -> None:
        quad = np.asarray(quad, dtype=np.float64)
        u, v = quad[1] - quad[0], quad[2] - quad[1]
        if u[0] * v[1] - u[1] * v[0] < 0:
            quad = quad[::-1].copy()
        self.polys.append(quad)
        self.z0.append(float(z0))
        self.z1.append(float(z1))
        self.kind.append(kind)
        self.color.append(np.asarray(color, dtype=np.float64))
        self.material.append(int(material))

    def build(self) -> Prisms:
        if not self.polys:
            return Prisms()
        return Prisms(np.stack(self.polys), np.asarray(self.z0), np.asarray(self.z1), np.asarray(self.kind),
                      np.stack(self.color), np.asarray(self.material))


def _sample_decor(rng, walls: np.ndarray, n_boundary: int, ceiling: float, doorway_share: float = 0.6) -> np.ndarray:
    """Doors, windows, open doorways, pictures, outlets and switches on the boundary walls."""
    out = []
    lens = np.linalg.norm(walls[:, 2:] - walls[:, :2], axis=1)
    n_doors = int(rng.choice([0, 1, 1, 2, 2, 3]))
    n_windows = int(rng.choice([0, 1, 1, 2, 2, 3, 4]))
    taken = {k: [] for k in range(len(walls))}

    def place(k: int, width: float, margin: float = 0.12) -> Optional[float]:
        if lens[k] < width + 2 * margin:
            return None
        for _ in range(8):
            s0 = rng.uniform(margin, lens[k] - width - margin)
            if all(s0 + width + 0.1 < a or s0 > b + 0.1 for a, b in taken[k]):
                taken[k].append((s0, s0 + width))
                return s0
        return None

    bw = lens[:n_boundary] / lens[:n_boundary].sum()
    for _ in range(n_doors):
        k = int(rng.choice(n_boundary, p=bw))
        w = rng.uniform(0.75, 0.95) if rng.random() < 0.8 else rng.uniform(1.2, 1.8)  # single or double door
        s0 = place(k, w)
        if s0 is not None:
            top = min(rng.uniform(2.0, 2.15), ceiling - 0.05)
            kind = DOORWAY if rng.random() < doorway_share else DOOR
            out.append((k, s0, s0 + w, 0.0, top, kind))
    for _ in range(n_windows):
        k = int(rng.choice(n_boundary, p=bw))
        w = rng.uniform(0.6, 2.4)
        s0 = place(k, w, 0.2)
        if s0 is not None:
            sill = 0.0 if rng.random() < 0.15 else rng.uniform(0.3, 1.05)  # sliding glass doors reach the floor
            top = min(rng.uniform(1.9, 2.4), ceiling - 0.12)
            out.append((k, s0, s0 + w, sill, top, WINDOW))
    for _ in range(int(rng.integers(0, 4))):
        k = int(rng.integers(len(walls)))
        w = rng.uniform(0.3, 1.2)
        s0 = place(k, w)
        if s0 is not None:
            zc = rng.uniform(1.3, 1.7)
            h = min(w * rng.uniform(0.6, 1.4), 1.0)
            out.append((k, s0, s0 + w, zc - h / 2, zc + h / 2, PICTURE if rng.random() < 0.85 else TV))
    for _ in range(int(rng.integers(1, 6))):  # outlets and light switches: small real-world cues
        k = int(rng.integers(len(walls)))
        sw = rng.random() < 0.4
        w = 0.08 if sw else 0.07
        s0 = place(k, w, 0.1)
        if s0 is not None:
            z = rng.uniform(1.05, 1.25) if sw else rng.uniform(0.25, 0.4)
            out.append((k, s0, s0 + w, z, z + (0.12 if sw else 0.11), SWITCH if sw else OUTLET))
    return np.asarray(out, dtype=np.float64).reshape(-1, 6)


def _add_openings(rng, cfg: SynthConfig, fp: Footprint, walls: np.ndarray, n_boundary: int, decor: np.ndarray,
                  ceiling: float) -> Tuple[np.ndarray, np.ndarray]:
    """A wide opening in a boundary wall now and then, and the space behind every see-through gap.

    Through an open door, or an opening onto another room (a hall beyond a living room), the
    floor goes on past the layout's edge: ZInD's visible layouts stop at doors and at openings
    that bound the room, and pass through openings between parts of one room (those are the
    'joined' and 'open_plan' footprints). Each gap gets an annex, a box beyond the wall that
    rays through the gap meet; it never overlaps the room. Returns (decor, annexes).
    """
    decor = [tuple(d) for d in decor]
    lens = np.linalg.norm(walls[:n_boundary, 2:] - walls[:n_boundary, :2], axis=1)
    if rng.random() < cfg.opening_prob and (lens >= 1.4).any():
        for _ in range(4):  # a wall whose doors and windows leave space for it
            k = int(rng.choice(n_boundary, p=np.where(lens >= 1.4, lens, 0.0) / lens[lens >= 1.4].sum()))
            if rng.random() < 0.2:  # the whole wall is open
                s0, s1 = rng.uniform(0.05, 0.3), lens[k] - rng.uniform(0.05, 0.3)
            else:
                w = rng.uniform(1.0, min(3.5, lens[k] - 0.4))
                s0 = rng.uniform(0.2, lens[k] - 0.2 - w)
                s1 = s0 + w
            top = ceiling if rng.random() < 0.45 else min(rng.uniform(2.0, 2.4), ceiling - 0.05)
            # small decor (pictures, outlets) in the way goes; doors and windows keep the wall
            clash = [d for d in decor if int(d[0]) == k and d[1] < s1 + 0.1 and d[2] > s0 - 0.1]
            if not any(d[5] in (DOOR, DOORWAY, WINDOW) for d in clash):
                decor = [d for d in decor if d not in clash] + [(k, s0, s1, 0.0, top, OPENING)]
                break
    taken = fp.polygon.buffer(-1e-3)  # the room, then each annex as it is made: annexes never overlap
    stubs = [LineString([p[:2], p[2:]]) for p in fp.partitions]
    annexes, out = [], []
    for d in decor:
        k, s0, s1, _, top, kind = d
        if kind not in SEE_THROUGH or int(k) >= n_boundary:
            out.append(d)
            continue
        a, e, n = _wall_frame(walls[int(k)])
        a0 = s0 - (0.0 if rng.random() < 0.35 else rng.uniform(0.2, 2.5))
        a1 = s1 + (0.0 if rng.random() < 0.35 else rng.uniform(0.2, 2.5))
        depth = rng.uniform(1.0, 5.0)
        gap = LineString([a + e * s0, a + e * s1])
        if any(gap.distance(st) < 0.1 for st in stubs):
            depth = 0.0  # a partition stands at the gap: a wall would show in the middle of it
        for _ in range(6):
            quad = Polygon([a + e * a0, a + e * a1, a + e * a1 - n * depth, a + e * a0 - n * depth])
            if depth == 0.0 or quad.intersection(taken).area < 1e-4:
                break
            depth *= 0.7
            a0, a1 = max(a0, s0 - 0.05), min(a1, s1 + 0.05)
        else:
            depth = 0.0
        if depth < 0.7:  # no room behind the wall here: the door stays shut, the opening is not made
            if kind == DOORWAY:
                out.append((k, s0, s1, 0.0, top, DOOR))
            continue
        taken = taken.union(quad.buffer(-1e-3))
        out.append(d)
        annexes.append((len(out) - 1, k, s0, s1, top, a0, a1, depth))
    return np.asarray(out, np.float64).reshape(-1, 6), np.asarray(annexes, np.float64).reshape(-1, 8)


def _blocked(decor: np.ndarray, walls: np.ndarray) -> List[Tuple[LineString, float]]:
    """Floor-level footprints of doors and windows: (segment on the wall, bottom height)."""
    out = []
    for k, s0, s1, z0, z1, kind in decor:
        if kind in (DOOR, DOORWAY, OPENING, WINDOW):
            a, e, _ = _wall_frame(walls[int(k)])
            out.append((LineString([a + e * s0, a + e * s1]), z0 if kind == WINDOW else 0.0))
    return out


class _FloorSpace:
    """Where furniture may stand: inside the room, clear of partitions and of what stands already, and
    not in front of a door or under a window (unless it fits below the sill)."""

    def __init__(self, fp: Footprint, walls: np.ndarray, decor: np.ndarray) -> None:
        self.inner = fp.polygon.buffer(-0.01)
        self.occupied: List[Polygon] = [LineString([p[:2], p[2:]]).buffer(0.05) for p in fp.partitions]
        self.blocked = _blocked(decor, walls)

    def clear(self, quad: np.ndarray) -> bool:
        """Inside the room and touching nothing that stands."""
        q = Polygon(quad)
        return self.inner.contains(q) and not any(q.intersects(o) for o in self.occupied)

    def free(self, quad: np.ndarray, height: float, z0: float = 0.0) -> bool:
        """Clear, and not blocking a door, an opening or a window a prism of ``height`` would reach."""
        if not self.clear(quad):
            return False
        q = Polygon(quad)
        for seg, zb in self.blocked:
            if q.distance(seg) < 0.35 and (z0 < 0.01 and height > zb - 0.03 or zb == 0.0):
                return False
        return True

    def take(self, quad: np.ndarray) -> None:
        self.occupied.append(Polygon(quad).buffer(0.05))


# furniture against the walls: kind, its share, and (length, depth, height) ranges in metres
_WALL_ITEMS = ["sofa", "cabinet", "tall", "bed", "counter", "low", "armchair", "appliance", "box"]
_WALL_ITEM_SHARES = np.array([0.14, 0.18, 0.13, 0.09, 0.11, 0.12, 0.07, 0.06, 0.1])
_WALL_ITEM_DIMS = {
    "sofa": ((1.5, 2.4), (0.8, 1.0), (0.75, 0.9)), "cabinet": ((0.6, 1.6), (0.4, 0.6), (0.7, 1.05)),
    "tall": ((0.6, 2.0), (0.35, 0.6), (1.7, 2.2)), "bed": ((0.9, 1.8), (1.9, 2.1), (0.45, 0.6)),
    "counter": ((1.5, 4.0), (0.58, 0.65), (0.88, 0.94)), "low": ((1.0, 2.0), (0.35, 0.5), (0.4, 0.6)),
    "armchair": ((0.7, 0.95), (0.7, 0.9), (0.75, 0.95)), "appliance": ((0.6, 0.9), (0.6, 0.75), (0.85, 1.8)),
    "box": ((0.25, 0.6), (0.25, 0.5), (0.2, 0.6)),
}


def _place_furniture(rng, cfg: SynthConfig, fp: Footprint, walls: np.ndarray, n_boundary: int,
                     decor: np.ndarray, ceiling: float) -> Prisms:
    """Lintels, open door leaves, furniture against the walls, then free-standing pieces, in that order
    (each draws from ``rng`` in turn)."""
    pb = _PrismBuilder()
    space = _FloorSpace(fp, walls, decor)
    _add_lintels(pb, fp, ceiling)
    _add_door_leaves(rng, pb, space, walls, decor)
    _add_wall_furniture(rng, cfg, pb, space, walls, n_boundary, ceiling)
    _add_free_standing(rng, cfg, pb, space, fp)
    return pb.build()


def _add_lintels(pb: _PrismBuilder, fp: Footprint, ceiling: float) -> None:
    """Lintels over openings: part of the architecture."""
    for x0, y0, x1, y1, zb in fp.lintels:
        a, b = np.array([x0, y0]), np.array([x1, y1])
        e = (b - a) / np.linalg.norm(b - a)
        n = np.array([-e[1], e[0]])
        pb.add(_rect(a - n * 0.06, e, float(np.linalg.norm(b - a)), 0.12), zb, ceiling, LINTEL,
               np.array([0.9, 0.9, 0.88]), 2)


def _add_door_leaves(rng, pb: _PrismBuilder, space: _FloorSpace, walls: np.ndarray, decor: np.ndarray) -> None:
    """Open doors: the leaf stands in the room, swung about its hinge."""
    for k, s0, s1, z0, z1, kind in decor:
        if kind != DOORWAY or rng.random() < 0.3:
            continue
        k = int(k)
        a, e, nrm = _wall_frame(walls[k])
        width = s1 - s0
        hinge_at_start = rng.random() < 0.5
        hinge = a + e * (s0 if hinge_at_start else s1) + nrm * 0.03
        swing = math.radians(rng.uniform(60, 100))
        base = e if hinge_at_start else -e
        d = base * math.cos(swing) + nrm * math.sin(swing)
        quad = _rect(hinge, d, width * 0.95, 0.04 if hinge_at_start else -0.04)
        if space.clear(quad):
            color = _WOODS[0] * rng.uniform(0.9, 1.2) if rng.random() < 0.6 else np.array([0.92, 0.92, 0.9])
            pb.add(quad, 0.0, z1 - 0.01, FURNITURE, np.clip(color, 0, 1), 0 if color[0] < 0.8 else 2)
            space.take(quad)


def _add_wall_furniture(rng, cfg: SynthConfig, pb: _PrismBuilder, space: _FloorSpace, walls: np.ndarray,
                        n_boundary: int, ceiling: float) -> None:
    """Sofas, cabinets, beds, counters and the like against the boundary walls (few in an empty room)."""
    lens = np.linalg.norm(walls[:n_boundary, 2:] - walls[:n_boundary, :2], axis=1)
    lo, hi = cfg.furniture_count_range
    n_items = int(rng.integers(lo, hi + 1)) if hi > lo else lo
    if rng.random() < cfg.empty_room_prob:  # many tours are of empty homes for sale
        n_items = min(n_items, int(rng.integers(0, 3)))
    for _ in range(n_items * 3):
        if n_items <= 0:
            break
        kind = _WALL_ITEMS[int(rng.choice(len(_WALL_ITEMS), p=_WALL_ITEM_SHARES))]
        length, depth, height = (rng.uniform(*d) for d in _WALL_ITEM_DIMS[kind])
        height = min(height, ceiling - 0.1)
        k = int(rng.choice(n_boundary, p=lens / lens.sum()))
        if lens[k] < length + 0.1:
            continue
        a, b = walls[k, :2], walls[k, 2:]
        e = (b - a) / lens[k]
        nrm = np.array([-e[1], e[0]])
        gap = rng.uniform(0.005, 0.06)
        s = rng.uniform(0.02, lens[k] - length - 0.02)
        quad = _rect(a + e * s + nrm * gap, e, length, depth)
        if not space.free(quad, height):
            continue
        _add_wall_item(rng, pb, kind, a + e * s, e, nrm, gap, length, depth, height, ceiling)
        space.take(quad)
        n_items -= 1


def _add_wall_item(rng, pb: _PrismBuilder, kind: str, foot: np.ndarray, e: np.ndarray, nrm: np.ndarray, gap: float,
                   length: float, depth: float, height: float, ceiling: float) -> None:
    """The prisms of one wall piece standing ``gap`` off the wall from ``foot`` along ``e`` (``nrm`` into the room)."""
    quad = _rect(foot + nrm * gap, e, length, depth)
    color, mat = _material(rng, kind)
    if kind == "sofa":  # seat and back
        pb.add(_rect(foot + nrm * gap, e, length, 0.22), 0.0, height, FURNITURE, color, mat)
        pb.add(_rect(foot + nrm * (gap + 0.22), e, length, depth - 0.22), 0.0, 0.45, FURNITURE, color, mat)
    elif kind == "bed":
        pb.add(_rect(foot + nrm * gap, e, length, 0.08), 0.0, rng.uniform(0.9, 1.2), FURNITURE, *_material(rng, "cabinet"))
        pb.add(_rect(foot + nrm * (gap + 0.08), e, length, depth - 0.08), 0.0, height, FURNITURE,
               np.clip(rng.uniform(0.6, 0.95) * np.ones(3) * rng.uniform(0.9, 1.1, 3), 0, 1), 1)
    elif kind == "counter":
        pb.add(quad, 0.0, height - 0.04, FURNITURE, color, mat)
        pb.add(quad, height - 0.04, height, FURNITURE, *_countertop(rng))
        if rng.random() < 0.6 and ceiling > 2.3:  # upper cabinets: their underside is visible
            pb.add(_rect(foot + nrm * gap, e, length, 0.35), rng.uniform(1.4, 1.55), min(2.25, ceiling - 0.02),
                   FURNITURE, color, mat)
    else:
        pb.add(quad, 0.0, height, FURNITURE, color, mat)


def _add_free_standing(rng, cfg: SynthConfig, pb: _PrismBuilder, space: _FloorSpace, fp: Footprint) -> None:
    """Tables, kitchen islands (likelier in big rooms) and half walls, away from the walls."""
    big = fp.polygon.area > 25 or fp.kind == "open_plan"
    extras = []
    if rng.random() < (cfg.island_prob * (2 if big else 0.5)):
        extras.append("island")
    if rng.random() < cfg.half_wall_prob:
        extras.append("half_wall")
    extras += ["table"] * int(rng.integers(0, 3))
    minx, miny, maxx, maxy = fp.polygon.bounds
    for kind in extras:
        for _ in range(15):  # tries at a spot for it
            c = np.array([rng.uniform(minx, maxx), rng.uniform(miny, maxy)])
            ang = rng.choice([0.0, math.pi / 2]) + (rng.uniform(-0.6, 0.6) if rng.random() < 0.2 else 0.0)
            e = np.array([math.cos(ang), math.sin(ang)])
            L, D, H = _free_standing_size(rng, kind)
            n = np.array([-e[1], e[0]])
            p0 = c - e * L / 2 - n * D / 2
            quad = _rect(p0, e, L, D)
            if not space.free(quad, H) or Polygon(quad).distance(fp.polygon.exterior) < (0.0 if kind == "half_wall" else 0.5):
                continue
            _add_free_standing_item(rng, pb, kind, p0, e, L, D, H)
            space.take(quad)
            break


def _free_standing_size(rng, kind: str) -> Tuple[float, float, float]:
    """Length, depth and height (m) of an island, a half wall or a table (low or dining)."""
    if kind == "island":
        return rng.uniform(1.2, 2.6), rng.uniform(0.8, 1.1), rng.uniform(0.88, 0.95)
    if kind == "half_wall":
        return rng.uniform(1.0, 3.0), rng.uniform(0.1, 0.16), rng.uniform(0.85, 1.15)
    return rng.uniform(0.8, 2.0), rng.uniform(0.6, 1.0), rng.choice([rng.uniform(0.4, 0.48), rng.uniform(0.72, 0.77)])


def _add_free_standing_item(rng, pb: _PrismBuilder, kind: str, p0: np.ndarray, e: np.ndarray,
                            L: float, D: float, H: float) -> None:
    """The prisms of one free-standing piece whose footprint starts at ``p0`` along ``e``: a table top on four
    legs, an island with its countertop, or a half wall."""
    n = np.array([-e[1], e[0]])
    quad = _rect(p0, e, L, D)
    if kind == "table":
        color, mat = _material(rng, "table")
        pb.add(quad, H - 0.04, H, FURNITURE, color, mat)
        for fx, fy in ((0.04, 0.04), (L - 0.09, 0.04), (L - 0.09, D - 0.09), (0.04, D - 0.09)):
            pb.add(_rect(p0 + e * fx + n * fy, e, 0.05, 0.05), 0.0, H - 0.04, FURNITURE, color, mat)
    elif kind == "island":
        color, mat = _material(rng, "island")
        pb.add(quad, 0.0, H - 0.04, ISLAND, color, mat)
        pb.add(quad, H - 0.04, H, ISLAND, *_countertop(rng))
    else:
        pb.add(quad, 0.0, H, HALF_WALL, np.array([0.9, 0.9, 0.88]), 2)


def _lights(rng, poly: Polygon) -> np.ndarray:
    n = int(np.clip(round(poly.area / rng.uniform(8, 16)), 1, 6))
    inner = poly.buffer(-0.7)
    if inner.is_empty:
        inner = poly
    pts = []
    minx, miny, maxx, maxy = inner.bounds
    for _ in range(n * 20):
        if len(pts) >= n:
            break
        p = np.array([rng.uniform(minx, maxx), rng.uniform(miny, maxy)])
        if inner.contains(shapely.Point(p)) and all(np.linalg.norm(p - q) > 1.5 for q in pts):
            pts.append(p)
    if not pts:
        pts.append(np.asarray(poly.representative_point().coords[0]))
    return np.asarray(pts)


def make_scene(rng: np.random.Generator, cfg: SynthConfig, nonconvex: bool = False) -> Scene:
    """A furnished room. ``nonconvex`` favours shapes in which one camera cannot see everything."""
    weights = np.asarray(cfg.kind_weights, dtype=np.float64)
    if nonconvex:
        weights = weights * np.array([0.15 if k == "rect" else 1.0 for k in cfg.kinds])
    fp = sample_footprint(rng, cfg.kinds, weights, cfg.angled_prob, cfg.size_range,
                          extra_partition_prob=0.5 if nonconvex else 0.15)
    ceiling = float(rng.uniform(*cfg.ceiling_height_range))
    cam_h = float(rng.uniform(*cfg.camera_height_range))
    walls = fp.wall_segments()
    nb = len(fp.boundary_segments())
    decor = _sample_decor(rng, walls, nb, ceiling, cfg.doorway_share)
    # openings draw from their own stream so that every other choice of the scene stays as it was
    decor, annexes = _add_openings(rng.spawn(1)[0], cfg, fp, walls, nb, decor, ceiling)
    prisms = _place_furniture(rng, cfg, fp, walls, nb, decor, ceiling)
    obstacles = [LineString([p[:2], p[2:]]).buffer(cfg.wall_clearance) for p in fp.partitions]
    obstacles += [Polygon(q).buffer(cfg.furniture_clearance) for q, z0 in zip(prisms.polys, prisms.z0) if z0 < cam_h]
    free = fp.polygon.buffer(-cfg.wall_clearance)
    if obstacles:
        free = free.difference(unary_union(obstacles))
    return Scene(fp, walls, nb, ceiling, cam_h, prisms, decor, _lights(rng, fp.polygon), free, annexes)


def _sample_points(rng, region: Polygon, n: int) -> np.ndarray:
    """Up to ``n`` uniform points inside ``region`` (rejection from its bounds)."""
    if region.is_empty or region.area < 1e-3:
        return np.zeros((0, 2))
    minx, miny, maxx, maxy = region.bounds
    frac = region.area / max((maxx - minx) * (maxy - miny), 1e-9)
    m = int(n / max(frac, 0.05)) + 8
    pts = np.stack([rng.uniform(minx, maxx, m), rng.uniform(miny, maxy, m)], -1)
    inside = shapely.contains_xy(region, pts[:, 0], pts[:, 1])
    return pts[inside][:n]


def _joinable(a: Polygon, b: Polygon) -> bool:
    u = a.union(b)
    return u.geom_type == "Polygon" and sum(Polygon(r).area for r in u.interiors) < 1e-4


def _camera_pair(rng, scene: Scene, cfg: SynthConfig, target: str):
    """Rejection-sample two camera positions until their overlap falls in ``target``; best try otherwise."""
    pts = _sample_points(rng, scene.free_space, 4 * cfg.max_position_tries)
    if len(pts) < 2:
        return None
    best = None
    mid = {"high": 0.95, "medium": 0.7, "low": 0.25}[target]
    for t in range(cfg.max_position_tries):
        a = pts[rng.integers(len(pts))]
        d = np.linalg.norm(pts - a, axis=1)
        ok = d >= cfg.min_camera_distance
        if target == "high":  # nearby cameras see about the same area
            ok &= d <= max(cfg.min_camera_distance + 0.5, 3.0)
        elif target == "low":
            ok &= d >= np.quantile(d, 0.5)
        cand = np.flatnonzero(ok)
        if len(cand) == 0:
            continue
        b = pts[cand[rng.integers(len(cand))]]
        va = visibility_polygon(a, scene.walls)
        vb = visibility_polygon(b, scene.walls)
        ov = spatial_overlap(va, vb)
        if ov < cfg.min_overlap or not _joinable(va, vb):
            continue  # the joint layout must be one polygon without holes
        err = abs(ov - mid) if stratum_of(ov) != target else -1.0
        if best is None or err < best[0]:
            best = (err, a, b, va, vb, ov)
        if err < 0:
            break
    return best


def sample_pair_geometry(seed: int, config: Optional[SynthConfig] = None) -> PairGeometry:
    """Scene and camera pair for ``seed`` without rendering: ground truth only (fast)."""
    cfg = config or SynthConfig()
    rng = np.random.default_rng([int(seed), 0])
    p = np.asarray(cfg.strata_probs, dtype=np.float64)
    # golden-ratio sequence over seeds: any run of consecutive seeds holds the strata in close to
    # the configured shares, and each seed's stratum is still fixed by the seed alone
    u = (int(seed) * 0.6180339887498949 + 0.5) % 1.0
    target = STRATA[min(int(np.searchsorted(np.cumsum(p / p.sum()), u, side="right")), 2)]
    best = None
    for room_try in range(cfg.max_room_tries):
        scene = make_scene(rng, cfg, nonconvex=(target != "high"))
        res = _camera_pair(rng, scene, cfg, target)
        if res is None:
            continue
        if best is None or res[0] < best[0][0]:
            best = (res, scene)
        if res[0] < 0:
            break
    if best is None:
        raise RuntimeError(f"seed {seed}: no room with space for two cameras after {cfg.max_room_tries} tries")
    (_, a, b, va, vb, ov), scene = best
    yaw_a, yaw_b = rng.uniform(-math.pi, math.pi, 2)
    return PairGeometry(seed=int(seed), scene=scene, pose_a=np.array([a[0], a[1], yaw_a]),
                        pose_b=np.array([b[0], b[1], yaw_b]), visible_a=va, visible_b=vb, overlap=ov,
                        covisibility=covisibility(va, vb), target_stratum=target)
