"""Top-down floor mask -> layout polygon ("Mostly Manhattan" and plain Douglas-Peucker).

The model predicts an (S, S) floor probability in the anchor's top-down view
(CONVENTIONS section 5). This module turns it into a polygon in camera-height
units, anchor frame, counter-clockwise, no repeated closing vertex:

1. threshold, take the largest external contour (holes and smaller blobs are
   ignored), in floor coordinates through :class:`TopDownGrid`;
2. Douglas-Peucker (OpenCV ``approxPolyDP``);
3. ``mostly_manhattan`` (the paper's post-processing): find the dominant wall
   orientation (length-weighted histogram of wall angles modulo 90 degrees),
   snap every wall within ``gamma`` of the dominant axes to them, keep the
   others, refit every wall as a line through its contour points and put the
   corners where consecutive wall lines meet; then drop duplicate, colinear
   and spike vertices. ``method="douglas_peucker"`` stops after step 2
   (AtlantaNet's post-processing, kept for comparison).

Contour points of a mask lie on the centres of its boundary pixels, half a
pixel inside the true boundary on average; both methods push the walls out by
``boundary_offset_px`` (0.5 by default) to remove that bias.

Bad masks (empty, NaN, tiny blobs) give an empty (0, 2) polygon and a reason,
never an exception. Wrong shapes or unknown options are programming errors and
raise ``ValueError``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import List, Optional, Sequence

import cv2
import numpy as np
from shapely.geometry import Polygon, box
from shapely.geometry.polygon import orient
from shapely.validation import make_valid

from ..geometry.polygons import largest_polygon, signed_area  # noqa: F401 - signed_area: part of this interface
from ..geometry.topdown import TopDownGrid

METHODS = ("mostly_manhattan", "douglas_peucker")


@dataclass
class PolygonResult:
    """A layout polygon (N, 2), camera-height units, anchor frame, CCW; empty (0, 2) with a ``reason``.

    ``touches_border`` says the floor region reaches the edge of the top-down view
    (the layout is then cut at the view's edge); ``n_components`` counts the
    floor blobs found (only the largest is used).
    """

    polygon: np.ndarray
    reason: Optional[str] = None
    touches_border: bool = False
    n_components: int = 0

    @property
    def ok(self) -> bool:
        return len(self.polygon) >= 3


def _empty(reason: str, n_components: int = 0) -> PolygonResult:
    return PolygonResult(np.zeros((0, 2), np.float64), reason, False, n_components)


# ----------------------------------------------------------------------------- small polygon helpers


def clean_ring(poly: np.ndarray, tol: float = 1e-9, colinear_deg: float = 1.0) -> np.ndarray:
    """Drop duplicate, colinear and spike vertices of a closed ring until none is left.

    ``tol`` is the distance below which two vertices are the same point;
    a vertex whose turn is within ``colinear_deg`` of straight (colinear) or
    of a full reversal (a spike) is removed.
    """
    p = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
    if len(p) > 1 and np.linalg.norm(p[0] - p[-1]) <= tol:
        p = p[:-1]
    sin_tol = math.sin(math.radians(colinear_deg))
    changed = True
    while changed and len(p) >= 3:
        changed = False
        # duplicates (including the closing vertex)
        d = np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1)
        keep = d > tol
        if not keep.all():
            p = p[keep]
            changed = True
            continue
        a = p - np.roll(p, 1, axis=0)  # incoming edge
        b = np.roll(p, -1, axis=0) - p  # outgoing edge
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cross = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / (na * nb)
        # colinear (straight on) or spike (doubling back): |sin| small; both removable
        bad = np.abs(cross) < sin_tol
        if bad.any():
            # remove one vertex at a time so that a run of bad vertices is re-examined
            p = np.delete(p, int(np.flatnonzero(bad)[0]), axis=0)
            changed = True
    if len(p) < 3:
        return np.zeros((0, 2), np.float64)
    return p


def finalize_ring(poly: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """A simple CCW ring without repeated vertices: cleaned, made valid (largest part), oriented."""
    p = clean_ring(poly, tol)
    if len(p) < 3:
        return np.zeros((0, 2), np.float64)
    shape = Polygon(p)
    if not shape.is_valid:
        shape = largest_polygon(make_valid(shape))
        if shape is None:
            return np.zeros((0, 2), np.float64)
        p = clean_ring(np.asarray(shape.exterior.coords), tol)
        if len(p) < 3:
            return np.zeros((0, 2), np.float64)
        shape = Polygon(p)
    if shape.area <= 0:
        return np.zeros((0, 2), np.float64)
    shape = orient(shape, sign=1.0)
    return clean_ring(np.asarray(shape.exterior.coords)[:-1], tol)


def offset_ring(poly: np.ndarray, distance: float) -> np.ndarray:
    """Push every edge of a ring outwards by ``distance`` (mitred corners), via shapely."""
    if distance == 0 or len(poly) < 3:
        return np.asarray(poly, dtype=np.float64)
    grown = largest_polygon(Polygon(poly).buffer(distance, join_style="mitre", mitre_limit=10.0))
    if grown is None:
        return np.asarray(poly, dtype=np.float64)
    return np.asarray(orient(grown, 1.0).exterior.coords)[:-1]


# ----------------------------------------------------------------------------- Douglas-Peucker


def _perimeter(ring: np.ndarray) -> float:
    return float(np.linalg.norm(ring - np.roll(ring, -1, axis=0), axis=1).sum())


def _dp_indices(ring: np.ndarray, epsilon: float) -> np.ndarray:
    """Indices into ``ring`` of the vertices ``cv2.approxPolyDP`` keeps, in ring order."""
    pts = np.ascontiguousarray(ring, dtype=np.float32).reshape(-1, 1, 2)
    approx = cv2.approxPolyDP(pts, float(epsilon), True).reshape(-1, 2)
    flat = pts.reshape(-1, 2)
    n = len(flat)
    out: List[int] = []
    start = None
    for q in approx:
        hits = np.flatnonzero(np.all(flat == q, axis=1))
        if len(hits) == 0:  # cannot happen for approxPolyDP, which keeps input points
            continue
        if start is None:
            idx = int(hits[0])
            start = idx
        else:
            # next occurrence going forwards along the ring (contours may revisit a pixel)
            fwd = (hits - out[-1]) % n
            fwd[fwd == 0] = n
            idx = int(hits[int(np.argmin(fwd))])
        if not out or idx != out[-1]:
            out.append(idx)
    if len(out) > 1 and out[-1] == out[0]:
        out.pop()
    # keep them increasing along the ring starting from the first
    arr = np.asarray(out, dtype=np.int64)
    if len(arr):
        order = np.argsort((arr - arr[0]) % n, kind="stable")
        arr = arr[order]
    return arr


def douglas_peucker(
    points_xy: np.ndarray, epsilon: Optional[float] = None, epsilon_rel: float = 0.005
) -> np.ndarray:
    """Douglas-Peucker simplification of a closed ring (N, 2) with ``cv2.approxPolyDP``.

    ``epsilon`` is the tolerance in the points' unit; when None it is
    ``epsilon_rel`` x the ring's perimeter (AtlantaNet's 0.005 by default).
    Returns the kept vertices (M, 2) in ring order, same orientation as the input.
    """
    ring = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    if len(ring) < 3:
        return ring.copy()
    eps = float(epsilon) if epsilon is not None else epsilon_rel * _perimeter(ring)
    idx = _dp_indices(ring, eps)
    return ring[idx]


# ----------------------------------------------------------------------------- Mostly Manhattan


@dataclass
class _Wall:
    point: np.ndarray  # a point on the wall's line
    direction: np.ndarray  # unit vector, along the ring (CCW)
    support: np.ndarray  # (K, 2) points the line was fitted to
    start: np.ndarray  # where the wall starts on the simplified ring (the junction with the previous wall)
    length: float
    snapped: bool = False
    axis: int = -1  # which dominant axis (0: theta0, 1: theta0 + 90 deg) when snapped
    connector: bool = False  # inserted between two parallel walls, not fitted to the contour


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else np.array([1.0, 0.0])


def _pca_direction(points: np.ndarray, hint: np.ndarray) -> np.ndarray:
    c = points - points.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    d = vt[0]
    return d if np.dot(d, hint) >= 0 else -d


def _angle(d: np.ndarray) -> float:
    return math.atan2(float(d[1]), float(d[0]))


def _wrap_period(a: np.ndarray | float, period: float) -> np.ndarray | float:
    """Wrap to [-period/2, period/2)."""
    return (a + period / 2.0) % period - period / 2.0


def dominant_orientation(directions: np.ndarray, weights: np.ndarray, gamma_deg: float = 10.0, bin_deg: float = 1.0) -> float:
    """Dominant wall orientation theta0 in [0, pi/2) from unit wall directions and length weights.

    A length-weighted histogram of angles modulo 90 degrees (circular, smoothed
    over +-gamma/2) gives the peak; weighted circular means of the walls within
    gamma, gamma/2 and gamma/4 of it refine it.
    """
    ang = np.arctan2(directions[:, 1], directions[:, 0]) % (math.pi / 2.0)
    w = np.asarray(weights, dtype=np.float64)
    nb = max(1, int(round(90.0 / bin_deg)))
    hist = np.bincount(np.minimum((ang / (math.pi / 2.0) * nb).astype(int), nb - 1), weights=w, minlength=nb)
    half = max(0, int(round(gamma_deg / 2.0 / bin_deg)))
    kernel = np.ones(2 * half + 1)
    padded = np.concatenate([hist[-half:] if half else hist[:0], hist, hist[:half]])
    smooth = np.convolve(padded, kernel, mode="valid")
    peak = (np.argmax(smooth) + 0.5) * (math.pi / 2.0) / nb
    # refine with a shrinking window so that walls a few degrees off (to be snapped) do not pull it
    theta = float(peak)
    for window in (gamma_deg, gamma_deg / 2.0, max(gamma_deg / 4.0, 1.0)):
        near = np.abs(_wrap_period(ang - theta, math.pi / 2.0)) <= math.radians(window)
        if not near.any():
            break
        z = np.sum(w[near] * np.exp(4j * ang[near]))
        theta = float((np.angle(z) / 4.0) % (math.pi / 2.0))
    return theta


def _line_intersection(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray) -> Optional[np.ndarray]:
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-12:
        return None
    diff = p2 - p1
    t = (diff[0] * d2[1] - diff[1] * d2[0]) / den
    return p1 + t * d1


def _trim_support(seg: np.ndarray, a: np.ndarray, b: np.ndarray, trim: float) -> np.ndarray:
    """Contour points of a wall without those near its end vertices (corners are rounded in masks)."""
    if trim <= 0 or len(seg) < 5:
        return seg
    keep = (np.linalg.norm(seg - a, axis=1) > trim) & (np.linalg.norm(seg - b, axis=1) > trim)
    return seg[keep] if keep.sum() >= 3 else seg


def _merge_one(walls: List[_Wall], cos_par: float, merge_dist: float) -> bool:
    """Merge the first pair of consecutive walls that are parallel and on one line; False if none."""
    for k in range(len(walls)):
        w0, w1 = walls[k], walls[(k + 1) % len(walls)]
        if float(np.dot(w0.direction, w1.direction)) < cos_par:
            continue
        normal = np.array([-w0.direction[1], w0.direction[0]])
        if abs(float(np.dot(w1.point - w0.point, normal))) >= merge_dist:
            continue
        sup = np.concatenate([w0.support, w1.support])
        if w0.snapped or w1.snapped:
            keep = w0 if (w0.snapped and (not w1.snapped or w0.length >= w1.length)) else w1
            direction, snapped, axis = keep.direction, True, keep.axis
        else:
            direction = _pca_direction(sup, w0.direction) if len(sup) >= 5 else w0.direction
            snapped, axis = False, -1
        walls[k] = _Wall(point=sup.mean(0), direction=direction, support=sup, start=w0.start,
                         length=w0.length + w1.length, snapped=snapped, axis=axis)
        del walls[(k + 1) % len(walls)]
        return True
    return False


@dataclass(frozen=True)
class MostlyManhattanConfig:
    """Options of :func:`mostly_manhattan`; lengths and areas in the polygon's unit.

    gamma_deg:        walls within gamma of the dominant axes are snapped to them; the others kept.
    offset:           push every wall out by this distance (e.g. half a pixel for mask contours).
    merge_dist:       consecutive parallel walls closer than this are merged into one
                      (None: 1 % of the perimeter); farther ones get a connecting wall.
    min_wall:         walls that end up shorter than this are dropped (mask noise), shortest first.
    snap_dist:        a wall beyond gamma is still snapped when that moves its ends by less
                      than this (short noisy walls).
    min_cut_area:     a non-Manhattan wall whose removal (neighbours extended to meet) changes the
                      area by less than this is a rounded corner and is dropped.
    trim:             contour points within this distance of a corner are left out of the fit.
    parallel_deg:     walls within this angle count as parallel.
    max_corner_shift: a corner that lands farther than this from where the two walls met
                      is bevelled instead (None: 10 % of the perimeter).
    theta0:           force the dominant orientation (radians) instead of estimating it.
    """

    gamma_deg: float = 10.0
    offset: float = 0.0
    merge_dist: Optional[float] = None
    min_wall: float = 0.0
    snap_dist: float = 0.0
    min_cut_area: float = 0.0
    trim: float = 0.0
    parallel_deg: float = 3.0
    max_corner_shift: Optional[float] = None
    theta0: Optional[float] = None


def mostly_manhattan(
    polygon_xy: np.ndarray,
    config: MostlyManhattanConfig = MostlyManhattanConfig(),
    *,
    contour: Optional[np.ndarray] = None,
    contour_indices: Optional[Sequence[int]] = None,
) -> np.ndarray:
    """The paper's "Mostly Manhattan" regularisation of a simplified polygon (M, 2).

    polygon_xy:      Douglas-Peucker vertices of the ring (either orientation).
    config:          the options (:class:`MostlyManhattanConfig`).
    contour:         optional dense ring (N, 2) the polygon was simplified from, with
    contour_indices: the index of each polygon vertex in it; each wall's line is then
                     fitted through its contour points (else through its end points).

    Returns a CCW ring (K, 2) in the input's unit, no repeated vertices; (0, 2) if degenerate.
    """
    if not isinstance(config, MostlyManhattanConfig):
        raise TypeError(f"mostly_manhattan: config must be a MostlyManhattanConfig, got {type(config).__name__}")
    poly = np.asarray(polygon_xy, dtype=np.float64).reshape(-1, 2)
    if len(poly) < 3 or not np.isfinite(poly).all():
        return np.zeros((0, 2), np.float64)
    poly, contour, cidx = _ccw_ring_with_contour(poly, contour, contour_indices)
    perim = _perimeter(poly)
    if perim <= 0:
        return np.zeros((0, 2), np.float64)
    merge_dist = 0.01 * perim if config.merge_dist is None else config.merge_dist
    max_corner_shift = 0.1 * perim if config.max_corner_shift is None else config.max_corner_shift

    walls = _fit_walls(poly, contour, cidx, config.trim)
    if len(walls) < 3:
        return np.zeros((0, 2), np.float64)
    _snap_walls(walls, config)
    _simplify_walls(walls, config, merge_dist, max_corner_shift)
    if len(walls) < 3:
        return np.zeros((0, 2), np.float64)
    return _corners_of(walls, config.offset, max_corner_shift, perim)


def _ccw_ring_with_contour(poly: np.ndarray, contour: Optional[np.ndarray],
                           contour_indices: Optional[Sequence[int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(polygon, dense contour, index of each polygon vertex in it), all counter-clockwise.

    Without a contour the polygon is its own contour. Working on the CCW ring makes "outwards" the
    right-hand side of every wall.
    """
    if contour is not None:
        if contour_indices is None or len(contour_indices) != len(poly):
            raise ValueError("mostly_manhattan: contour_indices must give one contour index per polygon vertex")
        contour = np.asarray(contour, dtype=np.float64).reshape(-1, 2)
        cidx = np.asarray(contour_indices, dtype=np.int64)
    else:
        contour = poly
        cidx = np.arange(len(poly))
    n = len(contour)
    if signed_area(poly) < 0:
        contour = contour[::-1].copy()
        cidx = (n - 1 - cidx)[::-1]
        poly = poly[::-1].copy()
        order = np.argsort((cidx - cidx[0]) % n, kind="stable")
        cidx, poly = cidx[order], poly[order]
    return poly, contour, cidx


