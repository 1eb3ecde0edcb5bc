"""Exact Euclidean minimum spanning tree, fast: k-nearest-neighbour lists resolve most of Borůvka's
"nearest point outside my component" questions, and a component-aware KD-tree search answers the rest.

Why this is exact: in each Borůvka round, a component's lightest outgoing edge starts at one of its
points p. If p's sorted kNN list holds a point of another component, the first such point is p's
nearest foreign point. If not, every foreign point is at least r_k(p) (p's k-th neighbour distance)
away, so p matters only when r_k(p) is below the best edge found so far; those points are searched
exactly in a KD-tree whose nodes know when all their points belong to one component (pruned).
With min_samples = 1 the HDBSCAN mutual-reachability distance is the Euclidean distance, so this tree
is exactly what the hdbscan library's exact Borůvka computes (up to the order of equal weights).
"""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "sft3d", "numba"))

import numba  # noqa: E402
from numba import njit, prange  # noqa: E402


@njit(cache=True)
def _find(parent, x):
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:
        nxt = parent[x]
        parent[x] = root
        x = nxt
    return root


@njit(cache=True, parallel=True)
def _knn_candidates(comp, nbr, dist, cand_d, cand_j, nf_d, nf_j):
    """Each point's nearest foreign point when known exactly: a point found by an earlier search that
    is still foreign (the foreign set only shrinks, so it is still the nearest), else the first foreign
    point of the sorted kNN list."""
    n, k = nbr.shape
    for p in prange(n):
        c = comp[p]
        j = nf_j[p]
        if j >= 0 and comp[j] != c:
            cand_d[p] = nf_d[p]
            cand_j[p] = j
            continue
        cand_d[p] = np.inf
        cand_j[p] = -1
        for m in range(k):
            j = nbr[p, m]
            if j < 0 or j == p:
                continue
            if comp[j] != c:
                cand_d[p] = dist[p, m]
                cand_j[p] = j
                break


@njit(cache=True)
def _node_components(comp, idx_array, node_start, node_end, n_nodes):
    """node_comp[i] = the component of every point under node i, or -1 when mixed (heap layout)."""
    node_comp = np.full(n_nodes, -1, dtype=np.int64)
    for i in range(n_nodes - 1, -1, -1):
        left = 2 * i + 1
        if left >= n_nodes:  # leaf
            c = comp[idx_array[node_start[i]]]
            same = True
            for q in range(node_start[i] + 1, node_end[i]):
                if comp[idx_array[q]] != c:
                    same = False
                    break
            node_comp[i] = c if same else -1
        else:
            a = node_comp[left]
            b = node_comp[left + 1] if left + 1 < n_nodes else a
            node_comp[i] = a if (a == b and a >= 0) else -1
    return node_comp


@njit(cache=True)
def _box_dist2(x, lo, hi, node):
    s = 0.0
    for d in range(x.shape[0]):
        v = x[d]
        if v < lo[node, d]:
            t = lo[node, d] - v
            s += t * t
        elif v > hi[node, d]:
            t = v - hi[node, d]
            s += t * t
    return s


@njit(cache=True)
def _push_children(stack, top, left, right, dl, dr, n_nodes):
    """Push a node's children, the farther first, so that the nearer one is searched first."""
    if dl <= dr:
        if right < n_nodes:
            stack[top] = right
            top += 1
        stack[top] = left
        top += 1
    else:
        stack[top] = left
        top += 1
        if right < n_nodes:
            stack[top] = right
            top += 1
    return top


