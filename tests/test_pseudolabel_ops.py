"""The pseudo-label kernels on cases computed by hand: grid cells, ego distance, size ordering, hulls,
linking."""

from __future__ import annotations

import numpy as np
import pytest

from sft3d.ops.bev import clip_convex, convex_hull, hull_iou, polygon_area
from sft3d.ops.linking import hull_links, overlap_links, segment_hulls
from sft3d.ops.segments import order_by_size, window_labels
from sft3d.ops.voxel import elliptic_ego_distance, grid_cells
from sft3d.ops.windows import nearest_window, window_bounds


def test_grid_cells_by_hand():
    # voxel 0.1 m, 5 frames per cell, time scale 0.03
    xyz = np.array(
        [
            [0.00, 0.00, 0.00],  # frame 0 → key (0, 0, 0, 0)
            [0.04, 0.00, 0.00],  # round(0.4) = 0 → same cell
            [0.06, 0.00, 0.00],  # round(0.6) = 1 → next cell in x
            [0.02, 0.01, 0.00],  # frame 3 → round(3/5 = 0.6) = 1: other time bin
            [0.01, 0.00, 0.00],  # frame 2 → round(0.4) = 0: first cell again
        ]
    )
    frame = np.array([0, 0, 0, 3, 2])
    c = grid_cells(xyz, frame, voxel=0.1, frames_per_cell=5, time_scale=0.03)
    assert len(c.count) == 3
    # cells in key order: (0,0,0,0), (0,0,0,1), (1,0,0,0)
    np.testing.assert_array_equal(c.point_cell, [0, 0, 2, 1, 0])
    np.testing.assert_array_equal(c.count, [3, 1, 1])
    np.testing.assert_array_equal(c.first, [0, 3, 2])  # each cell's first point in input order
    np.testing.assert_allclose(c.xyzt[0], [(0.0 + 0.04 + 0.01) / 3, 0, 0, (0 + 0 + 2) / 3 * 0.03], rtol=1e-6)
    np.testing.assert_allclose(c.xyzt[1], [0.02, 0.01, 0.0, 3 * 0.03], rtol=1e-6)


def test_grid_cells_round_half_to_even_like_the_reference():
    # 1.25 / 0.5 = 2.5 rounds to 2, 1.75 / 0.5 = 3.5 rounds to 4 (numpy's round-half-to-even)
    xyz = np.array([[1.25, 0, 0], [1.0, 0, 0], [1.75, 0, 0], [2.0, 0, 0]])
    c = grid_cells(xyz, np.zeros(4, int), voxel=0.5, frames_per_cell=5, time_scale=0.03)
    assert c.point_cell[0] == c.point_cell[1] and c.point_cell[2] == c.point_cell[3]


def test_elliptic_ego_distance_by_hand():
    d = elliptic_ego_distance(np.array([[0.5, 0.0], [2.5, 0.0], [0.5, 2.0], [-1.5, 0.0]]))
    np.testing.assert_allclose(d, [0.0, 1.5, 2.0, 1.5])


def test_window_labels_ego_cells_become_noise_after_clustering():
    cell_labels = np.array([0, 0, 1, -1])
    ego = np.array([False, True, False, False])
    point_cell = np.array([0, 0, 1, 2, 2, 2, 3, -1])
    out = window_labels(cell_labels, ego, point_cell, min_points=1)
    # cluster 0 keeps cell 0 (2 points), cell 1 (ego) → −1; cluster 1: 3 points → id 1 (largest)
    np.testing.assert_array_equal(out, [2, 2, -1, 1, 1, 1, -1, 0])


def test_order_by_size_and_the_min_points_rule():
    labels = np.array([0, -1, 7, 7, 7, 3, 3, 9, 9, 9, 9, 5])
    out = order_by_size(labels, min_points=2)
    # sizes: 9 → 4, 7 → 3, 3 → 2, 5 → 1 (< 2 → −1)
    np.testing.assert_array_equal(out, [0, -1, 2, 2, 2, 3, 3, 1, 1, 1, 1, -1])
    tie = order_by_size(np.array([4, 4, 2, 2]), min_points=1)
    np.testing.assert_array_equal(tie, [2, 2, 1, 1])  # equal sizes: lower old id first


