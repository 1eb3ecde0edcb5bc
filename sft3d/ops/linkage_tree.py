"""HDBSCAN's cluster extraction from a minimum spanning tree, in numba: single-linkage dendrogram →
condensed tree (min_cluster_size) → stabilities → excess-of-mass selection → labels.

Same rules as the hdbscan library (``label``, ``condense_tree``, ``compute_stability``,
``get_clusters`` with method "eom", no single cluster, no epsilon), but O(n) passes instead of
per-node breadth-first searches, which matters at a million points (the library takes ~10 s there).
Cluster numbering may differ from the library's; the partition into clusters is the same.
"""

from __future__ import annotations

import numpy as np

from .emst import njit  # noqa: F401  (sets NUMBA_CACHE_DIR before numba is imported)


@njit(cache=True)
def _single_linkage(u, v, w, n):
    """Dendrogram from MST edges sorted by weight. Internal node n+i merges left[i] and right[i]."""
    m = n - 1
    parent = np.arange(2 * n - 1)
    size = np.ones(2 * n - 1, dtype=np.int64)
    left = np.empty(m, dtype=np.int64)
    right = np.empty(m, dtype=np.int64)
    for i in range(m):
        a = u[i]
        while parent[a] != a:
            a = parent[a]
        b = v[i]
        while parent[b] != b:
            b = parent[b]
        # path compression for the next finds
        x = u[i]
        while parent[x] != a:
            nx = parent[x]
            parent[x] = a
            x = nx
        x = v[i]
        while parent[x] != b:
            nx = parent[x]
            parent[x] = b
            x = nx
        node = n + i
        left[i] = a
        right[i] = b
        size[node] = size[a] + size[b]
        parent[a] = node
        parent[b] = node
    return left, right, size


@njit(cache=True)
def _condense(left, right, w, size, n, min_cluster_size):
    """Rows (parent cluster, child, lambda, child size) of the condensed tree; clusters are n, n+1, …"""
    total = 2 * n - 1
    relabel = np.full(total, -1, dtype=np.int64)
    fall_label = np.full(total, -1, dtype=np.int64)  # for nodes inside a subtree that fell out
    fall_lambda = np.zeros(total)
    root = total - 1
    relabel[root] = n
    next_label = n + 1
    cap = 2 * n
    r_parent = np.empty(cap, dtype=np.int64)
    r_child = np.empty(cap, dtype=np.int64)
    r_lambda = np.empty(cap)
    r_size = np.empty(cap, dtype=np.int64)
    k = 0
    for node in range(root, n - 1, -1):
        i = node - n
        a = left[i]
        b = right[i]
        if fall_label[node] >= 0:  # inside a fallen subtree: hand the fall down to the children
            for c in (a, b):
                if c < n:
                    r_parent[k] = fall_label[node]
                    r_child[k] = c
                    r_lambda[k] = fall_lambda[node]
                    r_size[k] = 1
                    k += 1
                else:
                    fall_label[c] = fall_label[node]
                    fall_lambda[c] = fall_lambda[node]
            continue
        lam = 1.0 / w[i] if w[i] > 0.0 else np.inf
        here = relabel[node]
        ca = size[a]
        cb = size[b]
        big_a = ca >= min_cluster_size
        big_b = cb >= min_cluster_size
        if big_a and big_b:
            for c, cs in ((a, ca), (b, cb)):
                relabel[c] = next_label
                r_parent[k] = here
                r_child[k] = next_label
                r_lambda[k] = lam
                r_size[k] = cs
                k += 1
                next_label += 1
        else:
            for c, big in ((a, big_a), (b, big_b)):
                if big:
                    relabel[c] = here  # the cluster goes on under the same label
                elif c < n:
                    r_parent[k] = here
                    r_child[k] = c
                    r_lambda[k] = lam
                    r_size[k] = 1
                    k += 1
                else:
                    fall_label[c] = here
                    fall_lambda[c] = lam
    return r_parent[:k], r_child[:k], r_lambda[:k], r_size[:k], next_label


@njit(cache=True)
def _select_eom(r_parent, r_child, r_lambda, r_size, n, n_labels):
    """Excess-of-mass selection; returns a (n,) label per point (-1 noise) numbered by cluster id."""
    n_clusters = n_labels - n
    birth = np.zeros(n_clusters)
    cparent = np.full(n_clusters, -1, dtype=np.int64)
    for r in range(r_parent.shape[0]):
        c = r_child[r]
        if c >= n:
            birth[c - n] = r_lambda[r]
            cparent[c - n] = r_parent[r] - n
    stability = np.zeros(n_clusters)
    for r in range(r_parent.shape[0]):
        p = r_parent[r] - n
        stability[p] += (r_lambda[r] - birth[p]) * r_size[r]
    # children have larger ids than their parents: descending order is bottom-up
    child_sum = np.zeros(n_clusters)
    chose_self = np.zeros(n_clusters, dtype=np.bool_)
    for c in range(n_clusters - 1, 0, -1):  # the root (0) is never a cluster
        if child_sum[c] > stability[c]:
            stability[c] = child_sum[c]
        else:
            chose_self[c] = True
        child_sum[cparent[c]] += stability[c]
    selected_anc = np.full(n_clusters, -1, dtype=np.int64)
    for c in range(1, n_clusters):  # top-down: the nearest selected ancestor (or self)
        up = selected_anc[cparent[c]]
        selected_anc[c] = up if up >= 0 else (c if chose_self[c] else -1)
    labels = np.full(n, -1, dtype=np.int64)
    for r in range(r_parent.shape[0]):
        c = r_child[r]
        if c < n:
            labels[c] = selected_anc[r_parent[r] - n]
    return labels


def hdbscan_from_mst(mst: np.ndarray, n: int, min_cluster_size: int) -> np.ndarray:
    """(n,) int64 cluster labels (0..K-1 in cluster-tree order, -1 noise) from a weight-sorted MST."""
    if n < 2 or len(mst) == 0:
        return np.full(n, -1, dtype=np.int64)
    u = mst[:, 0].astype(np.int64)
    v = mst[:, 1].astype(np.int64)
    w = np.ascontiguousarray(mst[:, 2])
    left, right, size = _single_linkage(u, v, w, n)
    rp, rc, rl, rs, n_labels = _condense(left, right, w, size, n, min_cluster_size)
    raw = _select_eom(rp, rc, rl, rs, n, n_labels)
    ids = np.unique(raw[raw >= 0])
    out = np.full(n, -1, dtype=np.int64)
    out[raw >= 0] = np.searchsorted(ids, raw[raw >= 0])
    return out