def _fit_walls(poly: np.ndarray, contour: np.ndarray, cidx: np.ndarray, trim: float) -> List[_Wall]:
    """Step 1: one wall per simplified edge, its line fitted to the edge's contour points."""
    n, m = len(contour), len(poly)
    walls: List[_Wall] = []
    for k in range(m):
        a, b = poly[k], poly[(k + 1) % m]
        i0, i1 = int(cidx[k]), int(cidx[(k + 1) % m])
        if i1 <= i0:
            i1 += n
        seg = contour[np.arange(i0, i1 + 1) % n]
        length = float(np.linalg.norm(b - a))
        if length <= 0:
            continue
        edge_dir = _unit(b - a)
        support = _trim_support(seg, a, b, trim)
        fitted = _pca_direction(support, edge_dir) if len(support) >= 5 else edge_dir
        walls.append(_Wall(point=support.mean(0), direction=fitted, support=support, start=a.copy(), length=length))
    return walls


def _snap_walls(walls: List[_Wall], config: MostlyManhattanConfig) -> None:
    """Step 2: the dominant orientation, and every wall near its axes (or short enough) snapped to them."""
    dirs = np.stack([w.direction for w in walls])
    lens = np.array([w.length for w in walls])
    gamma_deg = config.gamma_deg
    th0 = dominant_orientation(dirs, lens, gamma_deg) if config.theta0 is None else float(config.theta0) % (math.pi / 2.0)
    gamma = math.radians(gamma_deg)
    for w in walls:
        ang = _angle(w.direction)
        dev = float(_wrap_period(ang - th0, math.pi / 2.0))
        if abs(dev) <= gamma or w.length * abs(math.sin(dev)) < config.snap_dist:
            snapped = ang - dev
            w.direction = np.array([math.cos(snapped), math.sin(snapped)])
            w.snapped = True
            w.axis = int(round((snapped - th0) / (math.pi / 2.0))) % 2


