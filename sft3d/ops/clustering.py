"""HDBSCAN on 4D cells, by one of several implementations with the same parameters."""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError

METHODS = ("sft3d", "hdbscan", "hdbscan-approx", "fast_hdbscan")


def cluster_cells(
    X: np.ndarray, method: str, min_cluster_size: int, min_samples: int = 1, knn: int = 8, leaf_size: int = 100
) -> np.ndarray:
    """(C,) int64 labels of (C, d) float32 cells: −1 noise, clusters 0..K−1."""
    n = len(X)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if n <= min_cluster_size:
        return np.full(n, -1, dtype=np.int64)
    if method == "sft3d":
        if min_samples != 1:
            raise ConfigError(
                f"cluster.method sft3d needs cluster.min_samples 1 (got {min_samples}); "
                "use method hdbscan for other values"
            )
        from .emst import euclidean_mst
        from .linkage_tree import hdbscan_from_mst

        return hdbscan_from_mst(euclidean_mst(X.astype(np.float64), k=knn), n, min_cluster_size)
    if method in ("hdbscan", "hdbscan-approx"):
        import hdbscan

        c = hdbscan.HDBSCAN(
            min_cluster_size=min_cluster_size,
            min_samples=min_samples,
            leaf_size=leaf_size,
            gen_min_span_tree=False,
            core_dist_n_jobs=1,
            approx_min_span_tree=(method == "hdbscan-approx"),
        )
        return c.fit(X).labels_.astype(np.int64)
    if method == "fast_hdbscan":
        import fast_hdbscan

        c = fast_hdbscan.HDBSCAN(min_cluster_size=min_cluster_size, min_samples=min_samples)
        return c.fit(X.astype(np.float64)).labels_.astype(np.int64)
    raise ConfigError(f"unknown cluster.method {method!r} (choose from {', '.join(METHODS)})")
