"""Room footprints (metres, room frame): the floor-plan shapes real homes have.

A :class:`Footprint` is the room polygon plus its interior full-height walls
(partitions, the wall between two rooms joined through an opening) and the
headers (lintels) above wide openings. Partitions occlude the visible layout;
lintels sit above camera height and do not.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence, Tuple

import numpy as np
from shapely import affinity
from shapely.geometry import LineString, MultiLineString, Polygon, box
from shapely.geometry.polygon import orient
from shapely.ops import unary_union

KINDS = ("rect", "L", "T", "U", "Z", "joined", "open_plan")


@dataclass
class Footprint:
    """Room shape in metres. ``partitions`` (P, 4) are full-height interior walls x0, y0, x1, y1;
    ``lintels`` (Q, 5) are headers above openings: x0, y0, x1, y1, z_bottom (they reach the ceiling)."""

    polygon: Polygon
    partitions: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    lintels: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    kind: str = "rect"
    angled: bool = False

    def boundary_segments(self) -> np.ndarray:
        """Exterior edges (E, 4) in CCW order."""
        xy = np.asarray(self.polygon.exterior.coords)[:-1]
        return np.concatenate([xy, np.roll(xy, -1, axis=0)], 1)

    def wall_segments(self) -> np.ndarray:
        """All full-height walls (boundary edges then partitions), (S, 4)."""
        return np.concatenate([self.boundary_segments(), self.partitions.reshape(-1, 4)], 0)


def _clean(poly) -> Polygon:
    """A simple CCW polygon without collinear vertices (largest part if a union fell apart)."""
    if poly.geom_type == "MultiPolygon":
        poly = max(poly.geoms, key=lambda g: g.area)
    poly = Polygon(poly.exterior).buffer(0).simplify(1e-6)
    if poly.geom_type == "MultiPolygon":
        poly = max(poly.geoms, key=lambda g: g.area)
    return orient(Polygon(poly.exterior), 1.0)


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _rect_room(rng, size) -> Tuple[Polygon, list, list]:
    lo, hi = size
    top = 5.5 if rng.random() < 0.7 else 9.0  # mostly bedroom / bathroom sized, some large
    w, d = _u(rng, lo, min(hi, top)), _u(rng, lo, min(hi, top))
    return box(0, 0, w, d), [], []


def _l_room(rng, size):
    w, d = _u(rng, 3.0, min(size[1], 9.0)), _u(rng, 3.0, min(size[1], 8.0))
    cw, cd = w * _u(rng, 0.3, 0.65), d * _u(rng, 0.3, 0.65)
    return box(0, 0, w, d).difference(box(w - cw, d - cd, w + 1, d + 1)), [], []


def _t_room(rng, size):
    w, d1 = _u(rng, 4.5, min(size[1], 12.0)), _u(rng, 2.2, 4.5)
    ws, d2 = w * _u(rng, 0.3, 0.55), _u(rng, 2.0, 5.0)
    x0 = _u(rng, 0.15, 0.85 - ws / w) * w
    return unary_union([box(0, d2, w, d2 + d1), box(x0, 0, x0 + ws, d2 + 0.01)]), [], []


def _u_room(rng, size):
    w, d = _u(rng, 5.0, min(size[1], 12.0)), _u(rng, 4.0, min(size[1], 10.0))
    nw, nd = w * _u(rng, 0.25, 0.45), d * _u(rng, 0.3, 0.65)
    x0 = _u(rng, 0.25, 0.75 - nw / w) * w
    return box(0, 0, w, d).difference(box(x0, d - nd, x0 + nw, d + 1)), [], []


def _z_room(rng, size):
    w1, d1 = _u(rng, 2.5, 6.0), _u(rng, 2.2, 5.0)
    w2, d2 = _u(rng, 2.5, 6.0), _u(rng, 2.2, 5.0)
    ov = _u(rng, 1.2, min(w1, w2) * 0.8)
    x2 = w1 - ov
    return unary_union([box(0, 0, w1, d1), box(x2, d1 - 0.01, x2 + w2, d1 + d2)]), [], []


def _joined_rooms(rng, size):
    """Two rooms side by side sharing a wall with one wide opening (and often a header above it)."""
    w1, d1 = _u(rng, 2.5, 6.5), _u(rng, 2.5, 6.5)
    w2, d2 = _u(rng, 2.5, 6.5), _u(rng, 2.5, 6.5)
    y2 = _u(rng, -0.5 * d2, d1 - 1.5)
    ya, yb = max(0.0, y2), min(d1, y2 + d2)
    if yb - ya < 1.5:
        y2, ya, yb = 0.0, 0.0, min(d1, d2)
    poly = unary_union([box(0, 0, w1, d1), box(w1 - 1e-9, y2, w1 + w2, y2 + d2)])
    ow = _u(rng, 0.9, min(3.5, yb - ya - 0.2))
    oa = _u(rng, ya + 0.1, yb - 0.1 - ow)
    parts = []
    if oa - ya > 0.05:
        parts.append((w1, ya, w1, oa))
    if yb - (oa + ow) > 0.05:
        parts.append((w1, oa + ow, w1, yb))
    lintels = []
    if rng.random() < 0.65:
        lintels.append((w1, oa, w1, oa + ow, _u(rng, 2.0, 2.4)))
    return poly, parts, lintels


def _open_plan(rng, size):
    """A large space (rectangle or L) with one or two partition stubs from its walls."""
    w, d = _u(rng, 6.0, min(size[1], 15.0)), _u(rng, 4.5, min(size[1], 10.0))
    poly = box(0, 0, w, d)
    if rng.random() < 0.4:
        poly = poly.difference(box(w * _u(rng, 0.55, 0.8), d * _u(rng, 0.55, 0.8), w + 1, d + 1))
    return poly, _partition_stubs(rng, _clean(poly), int(rng.integers(1, 3))), []


def _partition_stubs(rng, poly: Polygon, n: int) -> list:
    """Full-height walls running from a boundary edge into the room, perpendicular to it."""
    segs = []
    edges = np.asarray(poly.exterior.coords)
    lens = np.linalg.norm(np.diff(edges, axis=0), axis=1)
    for _ in range(n * 4):
        if len(segs) >= n:
            break
        k = int(rng.choice(len(lens), p=lens / lens.sum()))
        if lens[k] < 3.0:
            continue
        a, b = edges[k], edges[k + 1]
        e = (b - a) / lens[k]
        nrm = np.array([-e[1], e[0]])  # inward for a CCW polygon
        t = _u(rng, 1.2, lens[k] - 1.2)
        p0 = a + e * t
        # depth of the room along the inward normal from p0
        far = LineString([p0 + nrm * 1e-3, p0 + nrm * 50]).intersection(poly)
        depth = far.length if not far.is_empty else 0.0
        if depth < 2.5:
            continue
        length = _u(rng, 0.8, depth * 0.6)
        seg = (p0[0], p0[1], p0[0] + nrm[0] * length, p0[1] + nrm[1] * length)
        if any(LineString([s[:2], s[2:]]).distance(LineString([seg[:2], seg[2:]])) < 1.0 for s in segs):
            continue
        segs.append(seg)
    return segs


_BUILDERS = {"rect": _rect_room, "L": _l_room, "T": _t_room, "U": _u_room, "Z": _z_room,
             "joined": _joined_rooms, "open_plan": _open_plan}


def _chamfer(rng, poly: Polygon) -> Polygon:
    """Cut one convex corner with an angled wall."""
    xy = np.asarray(poly.exterior.coords)[:-1]
    n = len(xy)
    order = rng.permutation(n)
    for k in order:
        p, a, b = xy[k], xy[k - 1], xy[(k + 1) % n]
        e1, e2 = a - p, b - p
        l1, l2 = np.linalg.norm(e1), np.linalg.norm(e2)
        if (-e1[0] * e2[1] + e1[1] * e2[0]) <= 0 or min(l1, l2) < 1.5:  # concave corner or short edges
            continue
        c1, c2 = _u(rng, 0.5, min(2.5, 0.45 * l1)), _u(rng, 0.5, min(2.5, 0.45 * l2))
        tri = Polygon([p + (p - a) * 0.01 + (p - b) * 0.01, p + e1 / l1 * c1, p + e2 / l2 * c2])
        out = _clean(poly.difference(tri))
        if out.area > 0.7 * poly.area:
            return out
    return poly


def _clip_segments(segs: Sequence, poly: Polygon, min_len: float, extra: int = 0) -> np.ndarray:
    out = []
    grown = poly.buffer(1e-6)
    for s in segs:
        g = LineString([s[:2], s[2:4]]).intersection(grown)
        parts = g.geoms if isinstance(g, MultiLineString) else [g]
        for p in parts:
            if p.geom_type == "LineString" and p.length >= min_len:
                c = np.asarray(p.coords)
                out.append(list(c[0]) + list(c[-1]) + list(s[4:4 + extra]))
    return np.asarray(out, dtype=np.float64).reshape(-1, 4 + extra)


def sample_footprint(rng: np.random.Generator, kinds: Sequence[str], weights: Sequence[float],
                     angled_prob: float, size_range: Tuple[float, float] = (2.2, 15.0),
                     extra_partition_prob: float = 0.15) -> Footprint:
    """A footprint no wider than ``size_range[1]`` (redrawn up to 8 times, see :func:`_sample_footprint`)."""
    for _ in range(8):
        fp = _sample_footprint(rng, kinds, weights, angled_prob, size_range, extra_partition_prob)
        x0, y0, x1, y1 = fp.polygon.bounds
        if max(x1 - x0, y1 - y0) <= size_range[1]:
            break
    return fp


def _sample_footprint(rng: np.random.Generator, kinds: Sequence[str], weights: Sequence[float],
                      angled_prob: float, size_range: Tuple[float, float],
                      extra_partition_prob: float) -> Footprint:
    """Draw a footprint of one of ``kinds`` (probabilities ``weights``); ``angled_prob`` of them get
    non-Manhattan walls (a cut corner, or the whole plan sheared)."""
    w = np.asarray(weights, dtype=np.float64)
    kind = str(kinds[int(rng.choice(len(kinds), p=w / w.sum()))])
    poly, parts, lintels = _BUILDERS[kind](rng, size_range)
    poly = _clean(poly)
    if kind not in ("open_plan", "joined") and rng.random() < extra_partition_prob:
        parts = parts + _partition_stubs(rng, poly, 1)
    angled = bool(rng.random() < angled_prob)
    if angled:
        if rng.random() < 0.6:
            poly = _chamfer(rng, poly)
            if rng.random() < 0.3:
                poly = _chamfer(rng, poly)
        else:
            # shear: two opposite walls stay parallel, the others lean by 10-30 degrees
            ang = math.radians(_u(rng, 10, 30)) * (1 if rng.random() < 0.5 else -1)
            k = math.tan(ang)
            poly = _clean(affinity.skew(poly, xs=math.degrees(ang), origin=(0, 0)))
            parts = [(x0 + k * y0, y0, x1 + k * y1, y1) for x0, y0, x1, y1 in parts]
            lintels = [(x0 + k * y0, y0, x1 + k * y1, y1, z) for x0, y0, x1, y1, z in lintels]
    # centre the room on the origin so coordinates stay small
    c = np.asarray(poly.centroid.coords[0])
    poly = _clean(affinity.translate(poly, -c[0], -c[1]))
    sh = np.array([c[0], c[1], c[0], c[1]])
    parts = [tuple(np.asarray(p[:4]) - sh) for p in parts]
    lintels = [tuple(np.asarray(l[:4]) - sh) + (l[4],) for l in lintels]
    return Footprint(polygon=poly, partitions=_clip_segments(parts, poly, 0.3),
                     lintels=_clip_segments(lintels, poly, 0.3, extra=1), kind=kind, angled=angled)