def _simplify_walls(walls: List[_Wall], config: MostlyManhattanConfig, merge_dist: float,
                    max_corner_shift: float) -> None:
    """Step 3: merge parallel neighbours on one line, join parallel neighbours on different lines with a
    perpendicular wall, drop the shortest wall below min_wall or a rounded corner; until none applies."""
    cos_par = math.cos(math.radians(config.parallel_deg))
    for _ in range(4 * len(walls) + 8):
        if len(walls) <= 3:
            break
        if _merge_one(walls, cos_par, merge_dist):
            continue
        if _connect_one(walls, cos_par):
            continue
        i = _wall_to_drop(walls, config, max_corner_shift)
        if i is None:
            break
        nxt = walls[(i + 1) % len(walls)]
        nxt.start = 0.5 * (walls[i].start + nxt.start)  # the neighbours now meet mid-way
        del walls[i]


def _wall_to_drop(walls: List[_Wall], config: MostlyManhattanConfig, max_corner_shift: float) -> Optional[int]:
    """The shortest wall below min_wall, else a non-Manhattan wall cutting a corner by less than
    min_cut_area (a rounded corner); None when there is neither."""
    lengths = _wall_lengths(walls, max_corner_shift)
    cand = [i for i in range(len(walls)) if lengths[i] < config.min_wall and not walls[i].connector]
    if cand:
        return min(cand, key=lambda j: lengths[j])
    min_cut_area = config.min_cut_area
    cuts = _corner_cut_areas(walls, max_corner_shift) if min_cut_area > 0 else np.full(len(walls), np.inf)
    i = int(np.argmin(cuts))
    return i if cuts[i] < min_cut_area else None


