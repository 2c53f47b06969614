"""Geometric pose refinement: register the two panoramas' floor boundaries in the top-down plane.

Each view's equirectangular floor probability gives, per column, where the floor ends (the wall
base): one floor point per column in that camera's frame (camera-height units). B's points, mapped
into A's frame through a candidate pose, are registered against A's boundary with a robust
point-to-line ICP (Cauchy weights, shrinking gates, per-point noise from the pixel footprint),
started from the initial pose and a fan of yaw / translation offsets, all starts at once. The best
start is chosen with a symmetric score that also counts free-space contradictions: a wall point one
view sees must not lie inside the floor the other view sees in that direction.

    res = align_pose(prob_a, prob_b, pose_init_units, AlignConfig())
    res.pose, res.covariance, res.reliable, res.reason

Poses are CONVENTIONS section 3 (B's pano frame in A's), x and y in camera heights.
"""
from __future__ import annotations

import math
import dataclasses
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

from ..geometry import equirect, pose2d
from .boundary_snap import snap_ranges


@dataclass
class AlignConfig:
    """Options of :func:`align_pose` (lengths in camera heights, angles in degrees)."""

    threshold: Optional[float] = None  # floor probability level of the boundary; None: per image (see below)
    blur_px: float = 0.0  # Gaussian smoothing of the probability before the boundary search (0: none)
    max_distance: float = 8.0  # boundary points farther than this are dropped (near-horizon rows)
    min_points: int = 24  # per view, below this the view has no usable boundary
    sigma0: float = 0.03  # noise floor of a boundary point
    pixel_sigma: float = 0.7  # boundary row noise in pixels (grows with distance as 1 + d^2)
    sharp_slope: float = 0.0  # probability step per row of a sharp boundary; softer ones count as noisier (0: off)
    max_soft_factor: float = 4.0
    # starts: the initial pose turned by each offset (the paper's noise reaches 40 deg); translation
    # starts (+-this along x and y) cost double and measured no better, so they are off by default
    yaw_offsets_deg: Tuple[float, ...] = (-40.0, -30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0, 40.0)
    translation_offsets: float = 0.0
    gates: Tuple[float, ...] = (1.0, 0.7, 0.5, 0.35, 0.25, 0.18, 0.12, 0.12, 0.12, 0.12)  # per iteration
    coarse_iterations: int = 6  # the first gates run every start on a thinned point set
    coarse_points: int = 96
    fine_starts: int = 6  # the best starts after the coarse pass go on with all points
    cauchy: float = 2.0  # Cauchy scale in sigmas
    inlier_sigmas: float = 3.0  # a point is an inlier when its residual is within this many sigmas
    contradiction_margin: float = 0.1  # least depth by which a wall point must lie inside free space to contradict it
    contradiction_weight: float = 1.5
    grid_cell: float = 0.04  # nearest-neighbour lookup grid
    min_inlier_fraction: float = 0.35
    min_score: float = 0.5  # inlier fraction minus the weighted contradiction fraction
    min_inliers: int = 30
    max_condition: float = 20.0  # ratio of translation eigenvalues (rooms measured <= 13, a corridor >= 31)
    # neighbouring columns' errors are strongly correlated (one wall, one network blur), so the
    # least-squares covariance is far too confident; this variance factor was calibrated on synthetic
    # pairs with the network's floor probabilities (docs/pose_align.md)
    covariance_inflation: float = 60.0
    max_change_translation: float = 1.0  # registrations farther than this from the start are not considered
    max_change_yaw_deg: float = 50.0
    # hold the start's yaw and register the translation only: for a yaw known better than the boundaries
    # give it (the wall lines, psmnet_core.pose.manhattan); with three degrees of freedom low-overlap real
    # pairs turn into wrong fits (docs/pose_align.md, "Translation only")
    fix_yaw: bool = False
    # where the boundary's members disagree (the models and passes blended into the floor probability), a
    # point is known less well: in the covariance its sigma gains spread_weight x its range x the spread of
    # the members' log ranges in its column (boundary_spread), at most spread_sigma_max. 0: off
    spread_weight: float = 1.0
    spread_sigma_max: float = 0.5
    # times covariance_inflation for the covariance with the spread: the median squared Mahalanobis error of the
    # line-yaw registrations of the synthetic validation pairs is then 2 dof's (1.39), as it was without
    spread_covariance_scale: float = 0.56
    # with the camera's own images (edge maps, psmnet_core.pose.boundary_snap): each column's boundary moves
    # to the strongest vertical edge within snap_radius_deg of it, weighted by a Gaussian of snap_prior_deg
    # (docs/pose_align.md, "The boundary at the image's resolution"). 0: off
    snap_radius_deg: float = 4.2
    snap_prior_deg: float = 2.1
    snap_band: Tuple[float, float] = (0.1, 0.9)  # the floor probabilities between which an edge may lie


