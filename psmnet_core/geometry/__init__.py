"""Geometry owned by the conventions: pixels, rays, floor points, poses, frames, projections."""
from . import equirect, pose2d, topdown, zind_frames  # noqa: F401
from .topdown import TopDownGrid  # noqa: F401
