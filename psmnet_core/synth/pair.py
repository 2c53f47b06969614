"""One synthetic training pair: two rendered panoramas and their ground truth (make_pair)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from ..geometry import pose2d
from ..geometry.topdown import TopDownGrid
from .appearance import build_atlas
from .camera import develop
from .config import SynthConfig
from .render import render_linear
from .scene import ISLAND, PairGeometry, sample_pair_geometry
from .visibility import polygon_array


@dataclass
class SynthPair:
    """A rendered pair; lengths in metres, poses CONVENTIONS section 3 (B's pano frame in A's)."""

    seed: int
    anchor_rgb: np.ndarray  # (H, W, 3) uint8
    secondary_rgb: np.ndarray
    pose: np.ndarray  # (3,) B in A
    camera_height: float
    ceiling_height: float
    layout_anchor: np.ndarray  # (N, 2) A's visible layout in A's frame
    layout_secondary: np.ndarray  # (M, 2) B's visible layout in B's frame
    joint_layout: np.ndarray  # (K, 2) union, A's frame
    footprint: np.ndarray  # room polygon in A's frame
    overlap: float
    covisibility: float
    floor_mask_anchor: np.ndarray  # (H, W) bool: layout floor (furniture does not cut it)
    floor_mask_secondary: np.ndarray
    surface_anchor: np.ndarray  # (H, W) uint8 surface ids (render.FLOOR/CEILING/WALL/OBJECT/*_BEYOND)
    surface_secondary: np.ndarray
    stratum: str = ""
    islands: list = field(default_factory=list)  # kitchen-island footprints (4, 2), A's frame (ZInD "internal")
    # doors, windows and openings on the room's walls: (ZInD key, ends (2, 2) left then right, z bottom, z top),
    # A's frame, metres above the floor (Scene.wall_items)
    wall_items: list = field(default_factory=list)

    def topdown_mask(self, grid: TopDownGrid) -> np.ndarray:
        """(S, S) bool mask of the joint layout in A's top-down view (CONVENTIONS 5)."""
        return grid.rasterize(self.joint_layout / self.camera_height)


def _in_frame(pose: np.ndarray, poly: Polygon) -> np.ndarray:
    return pose2d.apply_inverse(pose, polygon_array(poly))


def joint_polygon(geo: PairGeometry) -> Polygon:
    """Union of the two visible layouts (room frame), as one polygon."""
    u = geo.visible_a.union(geo.visible_b)
    if u.geom_type != "Polygon":
        u = u.buffer(1e-6)
        if u.geom_type != "Polygon":
            u = max(u.geoms, key=lambda g: g.area)
    return orient(Polygon(u.exterior), 1.0)


def ground_truth(geo: PairGeometry) -> dict:
    """Metric ground truth arrays of a pair geometry, in the anchor / secondary frames."""
    return {
        "pose": geo.pose,
        "layout_anchor": _in_frame(geo.pose_a, geo.visible_a),
        "layout_secondary": _in_frame(geo.pose_b, geo.visible_b),
        "joint_layout": _in_frame(geo.pose_a, joint_polygon(geo)),
        "footprint": _in_frame(geo.pose_a, geo.scene.polygon),
    }


def default_texel(width: int) -> float:
    """Texture resolution matched to the floor footprint of a pixel near the camera."""
    return float(np.clip(10.0 / width, 0.006, 0.03))


def render_geometry(geo: PairGeometry, width: int, cfg: SynthConfig):
    """Render both panoramas of a pair geometry: (rgb_a, rgb_b, trace_a, trace_b)."""
    rng = np.random.default_rng([geo.seed, 1])
    atlas = build_atlas(geo.scene, rng, cfg.texel_m or default_texel(width), cfg.sun_prob)
    ang = rng.uniform(-math.pi, math.pi)
    key = np.array([math.cos(ang), math.sin(ang)])
    bias = rng.uniform(0.8, 1.3)  # both shots of a tour share the camera's look, each meters itself
    # white balance: mostly a little warm (incandescent light, cream walls), sometimes cool
    warm = rng.normal(0.05, 0.06)
    wb = np.array([1.0 + warm, 1.0, 1.0 - 1.3 * warm]) * rng.normal(1.0, 0.02, 3)
    out = []
    for cam, pose in enumerate((geo.pose_a, geo.pose_b)):
        lin, tr = render_linear(geo.scene, atlas, pose, width, key)
        crng = np.random.default_rng([geo.seed, 2 + cam])
        rgb = develop(lin, crng, cfg, bias * math.exp(crng.normal(0, 0.12)), wb * crng.normal(1.0, 0.015, 3))
        out.append((rgb, tr))
    return out[0][0], out[1][0], out[0][1], out[1][1]


def make_pair(seed: int, width: int = 512, config: Optional[SynthConfig] = None) -> SynthPair:
    """Deterministic synthetic pair for ``seed`` at ``width`` x ``width // 2`` pixels."""
    cfg = config or SynthConfig()
    if width < 16 or width % 2:
        raise ValueError(f"make_pair: width must be an even number >= 16 (W = 2H), got {width}")
    geo = sample_pair_geometry(seed, cfg)
    rgb_a, rgb_b, tr_a, tr_b = render_geometry(geo, width, cfg)
    gt = ground_truth(geo)
    return SynthPair(
        seed=int(seed), anchor_rgb=rgb_a, secondary_rgb=rgb_b, pose=gt["pose"],
        camera_height=geo.scene.camera_height, ceiling_height=geo.scene.ceiling_height,
        layout_anchor=gt["layout_anchor"], layout_secondary=gt["layout_secondary"], joint_layout=gt["joint_layout"],
        footprint=gt["footprint"], overlap=geo.overlap, covisibility=geo.covisibility,
        floor_mask_anchor=tr_a.floor_mask, floor_mask_secondary=tr_b.floor_mask,
        surface_anchor=tr_a.surface, surface_secondary=tr_b.surface, stratum=geo.stratum,
        islands=[pose2d.apply_inverse(geo.pose_a, q) for q, k in zip(geo.scene.prisms.polys, geo.scene.prisms.kind)
                 if k == ISLAND],
        wall_items=[(key, pose2d.apply_inverse(geo.pose_a, ends), z0, z1) for key, ends, z0, z1 in geo.scene.wall_items()])