@njit(cache=True)
def _nearest_foreign(p, X, comp, idx_array, node_start, node_end, lo, hi, node_comp, bound2):
    """Nearest point of another component than p's within sqrt(bound2); (d2, j) or (bound2, -1)."""
    n_nodes = node_start.shape[0]
    c = comp[p]
    x = X[p]
    best2 = bound2
    best_j = -1
    stack = np.empty(128, dtype=np.int64)
    top = 0
    stack[top] = 0
    top += 1
    while top > 0:
        top -= 1
        node = stack[top]
        if node_comp[node] == c:
            continue
        if _box_dist2(x, lo, hi, node) >= best2:
            continue
        left = 2 * node + 1
        if left >= n_nodes:
            for q in range(node_start[node], node_end[node]):
                j = idx_array[q]
                if comp[j] == c:
                    continue
                s = 0.0
                for d in range(x.shape[0]):
                    t = X[j, d] - x[d]
                    s += t * t
                if s < best2:
                    best2 = s
                    best_j = j
        else:
            right = left + 1
            dl = _box_dist2(x, lo, hi, left)
            dr = _box_dist2(x, lo, hi, right) if right < n_nodes else np.inf
            top = _push_children(stack, top, left, right, dl, dr, n_nodes)
    return best2, best_j


@njit(cache=True)
def _box_box_dist2(lo, hi, a, b):
    s = 0.0
    for d in range(lo.shape[1]):
        t = lo[b, d] - hi[a, d]
        u = lo[a, d] - hi[b, d]
        if t > 0:
            s += t * t
        elif u > 0:
            s += u * u
    return s


@njit(cache=True, parallel=True)
def _leaf_lower_bounds(leaves, X, comp, idx_array, node_start, node_end, lo, hi, node_comp, comp_best, out):  # noqa: C901
    """For each pure leaf (all its points in one component c), the squared distance from its box to the
    nearest point of another component, searched only up to c's best edge (else that bound)."""
    n_nodes = node_start.shape[0]
    for t in prange(leaves.shape[0]):
        leaf = leaves[t]
        c = node_comp[leaf]
        b = comp_best[c]
        best2 = b * b if np.isfinite(b) else np.inf
        stack = np.empty(128, dtype=np.int64)
        top = 0
        stack[top] = 0
        top += 1
        while top > 0:
            top -= 1
            node = stack[top]
            if node_comp[node] == c:
                continue
            if _box_box_dist2(lo, hi, leaf, node) >= best2:
                continue
            left = 2 * node + 1
            if left >= n_nodes:
                for q in range(node_start[node], node_end[node]):
                    j = idx_array[q]
                    if comp[j] == c:
                        continue
                    s = 0.0
                    for d in range(X.shape[1]):
                        v = X[j, d]
                        if v < lo[leaf, d]:
                            e = lo[leaf, d] - v
                            s += e * e
                        elif v > hi[leaf, d]:
                            e = v - hi[leaf, d]
                            s += e * e
                    if s < best2:
                        best2 = s
            else:
                right = left + 1
                dl = _box_box_dist2(lo, hi, leaf, left)
                dr = _box_box_dist2(lo, hi, leaf, right) if right < n_nodes else np.inf
                top = _push_children(stack, top, left, right, dl, dr, n_nodes)
        out[t] = best2


@njit(cache=True, parallel=True)
def _search_tasks(
    order,
    task_start,
    task_end,
    task_step,
    X,
    comp,
    idx_array,
    node_start,
    node_end,
    lo,
    hi,
    node_comp,
    comp_best,
    lower,
    nf_d,
    nf_j,
    task_d,
    task_u,
    task_v,
):
    """Search unresolved points, one task per (component, chunk): a task walks its component's points
    (sorted by lower bound) with a stride, tightening its own bound as it finds better edges.

    ``lower[p]`` bounds p's distance to any point outside its component from below. It stays valid in
    later rounds (components only grow), so each search raises it: to the distance found (and then
    the point found is cached in nf_d / nf_j), or to the bound the search was cut at."""
    for t in prange(task_start.shape[0]):
        first = order[task_start[t]]
        c = comp[first]
        b = comp_best[c]
        bound2 = b * b if np.isfinite(b) else np.inf
        bu = -1
        bv = -1
        for q in range(task_start[t], task_end[t], task_step[t]):
            p = order[q]
            if lower[p] * lower[p] >= bound2:
                continue
            d2, j = _nearest_foreign(p, X, comp, idx_array, node_start, node_end, lo, hi, node_comp, bound2)
            lower[p] = np.sqrt(d2)
            if j >= 0:
                nf_d[p] = lower[p]
                nf_j[p] = j
                if d2 < bound2:
                    bound2 = d2
                    bu = p
                    bv = j
        task_d[t] = np.sqrt(bound2) if bu >= 0 else np.inf
        task_u[t] = bu
        task_v[t] = bv


