"""Point-sampled matching and mask losses, after Mask2Former (Cheng et al., arXiv 2112.01527, §3.3):
the matching cost of a decoder layer is computed on K voxels drawn uniformly, the matched pairs' mask
losses on K voxels per pair drawn by importance — ``oversample`` × K candidates drawn uniformly,
the ``importance`` × K of them where the query's mask is the least certain (|logit| smallest), the
rest drawn uniformly — instead of on every voxel.

Shapes: a scan has M voxels, m of them valid (taking part in the loss); ``logits`` (M, Q); ``masks``
(I, M) float {0, 1}, one row per target instance; K points. Indices are voxel rows of ``logits``.

Sums over the points are scaled by m / K, the estimate of the sums over every valid voxel, so that
with every valid voxel sampled once (K ≥ m) the cost and the losses are exactly the full ones
(``losses.pairwise_cost`` and ``losses.matched_mask_losses``): BCE is a mean (unbiased under uniform
sampling), Dice a ratio of sums (a ratio estimator: its bias shrinks as 1/K). The importance-sampled
losses are not reweighted, as in Mask2Former: they weigh the uncertain voxels more by design.

Every draw comes from the numpy generator the caller passes (the trainer's, seeded by (seed, step)),
so a resumed run draws the same points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

BCE_COST = 5.0  # the matching cost's weights (losses.pairwise_cost reads them too)
DICE_COST = 2.0


@dataclass(frozen=True)
class PointSampling:
    """How many voxels a layer's matching and each matched pair's losses look at.

    ``points`` K (0: every voxel, the full loss); ``oversample`` candidates per point of the importance
    draw (Mask2Former's 3); ``importance`` the share of the K points taken as the most uncertain of
    the candidates (Mask2Former's 0.75), the rest uniform."""

    points: int = 0
    oversample: float = 3.0
    importance: float = 0.75

    def __post_init__(self):
        if self.points < 0:
            raise ValueError(f"points must be ≥ 0 (0: every voxel), got {self.points}")
        if not self.oversample >= 1.0:
            raise ValueError(f"oversample must be ≥ 1, got {self.oversample}")
        if not 0.0 <= self.importance <= 1.0:
            raise ValueError(f"importance must be in [0, 1], got {self.importance}")

    @property
    def full(self) -> bool:
        return self.points == 0


def uniform_points(rng: np.random.Generator, valid_voxels: torch.Tensor, k: int) -> torch.Tensor:
    """(min(K, m),) voxel rows drawn uniformly without replacement among ``valid_voxels`` (m,) int64,
    in increasing order; every valid voxel when K ≥ m."""
    m = len(valid_voxels)
    if k >= m:
        return valid_voxels
    pick = np.sort(rng.choice(m, size=k, replace=False))
    return valid_voxels[torch.as_tensor(pick, device=valid_voxels.device)]


def importance_points(
    rng: np.random.Generator,
    logits: torch.Tensor,
    queries: torch.Tensor,
    valid_voxels: torch.Tensor,
    ps: PointSampling,
) -> torch.Tensor:
    """(N, K') voxel rows for each of N ``queries`` (N,) int64: of ``oversample`` × K candidates drawn
    uniformly (with replacement) among ``valid_voxels`` (m,), the round(``importance`` × K) where
    query n's logit is nearest 0 (uncertainty −|logit|, read without gradient), then K − that many
    drawn uniformly. K' = K; when K ≥ m, K' = m: every valid voxel once, in order, for every query."""
    return importance_points_of(rng, query_rows(logits.detach(), queries), valid_voxels, ps)


def query_rows(logits: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """(N, M) the logits (M, Q) of ``queries`` (N,) as contiguous rows: the samplers' gathers then
    read along one row each (measured: random reads across the (M, Q) array, by 2-D indexing or one
    flat gather, are several times slower on a CPU)."""
    return logits.t().index_select(0, queries).contiguous()


def importance_points_of(
    rng: np.random.Generator, rows: torch.Tensor, valid_voxels: torch.Tensor, ps: PointSampling
) -> torch.Tensor:
    """:func:`importance_points` on the queries' rows (N, M) (:func:`query_rows`, without gradient)."""
    m, n, k = len(valid_voxels), rows.shape[0], ps.points
    dev = valid_voxels.device
    if k >= m:
        return valid_voxels[None, :].expand(n, m)
    n_imp = int(round(ps.importance * k))
    n_cand = max(int(round(ps.oversample * k)), n_imp)
    parts = []
    if n_imp > 0:
        cand = valid_voxels.take(torch.as_tensor(rng.integers(0, m, size=(n, n_cand)), device=dev))
        uncertainty = -rows.gather(1, cand).abs()
        parts.append(cand.gather(1, uncertainty.topk(n_imp, dim=1, sorted=False).indices))
    if k - n_imp > 0:
        parts.append(valid_voxels.take(torch.as_tensor(rng.integers(0, m, size=(n, k - n_imp)), device=dev)))
    return torch.cat(parts, dim=1)


def sampled_cost(logits: torch.Tensor, masks: torch.Tensor, points: torch.Tensor, m: int) -> torch.Tensor:
    """(Q, I) 5·BCE + 2·Dice on the voxels ``points`` (K,): BCE the mean over them, Dice's sums scaled
    by m / K (``m`` the valid voxels); without gradient. Equals ``losses.pairwise_cost`` over the
    valid voxels when ``points`` are all of them."""
    with torch.no_grad():
        x = logits.detach().index_select(0, points)  # (K, Q)
        y = masks.index_select(1, points)  # (I, K)
        k = max(len(points), 1)
        scale = m / k
        bce = (F.softplus(-x).T @ y.T + F.softplus(x).T @ (1.0 - y).T) / k
        p = x.sigmoid()
        inter = p.T @ y.T
        dice = 1.0 - (2.0 * scale * inter + 1.0) / (scale * p.sum(0)[:, None] + scale * y.sum(1)[None, :] + 1.0)
        return BCE_COST * bce + DICE_COST * dice


def sampled_mask_losses(
    logits: torch.Tensor,
    masks: torch.Tensor,
    q_idx: torch.Tensor,
    k_idx: torch.Tensor,
    points: torch.Tensor,
    m: int,
    cls: bool,
    alpha: float,
    eps: float,
    query_logits: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(Dice, BCE) per matched pair j (query ``q_idx[j]``, instance ``k_idx[j]``), each (N,), on that
    pair's voxels ``points[j]`` (N, K): BCE = Σ w·bce / K, Dice = 1 − (2s·Σ w·p·y + 1) / (s·Σp + s·Σy + 1),
    s = m / K, w the CLS weights (max(ε, 1 − α(1 − sg(p))) on positives, 1 elsewhere; all 1 without
    CLS), as ``losses.matched_mask_losses``. ``query_logits``: :func:`query_rows` of ``q_idx``,
    with gradient, when the caller has them."""
    k = max(points.shape[1], 1)
    scale = m / k
    rows = query_rows(logits, q_idx) if query_logits is None else query_logits
    x = rows.gather(1, points)  # (N, K); the gradient goes back through the (N, M) rows
    y = masks.index_select(0, k_idx).gather(1, points)
    prob = x.sigmoid()
    if cls:
        w = torch.where(y > 0.5, torch.clamp(1.0 - alpha * (1.0 - prob.detach()), min=eps), torch.ones_like(y))
    else:
        w = torch.ones_like(y)
    bce = (w * F.binary_cross_entropy_with_logits(x, y, reduction="none")).sum(1) / k
    num = 2.0 * scale * (w * prob * y).sum(1) + 1.0
    den = scale * prob.sum(1) + scale * y.sum(1) + 1.0
    return 1.0 - num / den, bce
