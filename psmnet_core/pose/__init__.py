"""Geometric pose refinement: the floor-boundary registration and the yaw from wall lines."""