def _corners_of(walls: List[_Wall], offset: float, max_corner_shift: float, perim: float) -> np.ndarray:
    """Step 4: push the walls out by ``offset`` and put the corners where consecutive wall lines meet."""
    if offset:
        for w in walls:
            w.point = w.point + offset * np.array([w.direction[1], -w.direction[0]])
    verts: List[np.ndarray] = []
    for k in range(len(walls)):
        verts.extend(_corner(walls[k - 1], walls[k], max_corner_shift))
    return finalize_ring(np.stack(verts), tol=1e-9 + 1e-6 * perim)


def _corner(w0: _Wall, w1: _Wall, max_shift: float) -> List[np.ndarray]:
    """Corner between consecutive walls: their lines' intersection, or a bevel when that is ill-conditioned."""
    q = _line_intersection(w0.point, w0.direction, w1.point, w1.direction)
    j = w1.start
    if q is not None and np.linalg.norm(q - j) <= max_shift:
        return [q]
    return [w0.point + np.dot(j - w0.point, w0.direction) * w0.direction,
            w1.point + np.dot(j - w1.point, w1.direction) * w1.direction]


def _wall_lengths(walls: List[_Wall], max_shift: float) -> np.ndarray:
    """Signed length of every wall between its two corners (negative: the wall runs backwards)."""
    out = np.empty(len(walls))
    for k, w in enumerate(walls):
        s = _corner(walls[k - 1], w, max_shift)[-1]
        e = _corner(w, walls[(k + 1) % len(walls)], max_shift)[0]
        out[k] = float(np.dot(e - s, w.direction))
    return out