@dataclass
class Boundary:
    """Per-column floor boundary of one view: points (N, 2), their ranges, columns and outward normals."""

    points: np.ndarray
    ranges: np.ndarray
    columns: np.ndarray
    normals: np.ndarray
    free_range: np.ndarray  # (W,) boundary range per column (nan: no boundary), for free-space checks
    width: int
    height: int
    free_lo: np.ndarray = None  # (W,) lowest / highest boundary range over the column and its neighbours
    free_hi: np.ndarray = None
    sigma: np.ndarray = None  # (N,) noise of each point (camera heights)
    # (N,) the noise the covariance weights each point by: sigma, widened where the boundary's members
    # disagree (AlignConfig.spread_weight); the fit, its gates, inliers and score keep sigma
    weight_sigma: np.ndarray = None

    def __post_init__(self):
        if self.weight_sigma is None:
            self.weight_sigma = self.sigma
        if self.free_lo is not None and self.free_hi is not None:  # a subset shares its view's free space
            return
        # a point next to a depth discontinuity counts neither as occluded nor as a contradiction;
        # no boundary at all (nan) means nothing to contradict and nothing visible
        stack = np.stack([np.roll(self.free_range, o) for o in (-1, 0, 1)], -1)
        known = ~np.isnan(stack)
        lo = np.where(known, stack, np.inf).min(-1)
        self.free_lo = np.where(known.any(-1), lo, -np.inf)
        self.free_hi = np.where(known, stack, -np.inf).max(-1)

    def subset(self, keep: np.ndarray) -> "Boundary":
        return Boundary(self.points[keep], self.ranges[keep], self.columns[keep], self.normals[keep],
                        self.free_range, self.width, self.height, self.free_lo, self.free_hi, self.sigma[keep],
                        self.weight_sigma[keep])


@dataclass
class AlignResult:
    """Refined pose (camera-height units), quality and uncertainty of one registration."""

    pose: np.ndarray  # (3,) refined (or the initial pose when not reliable)
    score: float  # symmetric inlier fraction minus contradiction penalty, in [-1, 1]
    covariance: np.ndarray  # (3, 3) over (x, y, yaw), camera heights^2 / rad^2
    reliable: bool
    reason: Optional[str] = None  # why it is not reliable
    inlier_fraction: float = 0.0
    residual_rms: float = float("nan")  # of the inliers, camera heights
    conditioning: float = float("nan")  # largest / smallest eigenvalue of the translation normal equations
    contradiction_fraction: float = 0.0
    n_points: Tuple[int, int] = (0, 0)
    pose_unchecked: Optional[np.ndarray] = field(default=None, repr=False)  # best registration before checks


# ----------------------------------------------------------------------------------------------
def adaptive_threshold(low: np.ndarray) -> float:
    """Boundary level of one image: halfway between its wall and floor probabilities (5th / 95th
    percentiles below the horizon). A soft, partly trained network's 0.5 level sits rows above the true
    wall base; the midpoint follows the network's own contrast (0.5 for a binary mask)."""
    lo, hi = np.percentile(low, [5.0, 95.0])
    return float(0.5 * (lo + hi)) if hi - lo > 0.2 else 0.5


def extract_boundary(prob: np.ndarray, cfg: AlignConfig, spread: Optional[np.ndarray] = None,
                     edges: Optional[np.ndarray] = None) -> Boundary:
    """Per-column floor boundary (sub-pixel) of an equirect floor probability (H, W), as floor points.
    ``spread``: (W,) per column, the members' disagreement (:func:`boundary_spread`), which widens each point's
    sigma by ``cfg.spread_weight``. ``edges``: the view's edge map (``boundary_snap.edge_map`` of its image),
    to whose edges each column's boundary moves (``cfg.snap_radius_deg``; the free space as well)."""
    p = np.asarray(prob, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"floor probability must be (H, W), got shape {p.shape}")
    hgt, wdt = p.shape
    equirect.check_equirect_shape(wdt, hgt, "floor probability")
    if cfg.blur_px > 0:
        # wrap horizontally (the panorama is a cylinder), replicate at the poles
        pad = int(math.ceil(3 * cfg.blur_px))
        ext = np.concatenate([p[:, -pad:], p, p[:, :pad]], 1)
        p = cv2.GaussianBlur(ext, (0, 0), cfg.blur_px, borderType=cv2.BORDER_REPLICATE)[:, pad:-pad]
    half = hgt // 2
    low = p[half:]  # rows below the horizon, top to bottom
    thr = cfg.threshold if cfg.threshold is not None else adaptive_threshold(low)
    floor = low >= thr
    # scanning up from the bottom: the first non-floor row ends the floor region of the column
    rev = ~floor[::-1]  # bottom to top
    has_gap = rev.any(0)
    first = np.argmax(rev, 0)  # index from the bottom of the first non-floor row
    ok = floor[-1] & has_gap  # floor under the camera and a boundary below the horizon
    cols = np.nonzero(ok)[0]
    j0 = (hgt - 1 - first[cols]).astype(np.int64)  # the non-floor row; j0 + 1 is floor
    pa, pb = p[j0, cols], p[j0 + 1, cols]
    t = np.clip((thr - pa) / np.maximum(pb - pa, 1e-6), 0.0, 1.0)
    rows = j0 + t
    _, eps = equirect.pixel_to_angles(cols.astype(np.float64), rows, wdt, hgt)
    good = eps < -1e-3
    cols, rows = cols[good], rows[good]
    pts = equirect.pixel_to_floor(cols.astype(np.float64), rows, wdt, hgt, 1.0)
    rng = np.hypot(pts[:, 0], pts[:, 1])
    if edges is not None and cfg.snap_radius_deg > 0:
        snapped = snap_ranges(cols, rng, wdt, edges, cfg.snap_radius_deg, cfg.snap_prior_deg, p, cfg.snap_band)
        pts = pts * (snapped / np.maximum(rng, 1e-12))[:, None]
        rng = snapped
    free = np.full(wdt, np.nan)
    free[cols] = rng
    # columns whose floor reaches the horizon see free space to at least max_distance
    free[floor[-1] & ~has_gap] = np.inf
    keep = rng <= cfg.max_distance
    slope = (pb - pa)[good][keep]
    pts, rng, cols = pts[keep], rng[keep], cols[keep]
    # a soft crossing (a blurred wall base) locates the boundary less well than a sharp one
    soft = np.clip(cfg.sharp_slope / np.maximum(slope, 1e-6), 1.0, cfg.max_soft_factor) if cfg.sharp_slope > 0 else 1.0
    sig = cfg.sigma0 + cfg.pixel_sigma * soft * (math.pi / hgt) * (1.0 + rng * rng)
    if spread is not None and cfg.spread_weight > 0:
        spread = np.asarray(spread, np.float64)
        if spread.shape != (wdt,):
            raise ValueError(f"boundary spread must have one value per column ({wdt}), got shape {spread.shape}")
        if not (np.isfinite(spread).all() and (spread >= 0).all()):
            raise ValueError("boundary spread must be finite and >= 0 in every column")
        extra = np.minimum(cfg.spread_weight * rng * spread[cols], cfg.spread_sigma_max)
        return Boundary(pts, rng, cols, _normals(pts, cols, rng, wdt), free, wdt, hgt, sigma=sig,
                        weight_sigma=np.hypot(sig, extra))
    return Boundary(pts, rng, cols, _normals(pts, cols, rng, wdt), free, wdt, hgt, sigma=sig)


