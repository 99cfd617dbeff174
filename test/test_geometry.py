"""Geometry helpers against hand-computed cases."""

import numpy as np

from pdpp_ros import geometry


def test_boxes_touching_rotated_and_apart():
    a = geometry.box_corners(np.array([0.0, 0.0]), 0.0, 2.0, 2.0)
    touching = geometry.box_corners(np.array([2.0, 0.0]), 0.0, 2.0, 2.0)
    apart = geometry.box_corners(np.array([2.1, 0.0]), 0.0, 2.0, 2.0)
    # a diamond whose tip reaches x = 1.0 + 0.05 overlap
    rotated = geometry.box_corners(np.array([1.0 + np.sqrt(2) - 0.05, 0.0]), np.pi / 4, 2.0, 2.0)
    assert geometry.polygons_intersect(a, touching)
    assert not geometry.polygons_intersect(a, apart)
    assert geometry.polygons_intersect(a, rotated)


def test_box_crossing_polyline():
    box = geometry.box_corners(np.array([0.0, 0.0]), 0.3, 4.0, 2.0)
    assert geometry.polygon_hits_polyline(box, np.array([[-5.0, 0.5], [5.0, 0.5]]))
    assert not geometry.polygon_hits_polyline(box, np.array([[-5.0, 3.0], [5.0, 3.0]]))
    # a short polyline entirely inside the box
    assert geometry.polygon_hits_polyline(box, np.array([[0.1, 0.1], [0.2, 0.1]]))


def test_heading_from_motion_keeps_last_heading_when_still():
    xy = np.array([[0, 0], [1, 0], [1, 0.01], [1, 1]], dtype=float)
    yaw = geometry.heading_from_motion(xy, initial_yaw=0.5)
    np.testing.assert_allclose(yaw, [0.5, 0.0, 0.0, np.pi / 2])


def test_tile_polylines_crops_and_masks():
    line = np.array([[0.0, 0.0], [100.0, 0.0]])
    pieces, mask = geometry.tile_polylines([line], np.array([0.0, 0.0, 0.0]), 10.0, 8, 5, 1.0)
    assert mask.any()
    assert np.abs(pieces[mask]).max() <= 14.0