def _corner_cut_areas(walls: List[_Wall], max_shift: float) -> np.ndarray:
    """Area each non-snapped wall cuts off the corner its neighbours would make (inf where not applicable)."""
    out = np.full(len(walls), np.inf)
    for k, w in enumerate(walls):
        if w.snapped or w.connector:
            continue
        w0, w2 = walls[k - 1], walls[(k + 1) % len(walls)]
        q = _line_intersection(w0.point, w0.direction, w2.point, w2.direction)
        if q is None or np.linalg.norm(q - w.start) > max_shift:
            continue
        s = _corner(w0, w, max_shift)[-1]
        e = _corner(w, w2, max_shift)[0]
        out[k] = 0.5 * abs(float((e - s)[0] * (q - s)[1] - (e - s)[1] * (q - s)[0]))
    return out


def _connect_one(walls: List[_Wall], cos_par: float) -> bool:
    """Insert a perpendicular wall between the first pair of parallel neighbours; False if none."""
    for k in range(len(walls)):
        w0, w1 = walls[k], walls[(k + 1) % len(walls)]
        if abs(float(np.dot(w0.direction, w1.direction))) < cos_par:
            continue
        normal = np.array([-w0.direction[1], w0.direction[0]])
        side = float(np.dot(w1.point - w0.point, normal))
        j = w1.start
        walls.insert(k + 1, _Wall(point=j.copy(), direction=normal * (1.0 if side >= 0 else -1.0), support=j[None, :].copy(),
                                  start=j.copy(), length=abs(side), snapped=w0.snapped,
                                  axis=(1 - w0.axis) if w0.snapped else -1, connector=True))
        return True
    return False