# the spread of a view whose members share no boundary column: a factor e between their ranges
UNCONFIRMED_SPREAD = 1.0


def boundary_spread(member_probs: Sequence[np.ndarray], cfg: AlignConfig) -> np.ndarray:
    """(W,) per column, how far the boundaries of several floor probabilities of one view (the members of
    a blend: two models, a mirrored pass) disagree: the spread (max - min) of their log ranges, a range
    that reaches the horizon taken as ``cfg.max_distance``. A column where fewer than two members have a
    boundary gets the largest spread any column has (nothing confirms it), or ``UNCONFIRMED_SPREAD`` when no
    column has two (the members disagree on where the floor ends at all)."""
    ranges = np.stack([extract_boundary(p, cfg).free_range for p in member_probs])
    logr = np.log(np.clip(ranges, 1e-3, cfg.max_distance))  # nan stays nan; inf becomes max_distance
    known = np.isfinite(logr)
    two = known.sum(0) >= 2
    spread = np.full(logr.shape[1], UNCONFIRMED_SPREAD)
    if two.any():
        hi = np.where(known, logr, -np.inf).max(0)
        lo = np.where(known, logr, np.inf).min(0)
        spread[two] = (hi - lo)[two]
        spread[~two] = spread[two].max()
    return spread


def _normals(pts: np.ndarray, cols: np.ndarray, rng: np.ndarray, width: int) -> np.ndarray:
    """Unit normals of the boundary polyline (towards the camera); radial where a point has no neighbour."""
    n = len(pts)
    radial = -pts / np.maximum(rng[:, None], 1e-9)
    if n < 3:
        return radial
    tang = np.zeros_like(pts)
    for k in (1, 2):  # neighbours up to two columns away on each side, across the wrap
        for s in (-1, 1):
            nb = np.roll(np.arange(n), -s * k)
            gap = (cols[nb] - cols) % width if s > 0 else (cols - cols[nb]) % width
            d = pts[nb] - pts
            near = (gap <= 2 * k) & (np.hypot(d[:, 0], d[:, 1]) < 0.15 * k * (1.0 + rng))
            tang += np.where(near[:, None], s * d, 0.0)
    length = np.hypot(tang[:, 0], tang[:, 1])
    nrm = np.stack([-tang[:, 1], tang[:, 0]], -1) / np.maximum(length[:, None], 1e-12)
    nrm = np.where((length > 1e-9)[:, None], nrm, radial)
    flip = (nrm * radial).sum(1) < 0
    return np.where(flip[:, None], -nrm, nrm)


def _sigma(rng: np.ndarray, height: int, cfg: AlignConfig) -> np.ndarray:
    """Boundary point noise: a floor plus the range error of a row error (d range / d eps = 1 + d^2)."""
    return cfg.sigma0 + cfg.pixel_sigma * (math.pi / height) * (1.0 + rng * rng)


