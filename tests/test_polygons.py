"""geometry.polygons: the one owner of orientation, largest part and union of layouts."""
from __future__ import annotations

import numpy as np
from shapely.geometry import GeometryCollection, LineString, MultiPolygon, Polygon

from psmnet_core.geometry.polygons import ccw, largest_polygon, polygon_union, signed_area

SQ = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def test_ccw_reverses_only_clockwise_rings():
    assert signed_area(SQ) == 1.0 and signed_area(SQ[::-1]) == -1.0
    np.testing.assert_array_equal(ccw(SQ[::-1]), SQ[::-1][::-1])
    np.testing.assert_array_equal(ccw(np.vstack([SQ, SQ[:1]])), SQ)  # the closing vertex is dropped


def test_largest_polygon_looks_into_collections_and_skips_empty_area():
    small, big = Polygon(SQ * 0.5), Polygon(SQ * 2 + 5)
    assert largest_polygon(MultiPolygon([small, big])).equals(big)
    assert largest_polygon(GeometryCollection([LineString([(0, 0), (1, 1)]), MultiPolygon([small, big])])).equals(big)
    assert largest_polygon(GeometryCollection([LineString([(0, 0), (1, 1)])])) is None
    assert largest_polygon(Polygon()) is None and largest_polygon(None) is None


def test_union_of_overlapping_and_of_disjoint_squares():
    u = polygon_union(SQ, SQ + [0.5, 0.0])
    assert signed_area(u) == 1.5 and len(u) == 4  # collinear vertices of the union removed
    far = polygon_union(SQ, SQ * 3 + 10)
    assert signed_area(far) == 9.0  # disjoint: the largest part