# ----------------------------------------------------------------------------- mask -> polygon


def _largest_contour(binary: np.ndarray) -> tuple[Optional[np.ndarray], int, float]:
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None, 0, 0.0
    areas = [cv2.contourArea(c) for c in contours]
    k = int(np.argmax(areas))
    return contours[k].reshape(-1, 2), len(contours), float(areas[k])


@dataclass(frozen=True)
class MaskPolygonConfig:
    """Options of :func:`mask_to_polygon` beyond the method, threshold and gamma; sizes in mask pixels.

    epsilon_px / epsilon_rel: Douglas-Peucker tolerance in pixels, or relative to the
                  contour's perimeter. Defaults (both None): douglas_peucker 0.005 x perimeter;
                  mostly_manhattan max(4 px, 0.005 x perimeter) (walls are refitted to
                  the contour afterwards, so a coarse tolerance costs no accuracy).
    min_area_px:  a largest blob smaller than this (pixels) gives no polygon.
    boundary_offset_px: walls are pushed out by this much (contours run through
                  boundary pixel centres, half a pixel inside the region).
    min_wall_px, merge_px, snap_px, min_cut_px2 (mostly_manhattan only): walls
                  shorter than min_wall_px are dropped; parallel neighbours closer than
                  merge_px merged; walls beyond gamma snapped anyway when that moves their
                  ends by less than snap_px; non-Manhattan walls cutting a corner by less
                  than min_cut_px2 (rounded corners) dropped.
    open_px:      radius of a morphological opening before the contour (0: none).
    """

    epsilon_px: Optional[float] = None
    epsilon_rel: Optional[float] = None
    min_area_px: float = 20.0
    boundary_offset_px: float = 0.5
    min_wall_px: float = 5.0
    merge_px: float = 2.0
    snap_px: float = 1.5
    min_cut_px2: float = 20.0
    open_px: int = 0