class _NearestGrid:
    """Nearest boundary point of any query (distance transform with labels on a grid of ``cell``).

    The grid spans the points' bounding box widened by ``reach`` (within +-``extent``): a query
    outside it is farther than ``reach`` from every point, so the caller, which gates matches
    at ``reach``, would reject it anyway and gets -1. The labels inside that window are those of a
    transform over the whole +-extent square (all the sources lie inside the window), at a fraction
    of the pixels."""

    def __init__(self, pts: np.ndarray, cell: float, extent: float, reach: float = math.inf):
        self.cell, self.extent = cell, extent
        size = int(math.ceil(2 * extent / cell))
        ij = np.floor((pts + extent) / cell).astype(np.int64)
        inside = np.nonzero(((ij >= 0) & (ij < size)).all(1))[0]
        ij = ij[inside]
        # two cells more than reach: a query's cell and its point's cell each round by up to one cell
        pad = int(math.ceil(reach / cell)) + 2 if math.isfinite(reach) else size
        if len(ij):
            lo = np.maximum(ij.min(0) - pad, 0)
            hi = np.minimum(ij.max(0) + pad + 1, size)
        else:
            lo, hi = np.zeros(2, np.int64), np.ones(2, np.int64)
        rows, cols = int(hi[1] - lo[1]), int(hi[0] - lo[0])
        ix, iy = ij[:, 0] - lo[0], ij[:, 1] - lo[1]
        src = np.full((rows, cols), 255, np.uint8)
        src[iy, ix] = 0
        _, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        # labels number the zero pixels in raster order: map each label back to its point (the last
        # point of a cell holding several, as a plain fancy assignment would keep)
        lin = (iy * cols + ix)[::-1]
        _, first = np.unique(lin, return_index=True)
        lut = np.concatenate([[-1], inside[::-1][first]])
        # point indices per cell, with a border of -1: a query clipped onto the border is outside
        self.index = np.full((rows + 2, cols + 2), -1, np.int64)
        self.index[1:-1, 1:-1] = lut[labels]
        self.origin = lo - 1
        self.hi = np.array([cols + 1, rows + 1])

    def query(self, q: np.ndarray) -> np.ndarray:
        """Index of the nearest point for queries (..., 2); -1 outside the grid."""
        ix = np.floor((q[..., 0] + self.extent) / self.cell).astype(np.int64) - self.origin[0]
        iy = np.floor((q[..., 1] + self.extent) / self.cell).astype(np.int64) - self.origin[1]
        return self.index[np.clip(iy, 0, self.hi[1]), np.clip(ix, 0, self.hi[0])]


def _correspond(poses, bnd_b, bnd_a, grid, sig_b, sig_a):
    """Point-to-line residuals of B's points in A: (q, idx, residual, sigma, distance)."""
    q = pose2d.apply(poses, bnd_b.points)  # (K, N, 2): B's points through each of K poses
    idx = grid.query(q)
    safe = np.maximum(idx, 0)
    diff = q - bnd_a.points[safe]
    res = (diff * bnd_a.normals[safe]).sum(-1)
    dist = np.hypot(diff[..., 0], diff[..., 1])
    sig = np.sqrt(sig_b[None, :] ** 2 + sig_a[safe] ** 2)
    dist = np.where(idx >= 0, dist, np.inf)
    return q, safe, res, sig, dist


def _weights(res, sig, dist, q, other, gate, cfg):
    """Cauchy weights / sigma^2 of gated, visible correspondences."""
    slack = np.maximum(gate, cfg.inlier_sigmas * sig)
    # walls hidden behind the other view's walls have no counterpart there: leave them out
    use = (dist <= slack) & _visible(q, other, cfg.inlier_sigmas * sig)
    return use / (1.0 + (res / sig / cfg.cauchy) ** 2) / sig**2


def _icp(poses: np.ndarray, bnd_a: Boundary, bnd_b: Boundary, grid_a: "_NearestGrid", grid_b: "_NearestGrid",
         gates, cfg: AlignConfig, query_a: Optional[Boundary] = None, query_b: Optional[Boundary] = None):
    """Symmetric Gauss-Newton point-to-line ICP of all K starts together (B's walls on A's lines and A's
    walls on B's lines); ``query_*`` are the points moved (a subset for a coarse pass), ``bnd_*`` and the
    grids the full targets. Returns the poses and the last normal equations."""
    qa = bnd_a if query_a is None else query_a
    qb = bnd_b if query_b is None else query_b
    poses = poses.copy()
    hess = np.zeros((len(poses), 3, 3))
    for gate in gates:
        hess, grad = _normal_equations(poses, bnd_a, bnd_b, grid_a, grid_b, gate, cfg, qa, qb)
        d = 2 if cfg.fix_yaw else 3  # fix_yaw: the translation block alone, the yaw stays where it started
        h_d = hess[:, :d, :d]
        damp = (1e-6 + 1e-3 * np.trace(h_d, axis1=1, axis2=2))[:, None, None] * np.eye(d)
        step = np.zeros_like(grad)
        step[:, :d] = -np.linalg.solve(h_d + damp, grad[:, :d, None])[..., 0]
        step[:, 2] = np.clip(step[:, 2], -0.2, 0.2)
        step[:, :2] = np.clip(step[:, :2], -0.5, 0.5)
        poses = np.concatenate([poses[:, :2] + step[:, :2], pose2d.wrap_angle(poses[:, 2:] + step[:, 2:])], 1)
    return poses, hess