def test_windows_like_the_reference():
    assert window_bounds(100, 40, 40) == [(0, 40), (40, 80), (80, 100)]
    assert window_bounds(80, 40, 40) == [(0, 40), (40, 80)]
    assert window_bounds(20, 12, 4) == [(0, 12), (4, 16), (8, 20)]
    b = window_bounds(20, 12, 4)
    assert [nearest_window(b, s) for s in (0, 6, 9, 10, 19)] == [0, 0, 1, 1, 2]


def test_convex_hull_and_polygon_iou_by_hand():
    square = convex_hull(np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [0.2, 0.9]]))
    assert len(square) == 4 and polygon_area(square) == pytest.approx(1.0)
    shifted = square + [0.5, 0.0]
    assert polygon_area(clip_convex(square, shifted)) == pytest.approx(0.5)
    assert hull_iou(square, shifted) == pytest.approx(0.5 / 1.5)
    assert hull_iou(square, square + [3, 0]) == 0.0
    assert polygon_area(convex_hull(np.array([[0, 0], [1, 1], [2, 2]]))) == 0.0  # collinear


def _box_points(cx, cy, n=200, size=2.0, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-size / 2, size / 2, (n, 2)) + [cx, cy]


def test_hull_links_keep_ids_do_not_swap_neighbours_and_drop_vanished_segments():
    # last scan of window k: A at (0, 0), B at (2.6, 0) (close neighbours), C at (20, 0)
    prev_xy = np.concatenate([_box_points(0, 0), _box_points(2.6, 0, seed=1), _box_points(20, 0, seed=2)])
    prev_lab = np.repeat([1, 2, 3], 200)
    # first scan of window k+1: both moved 0.3 m in +x, local ids swapped; C vanished; D is new elsewhere
    next_xy = np.concatenate([_box_points(2.9, 0, seed=3), _box_points(0.3, 0, seed=4), _box_points(-20, 5, seed=5)])
    next_lab = np.repeat([1, 2, 3], 200)
    links = hull_links(segment_hulls(prev_xy, prev_lab, 5), segment_hulls(next_xy, next_lab, 5), 0.5)
    pairs = {(a, b) for a, b, _ in links}
    assert pairs == {(1, 2), (2, 1)}  # A → its new id 2, B → 1; C and D are not linked


def test_a_moving_object_links_through_its_own_motion():
    from sft3d.ops.linking import segment_centroids, shifted

    # a car 4 × 1.8 m moving 1.5 m per scan along x: hulls of consecutive scans overlap with IoU 0.45
    before, last, first = (
        _box_points(x, 0, n=400, size=1.0, seed=s) * [4, 1.8] for x, s in ((0, 1), (0.375, 2), (0.75, 3))
    )
    lab = np.ones(400, int)
    a, b = segment_hulls(last, lab, 5), segment_hulls(first, lab, 5)
    assert hull_links(a, b, 0.5) == []
    step = segment_centroids(last, lab)[1] - segment_centroids(before, lab)[1]
    moved = {1: shifted(a[1], step)}
    assert [(x, y) for x, y, _ in hull_links(a, b, 0.5, moved)] == [(1, 1)]


def test_overlap_links_by_point_iou():
    prev = np.array([1, 1, 1, 1, 2, 2, 2, 0, -1, 3])
    nxt = np.array([5, 5, 5, 6, 7, 7, 7, 0, -1, 8])
    links = {(a, b): round(v, 3) for a, b, v in overlap_links(prev, nxt, 0.5, min_points=2)}
    assert links == {(1, 5): 0.75, (2, 7): 1.0}  # 3 (one point) is too small to link