def mask_to_polygon(
    mask_or_prob: np.ndarray,
    grid: TopDownGrid,
    method: str = "mostly_manhattan",
    threshold: float = 0.5,
    gamma_deg: float = 10.0,
    *,
    config: MaskPolygonConfig = MaskPolygonConfig(),
) -> PolygonResult:
    """Layout polygon of the largest floor region of a top-down mask or probability map.

    mask_or_prob: (S, S) bool mask (used as given) or numeric map whose pixels > threshold
                  are floor (NaN counts as not floor; a 0/255 mask wants threshold 127),
                  S = grid.size, CONVENTIONS section 5 pixels; (1, S, S) and (S, S, 1) accepted.
    grid:         the top-down view the mask lives in (pixel <-> floor conversion).
    method:       "mostly_manhattan" (the paper's) or "douglas_peucker" (AtlantaNet's).
    gamma_deg:    Manhattan snapping threshold (mostly_manhattan only).
    config:       the other options (:class:`MaskPolygonConfig`).

    Returns PolygonResult: polygon (N, 2) in camera-height units, anchor frame, CCW,
    no repeated vertex; or an empty (0, 2) polygon and the reason.
    """
    if method not in METHODS:
        raise ValueError(f"mask_to_polygon: unknown method {method!r}; expected one of {METHODS}")
    if not isinstance(config, MaskPolygonConfig):
        raise TypeError(f"mask_to_polygon: config must be a MaskPolygonConfig, got {type(config).__name__}")
    binary = _floor_binary(_as_square_map(mask_or_prob, grid), threshold, config.open_px)
    if isinstance(binary, PolygonResult):
        return binary

    contour_cr, n_comp, area_px = _largest_contour(binary)
    if contour_cr is None:
        return _empty(f"no floor pixel above threshold {threshold}")
    # contourArea of a blob is measured between boundary pixel centres; count pixels instead
    label_area = area_px + 0.5 * len(contour_cr) + 1.0
    if label_area < config.min_area_px or len(contour_cr) < 3 or area_px <= 0:
        return _empty(
            f"largest floor blob is too small (about {label_area:.0f} px, minimum {config.min_area_px:g} px)", n_comp
        )
    s = grid.size
    touches = bool(
        (contour_cr[:, 0].min() == 0) or (contour_cr[:, 1].min() == 0) or (contour_cr[:, 0].max() == s - 1) or (contour_cr[:, 1].max() == s - 1)
    )
    # OpenCV gives (x = column, y = row); to floor points (x forward, y left) in camera heights
    dense = grid.mask_contour_to_floor(contour_cr[:, ::-1].astype(np.float64))
    if signed_area(dense) < 0:  # image -> floor is a reflection; work on the CCW ring
        dense = dense[::-1].copy()
    if method == "douglas_peucker":
        poly = _douglas_peucker_layout(dense, grid.pixel_size, config)
    else:
        poly = _mostly_manhattan_layout(dense, grid.pixel_size, gamma_deg, config)
        if poly is None:
            return _empty("floor contour collapses to fewer than 3 vertices after simplification", n_comp)
    poly = _clip_to_view(poly, grid)
    if len(poly) < 3:
        return _empty("floor contour degenerates to a polygon without area", n_comp)
    return PolygonResult(poly, None, touches, n_comp)


def _as_square_map(mask_or_prob: np.ndarray, grid: TopDownGrid) -> np.ndarray:
    """The (S, S) map of a mask given as (S, S), (1, S, S) or (S, S, 1); ValueError for any other shape."""
    arr = np.asarray(mask_or_prob)
    if arr.ndim == 3 and 1 in (arr.shape[0], arr.shape[-1]):
        arr = arr.reshape(arr.shape[:2] if arr.shape[-1] == 1 else arr.shape[1:])
    if arr.ndim != 2 or arr.shape != (grid.size, grid.size):
        raise ValueError(
            f"mask_to_polygon: mask has shape {arr.shape}, expected ({grid.size}, {grid.size}) for this TopDownGrid"
        )
    return arr


def _floor_binary(arr: np.ndarray, threshold: float, open_px: int) -> np.ndarray | PolygonResult:
    """The floor pixels (uint8 0/1) of a bool mask or a probability map, opened by ``open_px``; or the
    empty result that says why there are none."""
    if arr.dtype == bool:
        binary = arr.astype(np.uint8)
    else:
        prob = arr.astype(np.float64)
        finite = np.isfinite(prob)
        if not finite.any():
            return _empty("probability map has no finite values (all NaN/inf)")
        binary = (np.where(np.isnan(prob), -np.inf, prob) > threshold).astype(np.uint8)
    if open_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1, 2 * open_px + 1))
        binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, k)
    if not binary.any():
        return _empty(f"no floor pixel above threshold {threshold}")
    return binary