def _normal_equations(poses: np.ndarray, bnd_a: Boundary, bnd_b: Boundary, grid_a: "_NearestGrid",
                      grid_b: "_NearestGrid", gate: float, cfg: AlignConfig, qa: Boundary, qb: Boundary,
                      wide: bool = False) -> Tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton normal equations (K, 3, 3) and gradients (K, 3) of the symmetric point-to-line problem at
    K poses. ``wide``: each correspondence weighted by the points' ``weight_sigma`` instead of their sigma
    (the gates and the Cauchy weights keep sigma)."""
    sig_a, sig_b = bnd_a.sigma, bnd_b.sigma
    sig_qa, sig_qb = qa.sigma, qb.sigma
    # B's points on A's lines: r = n_A . (R p + t - a); dr/dt = n_A, dr/dyaw = n_A . perp(R p)
    q, idx, res, sig, dist = _correspond(poses, qb, bnd_a, grid_a, sig_qb, sig_a)
    w = _weights(res, sig, dist, q, bnd_a, gate, cfg)
    if wide:  # a point its members disagree on counts less in the normal equations
        w = w * sig ** 2 / (qb.weight_sigma[None, :] ** 2 + bnd_a.weight_sigma[idx] ** 2)
    nrm = bnd_a.normals[idx]
    rp = q - poses[:, None, :2]
    jac = np.stack([nrm[..., 0], nrm[..., 1], nrm[..., 1] * rp[..., 0] - nrm[..., 0] * rp[..., 1]], -1)
    hess = np.matmul(jac.transpose(0, 2, 1) * w[:, None, :], jac)
    grad = np.matmul(jac.transpose(0, 2, 1), (w * res)[..., None])[..., 0]
    # A's points on B's lines: r = n_B . (R^T (a - t) - b) = (R n_B) . (a - t) - n_B . b
    inv = pose2d.invert(poses)
    q2, idx2, res2, sig2, dist2 = _correspond(inv, qa, bnd_b, grid_b, sig_qa, sig_b)
    w2 = _weights(res2, sig2, dist2, q2, bnd_b, gate, cfg)
    if wide:
        w2 = w2 * sig2 ** 2 / (qa.weight_sigma[None, :] ** 2 + bnd_b.weight_sigma[idx2] ** 2)
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    nb = bnd_b.normals[idx2]
    rn = np.stack([c * nb[..., 0] - s * nb[..., 1], s * nb[..., 0] + c * nb[..., 1]], -1)  # R n_B
    at = qa.points[None] - poses[:, None, :2]
    # perp(R n_B) = (-(Rn)_y, (Rn)_x); dr/dyaw = perp(R n_B) . (a - t)
    jac2 = np.stack([-rn[..., 0], -rn[..., 1], rn[..., 0] * at[..., 1] - rn[..., 1] * at[..., 0]], -1)
    hess = hess + np.matmul(jac2.transpose(0, 2, 1) * w2[:, None, :], jac2)
    grad = grad + np.matmul(jac2.transpose(0, 2, 1), (w2 * res2)[..., None])[..., 0]
    return hess, grad


def _free_at(q: np.ndarray, other: Boundary):
    """Range of points q (other view's frame) and the other view's lowest / highest boundary range there."""
    col, _ = equirect.angles_to_pixel(pose2d.heading(q), 0.0, other.width, other.height)  # the row is not needed
    c = np.round(col).astype(np.int64) % other.width
    return np.hypot(q[..., 0], q[..., 1]), other.free_lo[c], other.free_hi[c]


def _free_space_contradictions(q: np.ndarray, other: Boundary, cfg: AlignConfig) -> np.ndarray:
    """(K, N) True where a wall point q (in the other view's frame) lies inside the other view's free space."""
    rho, lo, _ = _free_at(q, other)
    margin = np.maximum(cfg.contradiction_margin, cfg.inlier_sigmas * _sigma(np.minimum(np.abs(lo), cfg.max_distance), other.height, cfg))
    return (rho < lo - margin) & (rho <= cfg.max_distance)


def _visible(q: np.ndarray, other: Boundary, slack: np.ndarray) -> np.ndarray:
    """(K, N) True unless a wall point q lies behind the other view's boundary by more than ``slack``."""
    rho, _, hi = _free_at(q, other)
    return rho <= hi + slack


def _score(poses, bnd_a, bnd_b, grid_a, grid_b, cfg):
    """Symmetric inlier fraction and free-space contradiction fraction of each pose (K,)."""
    sig_a, sig_b = bnd_a.sigma, bnd_b.sigma
    q, _, res_b, sb, dist_b = _correspond(poses, bnd_b, bnd_a, grid_a, sig_b, sig_a)
    inv = pose2d.invert(poses)
    r, _, res_a, sa, dist_a = _correspond(inv, bnd_a, bnd_b, grid_b, sig_a, sig_b)
    in_b = (dist_b <= cfg.inlier_sigmas * sb) & (np.abs(res_b) <= cfg.inlier_sigmas * sb)
    in_a = (dist_a <= cfg.inlier_sigmas * sa) & (np.abs(res_a) <= cfg.inlier_sigmas * sa)
    n = len(bnd_a.points) + len(bnd_b.points)
    inl = (in_a.sum(1) + in_b.sum(1)) / n
    con = (_free_space_contradictions(q, bnd_a, cfg).sum(1) + _free_space_contradictions(r, bnd_b, cfg).sum(1)) / n
    return inl, con, in_b, res_b, sb


def _starts(pose_init: np.ndarray, cfg: AlignConfig) -> np.ndarray:
    yaws = np.radians(np.asarray(cfg.yaw_offsets_deg if not cfg.fix_yaw else (0.0,), dtype=np.float64))
    if not np.any(np.isclose(yaws, 0.0)):
        yaws = np.concatenate([[0.0], yaws])
    d = cfg.translation_offsets
    offs = [(0.0, 0.0)] + ([(d, 0.0), (-d, 0.0), (0.0, d), (0.0, -d)] if d > 0 else [])
    out = [pose_init + np.array([dx, dy, dyaw]) for dyaw in yaws for dx, dy in offs]
    out = np.array(out)
    out[:, 2] = pose2d.wrap_angle(out[:, 2])
    return out


def _plausible(poses: np.ndarray, origin: np.ndarray, cfg: AlignConfig) -> np.ndarray:
    """The start is trusted to within the pose noise: symmetric rooms have equally good far-away fits.
    ``origin``: the pose each registration is measured from, (3,) or one per pose (K, 3)."""
    move_t = np.hypot(poses[:, 0] - origin[..., 0], poses[:, 1] - origin[..., 1])
    move_r = np.abs(pose2d.wrap_angle(poses[:, 2] - origin[..., 2]))
    return (move_t <= cfg.max_change_translation) & (move_r <= math.radians(cfg.max_change_yaw_deg))


def _unreliable(pose_init, reason, n=(0, 0), score=float("nan"), pose_unchecked=None, **kw) -> AlignResult:
    return AlignResult(np.asarray(pose_init, dtype=np.float64).copy(), score, np.full((3, 3), np.nan), False, reason,
                       n_points=n, pose_unchecked=pose_unchecked, **kw)


@dataclass
class _Views:
    """Both views' boundaries, their lookup grids and the thinned sets of the coarse pass."""

    a: Boundary
    b: Boundary
    grid_a: "_NearestGrid"
    grid_b: "_NearestGrid"
    sub_a: Boundary
    sub_b: Boundary

    @property
    def n(self) -> Tuple[int, int]:
        return len(self.a.points), len(self.b.points)


def _views(anchor_floor_prob: np.ndarray, secondary_floor_prob: np.ndarray, cfg: AlignConfig,
           spread_a: Optional[np.ndarray] = None, spread_b: Optional[np.ndarray] = None, edges=None):
    """(_Views, None), or (None, the reason) when a view has too short a boundary, and the point counts.
    ``edges``: None or both views' edge maps."""
    edges_a, edges_b = edges if edges is not None else (None, None)
    bnd_a = extract_boundary(anchor_floor_prob, cfg, spread_a, edges_a)
    bnd_b = extract_boundary(secondary_floor_prob, cfg, spread_b, edges_b)
    n = (len(bnd_a.points), len(bnd_b.points))
    if min(n) < cfg.min_points:
        which = "anchor" if n[0] < cfg.min_points else "secondary"
        return None, f"{which} view has only {min(n)} floor-boundary points (need {cfg.min_points})", n
    extent = cfg.max_distance + 1.0
    # no match is ever accepted farther than the widest gate or inlier_sigmas combined sigmas
    reach = max(max(cfg.gates), cfg.inlier_sigmas * math.hypot(bnd_a.sigma.max(), bnd_b.sigma.max()))
    grid_a = _NearestGrid(bnd_a.points, cfg.grid_cell, extent, reach)
    grid_b = _NearestGrid(bnd_b.points, cfg.grid_cell, extent, reach)
    sub_a = bnd_a.subset(slice(None, None, max(1, len(bnd_a.points) // cfg.coarse_points)))
    sub_b = bnd_b.subset(slice(None, None, max(1, len(bnd_b.points) // cfg.coarse_points)))
    return _Views(bnd_a, bnd_b, grid_a, grid_b, sub_a, sub_b), None, n


def _fit(v: _Views, starts: np.ndarray, origins: np.ndarray, cfg: AlignConfig, keep: int) -> dict:
    """Coarse pass of every start on the thinned points, then the ``keep`` best plausible ones with all
    points; their poses, normal equations, scores and plausibility (each against its own origin)."""
    nc = cfg.coarse_iterations
    poses, _ = _icp(starts, v.a, v.b, v.grid_a, v.grid_b, cfg.gates[:nc], cfg, v.sub_a, v.sub_b)
    inl, con, *_ = _score(poses, v.a, v.b, v.grid_a, v.grid_b, cfg)
    coarse = np.where(_plausible(poses, origins, cfg), inl - cfg.contradiction_weight * con, -np.inf)
    idx = np.argsort(-coarse, kind="stable")[:keep]
    poses, hess = _icp(poses[idx], v.a, v.b, v.grid_a, v.grid_b, cfg.gates[nc:], cfg)
    inl, con, in_b, res_b, sig_b = _score(poses, v.a, v.b, v.grid_a, v.grid_b, cfg)
    origin = origins if origins.ndim == 1 else origins[idx]
    return dict(poses=poses, hess=hess, inl=inl, con=con, in_b=in_b, res_b=res_b, sig_b=sig_b,
                score=inl - cfg.contradiction_weight * con, plausible=_plausible(poses, origin, cfg))


def _checked(v: _Views, f: dict, k: int, pose_init: np.ndarray, n: Tuple[int, int], cfg: AlignConfig) -> AlignResult:
    """Registration ``k`` of a fit of the views ``v``, checked (inliers, score, conditioning) and with its
    covariance."""
    best = f["poses"][k]
    inl, con, in_b, res_b, sig_b, score = (f[key][k] for key in ("inl", "con", "in_b", "res_b", "sig_b", "score"))
    stats = dict(inlier_fraction=float(inl), contradiction_fraction=float(con))
    ninl = int(in_b.sum())
    stats["residual_rms"] = float(np.sqrt(np.mean(res_b[in_b] ** 2))) if ninl else float("nan")
    # covariance: inverse Hessian of the weighted point-to-line problem, scaled by the residual variance
    h = f["hess"][k]
    e2 = (res_b[in_b] / sig_b[in_b]) ** 2
    s2 = float(e2.sum() / max(ninl - 3, 1)) if ninl else float("nan")
    ev_t = np.linalg.eigvalsh(h[:2, :2])
    cond = float(ev_t[-1] / max(ev_t[0], 1e-12))
    stats["conditioning"] = cond
    reason = None
    if ninl < cfg.min_inliers:
        reason = f"only {ninl} inlier boundary points (need {cfg.min_inliers})"
    elif inl < cfg.min_inlier_fraction:
        reason = f"inlier fraction {inl:.2f} below {cfg.min_inlier_fraction:.2f}"
    elif score < cfg.min_score:
        reason = f"registration score {score:.2f} below {cfg.min_score:.2f} (little overlap or inconsistent free space)"
    elif cond > cfg.max_condition:
        reason = f"degenerate geometry (translation conditioning {cond:.0f} > {cfg.max_condition:.0f}, e.g. a corridor)"
    if reason is not None:
        return _unreliable(pose_init, reason, n, float(score), best.copy(), **stats)
    d = 2 if cfg.fix_yaw else 3  # fix_yaw: the registration says nothing of the yaw (its variance is the caller's)
    try:
        cov = np.zeros((3, 3))
        cov[:d, :d] = cfg.covariance_inflation * s2 * np.linalg.inv(h[:d, :d])
    except np.linalg.LinAlgError:
        return _unreliable(pose_init, "singular normal equations", n, float(score), best.copy(), **stats)
    if cfg.spread_weight > 0 and (v.a.weight_sigma is not v.a.sigma or v.b.weight_sigma is not v.b.sigma):
        # the covariance from the normal equations with the members' disagreement in the points' noise, at this
        # registration only (the fit itself keeps the plain weights: weighting its steps so cost the real tour's
        # pairs accuracy)
        h_cov, _ = _normal_equations(best[None], v.a, v.b, v.grid_a, v.grid_b, cfg.gates[-1], cfg, v.a, v.b,
                                     wide=True)
        try:
            scale = cfg.covariance_inflation * cfg.spread_covariance_scale
            cov[:d, :d] = scale * s2 * np.linalg.inv(h_cov[0, :d, :d])
        except np.linalg.LinAlgError:
            pass  # the plain covariance stands
    cov = 0.5 * (cov + cov.T)
    return AlignResult(best.copy(), float(score), cov, True, None, n_points=n, pose_unchecked=best.copy(), **stats)


def _pose_init(pose_init_units) -> np.ndarray:
    pose_init = np.asarray(pose_init_units, dtype=np.float64).reshape(-1)
    if pose_init.shape != (3,) or not np.isfinite(pose_init).all():
        raise ValueError(f"pose_init_units must be three finite numbers (x, y, yaw), got {np.array2string(pose_init, precision=4)}")
    return pose_init


def align_pose(anchor_floor_prob: np.ndarray, secondary_floor_prob: np.ndarray, pose_init_units,
               config: Optional[AlignConfig] = None, spread_a: Optional[np.ndarray] = None,
               spread_b: Optional[np.ndarray] = None, edges=None) -> AlignResult:
    """Refine B's pose in A (camera-height units) from the two equirect floor probabilities (H, W).
    ``spread_a`` / ``spread_b``: each view's per-column boundary spread (:func:`boundary_spread`; used with
    ``config.spread_weight`` > 0). ``edges``: None or the (anchor, secondary) edge maps of the two images
    (``boundary_snap.edge_map``), which place each boundary at the image's resolution.

    Returns the initial pose unchanged, with ``reliable=False`` and a reason, when the boundaries are
    too short, the registration has too few inliers, is ill-conditioned (a corridor slides along its
    axis) or moves implausibly far from the start.
    """
    cfg = config or AlignConfig()
    pose_init = _pose_init(pose_init_units)
    v, reason, n = _views(anchor_floor_prob, secondary_floor_prob, cfg, spread_a, spread_b, edges)
    if v is None:
        return _unreliable(pose_init, reason, n)
    f = _fit(v, _starts(pose_init, cfg), pose_init, cfg, cfg.fine_starts)
    if not f["plausible"].any():
        return _unreliable(pose_init, f"every registration moved more than {cfg.max_change_translation:.2f} units / "
                           f"{cfg.max_change_yaw_deg:.0f} deg from the start", n)
    k = int(np.argmax(np.where(f["plausible"], f["score"], -np.inf)))
    return _checked(v, f, k, pose_init, n, cfg)


def grid_offsets(radius: float, step: float) -> np.ndarray:
    """The search grid's offsets along one axis: multiples of ``step`` within ``radius`` (the edge included even
    where radius / step rounds below an integer: 2.5 / 0.5 in camera heights of 1.52 m gives 4.999...)."""
    n = math.floor(radius / step + 1e-9)
    return np.arange(-n, n + 1) * step


def search_translation(anchor_floor_prob: np.ndarray, secondary_floor_prob: np.ndarray, pose_init_units,
                       radius: float, step: float, config: Optional[AlignConfig] = None,
                       spread_a: Optional[np.ndarray] = None, spread_b: Optional[np.ndarray] = None,
                       edges=None, exclude: Sequence[np.ndarray] = ()) -> List[AlignResult]:
    """Every reliable registration within ``radius`` of the initial translation (camera heights), the yaw
    held: started from a square grid of translations ``step`` apart, each start allowed to move ``step``
    at most, so that the grid covers the square once. For pairs whose initial translation may be off by
    more than the registration reaches from one start (a pose graph's weakly held pairs; docs/floorplan.md,
    "Translation search"). Returns the reliable registrations, best score first, one per place (fits
    within ``step`` / 3 of a better one are dropped); empty when none passes the checks of ``config``.
    ``exclude``: places already known (poses or translations, camera heights, e.g. a registered pair's own fit):
    the fits within ``step`` / 3 of one are left out as well. ``spread_a``, ``spread_b`` and ``edges`` as for
    :func:`align_pose`."""
    if not (math.isfinite(radius) and math.isfinite(step) and radius >= 0 and step > 0):
        raise ValueError(f"search_translation: radius must be >= 0 and step > 0, got {radius} and {step}")
    cfg = dataclasses.replace(config or AlignConfig(), fix_yaw=True, max_change_translation=step)
    pose_init = _pose_init(pose_init_units)
    v, _, n = _views(anchor_floor_prob, secondary_floor_prob, cfg, spread_a, spread_b, edges)
    if v is None:
        return []
    offsets = grid_offsets(radius, step)
    dx, dy = np.meshgrid(offsets, offsets, indexing="ij")
    starts = np.repeat(pose_init[None], dx.size, 0)
    starts[:, 0] += dx.ravel()
    starts[:, 1] += dy.ravel()
    f = _fit(v, starts, starts, cfg, len(starts))
    found: List[AlignResult] = []
    for k in np.argsort(-np.where(f["plausible"], f["score"], -np.inf), kind="stable"):
        if not f["plausible"][k]:
            break
        res = _checked(v, f, int(k), pose_init, n, cfg)
        if res.reliable and all(math.hypot(*(res.pose[:2] - r.pose[:2])) > step / 3 for r in found):
            found.append(res)
    return [r for r in found if all(math.hypot(*(r.pose[:2] - np.asarray(e)[:2])) > step / 3 for e in exclude)]


def member_probs(members) -> Optional[Tuple[List[np.ndarray], List[np.ndarray]]]:
    """(anchors', secondaries') floor probabilities, each a list of (N, H, W) arrays, of ``members`` (two
    sequences of (N, 1, H, W) logits tensors); None for None."""
    if members is None:
        return None
    import torch

    return tuple([torch.sigmoid(m[:, 0]).float().cpu().numpy() for m in side] for side in members)


def pair_spreads(probs, k: int, cfg: AlignConfig) -> Tuple[Optional[np.ndarray], Optional[np.ndarray]]:
    """Pair ``k``'s boundary spreads of both views from :func:`member_probs` (Nones where they are not used)."""
    if probs is None or cfg.spread_weight <= 0:
        return None, None
    return tuple(boundary_spread([p[k] for p in side], cfg) for side in probs)


class BoundaryPoseRefiner:
    """Test-time pose refinement between PSMNet's pose stage and its layout stage (inference.run_stages).

    Called with SP2's pose and the equirectangular floor logits of both views, it registers
    each pair's floor boundaries from that pose and returns the aligned pose where the
    registration is reliable (the SP2 pose elsewhere), so the layout branch then warps the
    secondary view through the better pose. ``results`` keeps, per pair of the last call,
    the :class:`AlignResult` and its time in milliseconds, and ``spreads`` the boundary spreads of its two
    views (Nones without members), for a later search of the same pair.
    """

    def __init__(self, config: Optional[AlignConfig] = None) -> None:
        self.config = config or AlignConfig()
        self.results: list = []
        self.spreads: list = []

    def __call__(self, pose, equi_logits_anchor, equi_logits_secondary, configs=None, members=None, edges=None):
        """``configs``: one AlignConfig per pair (None: ``self.config`` for every pair). ``members``: (anchors',
        secondaries') sequences of (N, 1, H, W) equirect logits whose boundaries' disagreement widens the
        covariance (:func:`boundary_spread`, for configs with ``spread_weight`` > 0). ``edges``: per pair None or
        the (anchor, secondary) edge maps of its images (``boundary_snap.edge_map``)."""
        import time

        import torch

        prob_a = torch.sigmoid(equi_logits_anchor[:, 0]).float().cpu().numpy()
        prob_b = torch.sigmoid(equi_logits_secondary[:, 0]).float().cpu().numpy()
        init = pose.detach().double().cpu().numpy()
        out = init.copy()
        self.results = []
        if configs is not None and len(configs) != len(init):
            raise ValueError(f"configs holds {len(configs)} entries for {len(init)} pairs")
        if edges is not None and len(edges) != len(init):
            raise ValueError(f"edges holds {len(edges)} entries for {len(init)} pairs")
        probs = member_probs(members)
        self.spreads = []
        for k in range(len(init)):
            t0 = time.perf_counter()
            cfg = self.config if configs is None else configs[k]
            spreads = pair_spreads(probs, k, cfg)
            res = align_pose(prob_a[k], prob_b[k], init[k], cfg, *spreads, edges=None if edges is None else edges[k])
            self.results.append((res, (time.perf_counter() - t0) * 1e3))
            self.spreads.append(spreads)
            if res.reliable:
                out[k] = res.pose
        return torch.as_tensor(out, dtype=pose.dtype, device=pose.device)
