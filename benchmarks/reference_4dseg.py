"""The reference per-window computation (UNIT's 4D-Seg preprocessing for SemanticKITTI), re-implemented
step by step with the same numerical choices, for side-by-side benchmarks only:

- every scan: float64 points, frame index as 4th column, the elliptic ego distance in the sensor
  frame, the pose applied, stacked onto the window with np.vstack;
- grid_sample: round(x / [0.05, 0.05, 0.05, 5]), np.unique(axis=0) with first indices and inverse,
  means accumulated with np.add.at into float32, t × 0.03;
- ground flag and ego distance of a cell from its first point;
- hdbscan.HDBSCAN(min_cluster_size=300, min_samples=1, leaf_size=100, gen_min_span_tree=False,
  core_dist_n_jobs=1) with the library's default approximate minimum spanning tree, on the
  non-ground cells (x, y, z, t);
- ego cells → −1 after clustering; labels to points; renumbered by size, < 50 points → −1.
"""

from __future__ import annotations

import numpy as np


def reference_window(
    points_list, poses, ground_list, resolution=(0.05, 0.05, 0.05, 5), temporal_weight=0.03, ego_radius=2.2, approx=True
):
    """Per-point window labels (int16 as the reference writes them) for one window."""
    import hdbscan

    points_set = np.empty((0, 4))
    distance = []
    for t, (p, pose) in enumerate(zip(points_list, poses)):
        p_set = p.astype(np.float32).copy()
        p_set[:, 3] = t
        ref = p_set[:, :2] - [0.5, 0.0]
        ref[:, 0] *= 0.75
        distance.append(np.linalg.norm(ref, axis=1))
        h = np.hstack((p_set[:, :3], np.ones_like(p_set[:, :1])))
        p_set[:, :3] = np.sum(np.expand_dims(h, 2) * pose.T, axis=1)[:, :3]
        points_set = np.vstack([points_set, p_set])
    distance = np.concatenate(distance)
    ground = np.concatenate(ground_list)

    sparse = np.round(points_set[:, :4] / np.asarray(resolution))
    sparse -= sparse.min(0, keepdims=True)
    sparse = sparse.astype(np.int32)
    _, indexes, inverse = np.unique(sparse, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    cells = np.zeros((len(indexes), 4), dtype=np.float32)
    np.add.at(cells, inverse, points_set)
    _, count = np.unique(inverse, return_counts=True)
    cells = cells / count[:, None]
    cells[:, 3] *= temporal_weight

    cell_ground = ground[indexes]
    clusterer = hdbscan.HDBSCAN(
        min_cluster_size=300,
        min_samples=1,
        gen_min_span_tree=False,
        leaf_size=100,
        core_dist_n_jobs=1,
        approx_min_span_tree=approx,
    )
    clusterer.fit(cells[~cell_ground])
    lab = clusterer.labels_.copy()
    lab[lab >= 0] += 1
    segments = np.full(len(cells), -1, dtype=np.int32)
    segments[cell_ground] = 0
    segments[~cell_ground] = lab
    segments[(distance[indexes] < ego_radius) & ~cell_ground] = -1
    per_point = segments[inverse]
    # renumber by size, small segments to −1, through a dict and np.vectorize as order_segments does
    from collections import defaultdict

    ids, counts = np.unique(per_point[per_point > 0], return_counts=True)
    order = np.argsort(counts)[::-1]
    keep = counts[order] >= 50
    mapping = defaultdict(lambda: -1, zip(ids[order][keep].tolist(), range(1, int(keep.sum()) + 1)))
    mapping[0] = 0
    return np.vectorize(mapping.__getitem__)(per_point).astype(np.int16)