def _douglas_peucker_layout(dense: np.ndarray, px: float, config: MaskPolygonConfig) -> np.ndarray:
    """AtlantaNet's post-processing of a CCW contour: Douglas-Peucker, then the boundary offset."""
    if config.epsilon_px is not None:
        eps = config.epsilon_px * px
    else:
        eps = (0.005 if config.epsilon_rel is None else config.epsilon_rel) * _perimeter(dense)
    poly = finalize_ring(douglas_peucker(dense, eps), tol=1e-6 * px)
    if len(poly) >= 3 and config.boundary_offset_px:
        poly = finalize_ring(offset_ring(poly, config.boundary_offset_px * px), tol=1e-6 * px)
    return poly


def _mostly_manhattan_layout(dense: np.ndarray, px: float, gamma_deg: float,
                             config: MaskPolygonConfig) -> Optional[np.ndarray]:
    """The paper's post-processing of a CCW contour: a coarse Douglas-Peucker, then :func:`mostly_manhattan`
    with the walls refitted to the contour; None when the simplification leaves fewer than 3 vertices."""
    if config.epsilon_px is not None:
        eps = config.epsilon_px * px
    elif config.epsilon_rel is not None:
        eps = config.epsilon_rel * _perimeter(dense)
    else:
        eps = max(4.0 * px, 0.005 * _perimeter(dense))
    idx = _dp_indices(dense, eps)
    while len(idx) < 3 and eps > 0.5 * px and config.epsilon_px is None and config.epsilon_rel is None:
        eps *= 0.5  # small blobs: the default tolerance can swallow the whole shape
        idx = _dp_indices(dense, eps)
    if len(idx) < 3:
        return None
    options = MostlyManhattanConfig(
        gamma_deg=gamma_deg, offset=config.boundary_offset_px * px, merge_dist=config.merge_px * px,
        min_wall=config.min_wall_px * px, snap_dist=config.snap_px * px, min_cut_area=config.min_cut_px2 * px * px,
        trim=1.5 * px,
    )
    poly = mostly_manhattan(dense[idx], options, contour=dense, contour_indices=idx)
    if len(poly) < 3:  # regularisation degenerated: fall back to the plain simplification
        poly = finalize_ring(offset_ring(finalize_ring(dense[idx]), config.boundary_offset_px * px))
    return poly


def _clip_to_view(poly: np.ndarray, grid: TopDownGrid) -> np.ndarray:
    """The polygon cut back to the top-down view: the view's edge bounds what the mask can say, so corners
    snapped or offset past it go."""
    if len(poly) < 3:
        return poly
    e = grid.half_extent
    if np.abs(poly).max() > e * (1.0 + 1e-9):
        clipped = largest_polygon(Polygon(poly).intersection(box(-e, -e, e, e)))
        px = grid.pixel_size
        return finalize_ring(np.asarray(clipped.exterior.coords)[:-1], tol=1e-6 * px) if clipped is not None else poly[:0]
    return poly


def polygon_to_mostly_manhattan(
    polygon: np.ndarray, grid: TopDownGrid, supersample: int = 4, gamma_deg: float = 10.0
) -> PolygonResult:
    """Mostly Manhattan post-processing of a ready polygon (e.g. a union of per-view layouts).

    The polygon is rasterised on a top-down view ``supersample`` times finer than ``grid``
    (so the raster costs little accuracy) and post-processed there, through the same steps as a
    predicted mask (boundary offset, clipping to the view), rather than by ``mostly_manhattan`` on
    its vertices, which needs a dense contour to refit walls to. The minimum area, wall length,
    merge, snap and corner-cut sizes keep their size in ``grid``'s pixels; the Douglas-Peucker
    floor (4 px) and the wall-end trim (1.5 px) count fine pixels, so they are finer here.
    """
    if supersample < 1:
        raise ValueError(f"polygon_to_mostly_manhattan: supersample must be >= 1, got {supersample}")
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    if len(poly) < 3:
        return _empty("input polygon has fewer than 3 vertices")
    f = int(supersample)
    fine = TopDownGrid(grid.size * f, grid.fov_deg)
    base = MaskPolygonConfig()
    config = replace(base, min_area_px=base.min_area_px * f * f, min_wall_px=base.min_wall_px * f,
                     merge_px=base.merge_px * f, snap_px=base.snap_px * f, min_cut_px2=base.min_cut_px2 * f * f)
    return mask_to_polygon(fine.rasterize(poly), fine, "mostly_manhattan", gamma_deg=gamma_deg, config=config)
