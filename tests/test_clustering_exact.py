"""The fast exact clustering against slow, obviously correct references: a dense-matrix MST and the
hdbscan library itself."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
from scipy.spatial.distance import pdist, squareform
from sklearn.metrics import adjusted_rand_score

from sft3d.ops.emst import euclidean_mst
from sft3d.ops.linkage_tree import hdbscan_from_mst


def _blobs(rng, dims, n_blobs=6, spread=0.3):
    parts = [rng.normal(c, spread, (int(rng.integers(80, 400)), dims)) for c in rng.uniform(-6, 6, (n_blobs, dims))]
    parts.append(rng.uniform(-9, 9, (150, dims)))
    return np.concatenate(parts)


@pytest.mark.parametrize("dims, k, seed", [(2, 4, 0), (3, 6, 1), (4, 8, 2), (4, 2, 3), (4, 16, 4)])
def test_mst_weight_and_spanning_against_dense_reference(dims, k, seed):
    rng = np.random.default_rng(seed)
    X = _blobs(rng, dims)
    X = np.concatenate([X, X[:20]])  # exact duplicates: zero-length edges
    edges = euclidean_mst(X, k=k)
    n = len(X)
    assert edges.shape == (n - 1, 3)
    assert np.all(np.diff(edges[:, 2]) >= 0)
    g = coo_matrix((np.ones(n - 1), (edges[:, 0].astype(int), edges[:, 1].astype(int))), shape=(n, n))
    assert connected_components(g, directed=False)[0] == 1
    np.testing.assert_allclose(
        edges[:, 2], np.linalg.norm(X[edges[:, 0].astype(int)] - X[edges[:, 1].astype(int)], axis=1)
    )
    # duplicates only add zero-length edges, so the reference MST is the one of the distinct points
    reference = minimum_spanning_tree(squareform(pdist(np.unique(X, axis=0)))).sum()
    assert edges[:, 2].sum() == pytest.approx(reference, rel=1e-12, abs=1e-9)


def test_labels_equal_the_hdbscan_library_exact_tree():
    import hdbscan

    rng = np.random.default_rng(7)
    for trial in range(3):
        X = _blobs(rng, 4, n_blobs=8, spread=0.4)
        ref = (
            hdbscan.HDBSCAN(
                min_cluster_size=50, min_samples=1, approx_min_span_tree=False, gen_min_span_tree=False, leaf_size=100
            )
            .fit(X)
            .labels_
        )
        ours = hdbscan_from_mst(euclidean_mst(X, k=6), len(X), 50)
        assert adjusted_rand_score(ref, ours) == 1.0
        np.testing.assert_array_equal(ref < 0, ours < 0)


def test_tiny_inputs():
    assert euclidean_mst(np.zeros((1, 4))).shape == (0, 3)
    e = euclidean_mst(np.array([[0.0, 0, 0, 0], [3.0, 4, 0, 0]]))
    np.testing.assert_allclose(e, [[0, 1, 5.0]])
    assert (hdbscan_from_mst(e, 2, 300) == -1).all()