@njit(cache=True)
def _component_best(comp, cand_d, cand_j, n_comp):
    best_d = np.full(n_comp, np.inf)
    best_u = np.full(n_comp, -1, dtype=np.int64)
    best_v = np.full(n_comp, -1, dtype=np.int64)
    for p in range(comp.shape[0]):
        c = comp[p]
        d = cand_d[p]
        if d < best_d[c]:
            best_d[c] = d
            best_u[c] = p
            best_v[c] = cand_j[p]
    return best_d, best_u, best_v


@njit(cache=True)
def _merge(parent, comp, best_d, best_u, best_v, edges, n_edges):
    for c in range(best_d.shape[0]):
        u = best_u[c]
        if u < 0:
            continue
        v = best_v[c]
        ru = _find(parent, u)
        rv = _find(parent, v)
        if ru != rv:
            parent[ru] = rv
            edges[n_edges, 0] = u
            edges[n_edges, 1] = v
            edges[n_edges, 2] = best_d[c]
            n_edges += 1
    return n_edges


@njit(cache=True)
def _relabel(parent, comp):
    n = comp.shape[0]
    label = np.full(n, -1, dtype=np.int64)
    m = 0
    for p in range(n):
        r = _find(parent, p)
        if label[r] < 0:
            label[r] = m
            m += 1
        comp[p] = label[r]
    return m


def euclidean_mst(X: np.ndarray, k: int = 6, workers: int = -1, leaf_size: int = 32) -> np.ndarray:  # noqa: C901
    """(n − 1, 3) float64 edges [u, v, distance] of the exact Euclidean MST of (n, d) points, by weight.

    Ties between equal distances are broken arbitrarily, as in any MST code.
    """
    from scipy.spatial import cKDTree
    from sklearn.neighbors import KDTree

    X = np.ascontiguousarray(X, dtype=np.float64)
    n = len(X)
    if n < 2:
        return np.zeros((0, 3))
    k = min(k, n - 1)
    dist, nbr = cKDTree(X).query(X, k=k + 1, workers=workers)
    nbr = nbr.astype(np.int32)  # half the memory of the library's int64
    lower = dist[:, -1].copy()  # every point not in p's list is at least its k-th distance away
    nf_d = np.full(n, np.inf)
    nf_j = np.full(n, -1, dtype=np.int64)
    threads = numba.get_num_threads()

    tree = KDTree(X, leaf_size=leaf_size)
    _, idx_array, node_data, node_bounds = tree.get_arrays()
    idx_array = np.asarray(idx_array, dtype=np.int64)
    node_start = np.asarray(node_data["idx_start"], dtype=np.int64)
    node_end = np.asarray(node_data["idx_end"], dtype=np.int64)
    lo = np.ascontiguousarray(node_bounds[0])
    hi = np.ascontiguousarray(node_bounds[1])
    n_nodes = len(node_start)
    first_leaf = (n_nodes - 1) // 2
    point_leaf = np.empty(n, dtype=np.int64)
    for leaf in range(first_leaf, n_nodes):
        point_leaf[idx_array[node_start[leaf] : node_end[leaf]]] = leaf

    parent = np.arange(n, dtype=np.int64)
    comp = np.arange(n, dtype=np.int64)
    n_comp = n
    edges = np.zeros((n - 1, 3))
    n_edges = 0
    cand_d = np.empty(n)
    cand_j = np.empty(n, dtype=np.int64)
    while n_comp > 1:
        _knn_candidates(comp, nbr, dist, cand_d, cand_j, nf_d, nf_j)
        found = cand_j >= 0
        lower[found] = np.maximum(lower[found], cand_d[found])
        best_d, best_u, best_v = _component_best(comp, cand_d, cand_j, n_comp)
        # points whose kNN lists hold no foreign point but could still beat their component's best
        need = (cand_j < 0) & (lower < best_d[comp])
        if need.any():
            # Borůvka stays correct when a round adds the lightest edges of only some components, as
            # long as it adds one: leave out the component with the most points to search (in late
            # rounds the giant one), whose edge the others' searches find anyway.
            per_comp = np.bincount(comp[need], minlength=n_comp)
            if n_comp > 1 and np.count_nonzero(np.isfinite(best_d) | (per_comp > 0)) > 1:
                heavy = int(np.argmax(per_comp))
                need &= comp != heavy
                best_d[heavy], best_u[heavy], best_v[heavy] = np.inf, -1, -1
        node_comp = None
        if need.any():
            # leaf-level pruning: a pure leaf whose box is at least the component's best edge away from
            # every foreign point holds no point that can beat it; its points skip the search, and keep
            # that distance as their lower bound (valid in later rounds too)
            node_comp = _node_components(comp, idx_array, node_start, node_end, n_nodes)
            need_leaf = np.zeros(n_nodes, dtype=np.bool_)
            need_leaf[point_leaf[need]] = True
            leaves = np.flatnonzero(need_leaf & (node_comp >= 0)).astype(np.int64)
            if len(leaves):
                lb2 = np.empty(len(leaves))
                _leaf_lower_bounds(leaves, X, comp, idx_array, node_start, node_end, lo, hi, node_comp, best_d, lb2)
                leaf_lb = np.zeros(n_nodes)
                leaf_lb[leaves] = np.sqrt(lb2)
                lb_p = leaf_lb[point_leaf]
                lower = np.maximum(lower, lb_p)
                need &= lower < best_d[comp]
        if need.any():
            pts = np.flatnonzero(need)
            # within a component, the most promising points (smallest lower bound) first: a tight bound
            # found early lets the remaining points be skipped without a search
            order = pts[np.lexsort((lower[pts], comp[pts]))]
            cuts = np.flatnonzero(np.diff(comp[order])) + 1
            starts = np.concatenate([[0], cuts])
            ends = np.concatenate([cuts, [len(order)]])
            # big components are split into strided chunks so that every thread has work
            sizes = ends - starts
            chunks = np.maximum(1, np.minimum(4 * threads, sizes // 2048))
            task_comp_start = np.repeat(starts, chunks)
            task_offset = np.concatenate([np.arange(m) for m in chunks])
            task_start = (task_comp_start + task_offset).astype(np.int64)
            task_end = np.repeat(ends, chunks).astype(np.int64)
            task_step = np.repeat(chunks, chunks).astype(np.int64)
            nt = len(task_start)
            task_d, task_u, task_v = np.empty(nt), np.empty(nt, dtype=np.int64), np.empty(nt, dtype=np.int64)
            _search_tasks(
                order,
                task_start,
                task_end,
                task_step,
                X,
                comp,
                idx_array,
                node_start,
                node_end,
                lo,
                hi,
                node_comp,
                best_d,
                lower,
                nf_d,
                nf_j,
                task_d,
                task_u,
                task_v,
            )
            better = np.flatnonzero(task_u >= 0)
            for t in better[np.argsort(task_d[better], kind="stable")[::-1]]:
                c = comp[task_u[t]]
                if task_d[t] < best_d[c]:
                    best_d[c], best_u[c], best_v[c] = task_d[t], task_u[t], task_v[t]
        n_edges = _merge(parent, comp, best_d, best_u, best_v, edges, n_edges)
        n_comp = _relabel(parent, comp)
    edges = edges[:n_edges]
    return edges[np.argsort(edges[:, 2], kind="stable")]
