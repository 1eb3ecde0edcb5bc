"""Mask losses of the online segmenter: Hungarian matching, Dice + BCE with SFT3D's dynamic weighting
(confidence weights, CLS; motion weights, MWDO) and UNIT's time-consistency term.

Shapes: a scan has M voxels; ``logits`` (M, Q) are the mask logits of Q queries; ``targets`` (K, M)
float {0, 1} are the K target instance masks (ground is one of them); ``valid`` (M,) bool marks
voxels that take part (voxels whose target is "ignored", −1, do not).

Formulas (../shared/DESIGN.md, "Training"):
- matching cost per (query, instance) = 5·BCE + 2·Dice, Dice = 1 − (2Σpy + 1)/(Σp + Σy + 1);
- CLS: on positive voxels w = max(ε, 1 − α(1 − sg(S))), S = the matched query's probability there,
  in the BCE and the Dice numerator;
- MWDO: A_o = ‖ΔC_o‖² (0 when o is in one scan only), A_norm = (A_o + β) / Σ(A + β);
- consistency: H_o = softmax over queries of the mean logit over o's voxels, KL(H_o^t ‖ H_o^{t+k})
  with stop-gradient on t;
- loss = (1/N) Σ_o A_norm · (dice + bce + cons), N = min(Q, K). Without MWDO every A_norm is 1.
- sft3d's option (``unmatched`` = w > 0, stage 2): + (w/N) Σ_{q unmatched} mean_v softplus(logit_qv),
  the queries no instance was matched to pushed toward the empty mask.
- sft3d's option (``sampling.points`` = K > 0): each layer's matching cost and mask losses on sampled
  voxels, as Mask2Former (:mod:`.loss_sampling`); 0, the default, every voxel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch.autograd.function import once_differentiable

from . import cpu_kernels
from .loss_sampling import (
    BCE_COST,
    DICE_COST,
    PointSampling,
    importance_points_of,
    query_rows,
    sampled_cost,
    sampled_mask_losses,
    uniform_points,
)


@dataclass(frozen=True)
class LossSwitches:
    """What the loss contains (the paper's ablations switch these)."""

    cls: bool = True  # confidence weights on positives (DWL, CLS)
    mwdo: bool = True  # motion weights per instance (DWL, MWDO)
    consistency: bool = True  # KL between the two scans' query distributions per instance
    alpha: float = 0.6
    eps: float = 0.1
    beta: float = 0.2  # m², added to every instance's squared displacement
    # weight of the "no object" term: each query matched to no instance has its mask pushed toward
    # empty, BCE(logit, 0) averaged over the valid voxels, counted as one instance (0: no loss on them)
    unmatched: float = 0.0
    # the matching and the mask losses of every layer on K sampled voxels (K = 0: every voxel)
    sampling: PointSampling = field(default_factory=PointSampling)


def pairwise_cost(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """(Q, K) matching cost 5·BCE + 2·Dice between every query mask and every target mask.

    ``logits`` (M, Q), ``targets`` (K, M) over the valid voxels only. BCE is the mean over voxels."""
    m = max(logits.shape[0], 1)
    pos = F.softplus(-logits)  # −log σ(x)
    neg = F.softplus(logits)  # −log(1 − σ(x))
    bce = (pos.T @ targets.T + neg.T @ (1.0 - targets).T) / m
    p = logits.sigmoid()
    inter = p.T @ targets.T
    dice = 1.0 - (2.0 * inter + 1.0) / (p.sum(0)[:, None] + targets.sum(1)[None, :] + 1.0)
    return BCE_COST * bce + DICE_COST * dice


class NonFiniteLoss(ArithmeticError):
    """A step produced NaN or infinity (in ``what``): the weights have diverged."""

    def __init__(self, what: str):
        super().__init__(what)
        self.what = what


def hungarian(cost: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Optimal one-to-one assignment: (query indices, instance indices), min(Q, K) pairs, sorted by instance."""
    c = cost.detach().cpu().double().numpy()
    if not np.isfinite(c).all():  # scipy would raise "matrix contains invalid numeric entries"
        raise NonFiniteLoss("the matching cost")
    q, k = linear_sum_assignment(c)
    order = np.argsort(k, kind="stable")
    return q[order], k[order]


def confidence_weights(prob: torch.Tensor, targets: torch.Tensor, sw: LossSwitches) -> torch.Tensor:
    """(K, M) per-voxel weights: 1 on negatives, max(ε, 1 − α(1 − sg(S))) on positives when CLS is on."""
    if not sw.cls:
        return torch.ones_like(targets)
    w_pos = torch.clamp(1.0 - sw.alpha * (1.0 - prob.detach()), min=sw.eps)
    return torch.where(targets > 0.5, w_pos, torch.ones_like(targets))


def matched_mask_losses(
    logits: torch.Tensor, targets: torch.Tensor, sw: LossSwitches
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per matched pair (K rows, in the matching's order): Dice and BCE, each (K,).

    ``logits`` (K, M) are the matched queries' logits, ``targets`` (K, M)."""
    prob = logits.sigmoid()
    w = confidence_weights(prob, targets, sw)
    m = max(logits.shape[1], 1)
    bce_el = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    bce = (w * bce_el).sum(1) / m
    num = 2.0 * (w * prob * targets).sum(1) + 1.0
    den = prob.sum(1) + targets.sum(1) + 1.0
    dice = 1.0 - num / den
    return dice, bce


def motion_weights(displacement_sq: torch.Tensor, sw: LossSwitches) -> torch.Tensor:
    """(K,) A_norm = (A + β) / Σ(A + β) from squared centroid displacements (m²); ones without MWDO."""
    if not sw.mwdo:
        return torch.ones_like(displacement_sq)
    a = displacement_sq + sw.beta
    return a / a.sum()


def query_distribution(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """(K, Q) log-softmax over queries of each instance's mean logit over its voxels.

    ``logits`` (M, Q), ``targets`` (K, M)."""
    size = targets.sum(1, keepdim=True).clamp(min=1.0)
    mean = (targets @ logits) / size
    return F.log_softmax(mean, dim=1)


def consistency_kl(
    logits_t: torch.Tensor, targets_t: torch.Tensor, logits_u: torch.Tensor, targets_u: torch.Tensor
) -> torch.Tensor:
    """(K,) KL(H^t ‖ H^u) per instance present in both scans, with stop-gradient on scan t.

    Rows of ``targets_t`` and ``targets_u`` are the same instances in the same order."""
    log_h_t = query_distribution(logits_t, targets_t).detach()
    log_h_u = query_distribution(logits_u, targets_u)
    return (log_h_t.exp() * (log_h_t - log_h_u)).sum(1)


@dataclass
class ScanTargets:
    """One scan's targets at voxel level.

    ``masks`` (K, M) float; ``ids`` (K,) int64 instance ids (shared between the scans of a pair);
    ``valid`` (M,) bool; ``centroids`` (K, 3) float metres in a frame common to the pair."""

    masks: torch.Tensor
    ids: torch.Tensor
    valid: torch.Tensor
    centroids: torch.Tensor


def displacements(a: ScanTargets, b: ScanTargets | None) -> torch.Tensor:
    """(K_a,) squared displacement of each of a's instances to the same id in b (0 if absent there).

    Ground (id 0) counts like any instance: its centroid moves with the sensor's field of view (4–8 m
    per second in the simulator), so MWDO gives it 20–45 % of A_norm. Treating ground as static was
    tried and dropped: with its weight at β/Σ the ground mask lost what kept it off the objects and
    took most of the points (docs/results/notes/train_tiny.md, "Stage 2 closer to inference")."""
    out = torch.zeros(len(a.ids), dtype=a.centroids.dtype, device=a.centroids.device)
    if b is None or len(b.ids) == 0 or len(a.ids) == 0:
        return out
    match = a.ids[:, None] == b.ids[None, :]
    has = match.any(1)
    j = match.float().argmax(1)
    d = ((a.centroids - b.centroids[j]) ** 2).sum(1)
    return torch.where(has, d, out)


@dataclass
class _ScanView:
    """What every decoder layer's loss of one scan shares (built once per scan).

    ``targets`` (K, M) the masks, zero on ignored voxels; ``valid`` (M,) float 1 on voxels that take
    part; ``m`` their number (≥ 1); ``sizes`` (K,) voxels per instance; ``pos_voxel`` / ``pos_instance``
    (P,) every valid voxel inside an instance and that instance (instance masks are disjoint)."""

    targets: torch.Tensor
    valid: torch.Tensor
    m: int
    sizes: torch.Tensor
    pos_voxel: torch.Tensor
    pos_instance: torch.Tensor

    def voxel_instance(self) -> torch.Tensor:
        """(M,) int64 the instance of each voxel (−1: none), what the C++ loss kernel reads."""
        out = torch.full((self.targets.shape[1],), -1, dtype=torch.long, device=self.targets.device)
        out[self.pos_voxel] = self.pos_instance
        return out


def _scan_view(tgt: ScanTargets) -> _ScanView | None:
    """The shared view of a scan's targets; None when masks overlap (then the reference path runs)."""
    valid = tgt.valid
    targets = tgt.masks * valid.to(tgt.masks.dtype)
    cover = targets.sum(0)
    if bool((cover > 1).any()):
        return None
    pos_voxel = torch.nonzero(cover > 0).squeeze(1)
    return _ScanView(
        targets=targets,
        valid=valid.to(tgt.masks.dtype),
        m=max(int(valid.sum()), 1),
        sizes=targets.sum(1),
        pos_voxel=pos_voxel,
        pos_instance=targets[:, pos_voxel].argmax(0),
    )


class _LayerTerms:
    """One layer's softplus and sigmoid of its (M, Q) logits, computed once and shared by the matching
    cost and the matched losses: the same values as :func:`pairwise_cost` and
    :func:`matched_mask_losses` on the valid voxels, without K × M intermediates.

    Why it holds: over valid voxels, BCE summed = Σ softplus(x) − Σ_{positives} x (targets are 0/1),
    and a pair's positives are its instance's voxels, at most M over all instances together."""

    def __init__(self, logits: torch.Tensor, view: _ScanView):
        self.logits = logits
        self.view = view
        lib = cpu_kernels.for_tensor(logits)
        if lib is not None:  # the same sums in one pass over the logits (sft3d/train/csrc), no (M, Q) temporaries
            self.sp_sum, self.prob_sum, seg_x, seg_p = _FusedLayerTerms.apply(
                logits, view.valid, view.voxel_instance(), view.targets.shape[0], lib
            )
            self.seg_logit, self.seg_prob = seg_x.T, seg_p.T  # (Q, K)
        else:
            sp = F.softplus(logits)  # −log(1 − σ(x))
            prob = logits.sigmoid()
            self.sp_sum = view.valid @ sp  # (Q,)
            self.prob_sum = view.valid @ prob  # (Q,)
            with torch.no_grad():
                self.seg_logit = logits.T @ view.targets.T  # (Q, K) Σ over each instance's voxels
                self.seg_prob = prob.T @ view.targets.T

    def cost(self) -> torch.Tensor:
        """(Q, K) 5·BCE + 2·Dice, as :func:`pairwise_cost` over the valid voxels."""
        v = self.view
        with torch.no_grad():
            bce = (self.sp_sum[:, None] - self.seg_logit) / v.m
            dice = 1.0 - (2.0 * self.seg_prob + 1.0) / (self.prob_sum[:, None] + v.sizes[None, :] + 1.0)
            return BCE_COST * bce + DICE_COST * dice

    def matched(self, q_idx: torch.Tensor, k_idx: torch.Tensor, sw: LossSwitches) -> tuple[torch.Tensor, torch.Tensor]:
        """(Dice, BCE) per matched pair (query ``q_idx[j]``, instance ``k_idx[j]``), as
        :func:`matched_mask_losses`, the CLS weights on the positives only."""
        v = self.view
        k = v.targets.shape[0]
        query_of = torch.full((k,), -1, dtype=torch.long, device=q_idx.device)
        query_of[k_idx] = q_idx
        q_pos = query_of[v.pos_instance]
        sel = q_pos >= 0
        vox, inst, q = v.pos_voxel[sel], v.pos_instance[sel], q_pos[sel]
        x = self.logits[vox, q]
        s, sp = x.sigmoid(), F.softplus(x)  # the positives' values only (P ≤ M), not (M, Q)
        if sw.cls:
            w = torch.clamp(1.0 - sw.alpha * (1.0 - s.detach()), min=sw.eps)
        else:
            w = torch.ones_like(s)
        zeros = x.new_zeros(k)
        # Σ_v w·bce = Σ_all softplus + Σ_pos ((w − 1)·softplus − w·x): negatives have w = 1, bce = softplus
        bce_pos = zeros.index_add(0, inst, (w - 1.0) * sp - w * x)[k_idx]
        bce = (self.sp_sum[q_idx] + bce_pos) / v.m
        inter = zeros.index_add(0, inst, w * s)[k_idx]
        dice = 1.0 - (2.0 * inter + 1.0) / (self.prob_sum[q_idx] + v.sizes[k_idx] + 1.0)
        return dice, bce


class _FusedLayerTerms(torch.autograd.Function):
    """(sp_sum, prob_sum, seg_logit, seg_prob) of one layer's (M, Q) logits through the C++ kernel:
    Σ_valid softplus, Σ_valid sigmoid (Q,) each, with gradient; Σ over each instance's voxels of the
    logits and of the sigmoid (K, Q) each, without (the matching cost reads them)."""

    @staticmethod
    def forward(ctx, logits, valid, instance, k, lib):
        logits = logits.contiguous()
        valid = valid.to(logits.dtype).contiguous()
        sp_sum, prob_sum, seg_x, seg_p = lib.layer_terms(logits, valid, instance.contiguous(), int(k))
        ctx.save_for_backward(logits, valid)
        ctx.lib = lib
        ctx.mark_non_differentiable(seg_x, seg_p)
        return sp_sum, prob_sum, seg_x, seg_p

    @staticmethod
    @once_differentiable
    def backward(ctx, g_sp, g_prob, _gx, _gp):
        logits, valid = ctx.saved_tensors
        zeros = logits.new_zeros(logits.shape[1])
        g_sp = zeros if g_sp is None else g_sp.contiguous()
        g_prob = zeros if g_prob is None else g_prob.contiguous()
        return ctx.lib.layer_terms_backward(logits, valid, g_sp, g_prob), None, None, None, None


def _full_precision(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32 where autocast made it half precision (the loss sums over every voxel)."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def scan_loss(
    layer_logits: list[torch.Tensor],
    tgt: ScanTargets,
    disp_sq: torch.Tensor,
    sw: LossSwitches,
    rng: np.random.Generator | None = None,
) -> tuple[torch.Tensor, dict[str, float], np.ndarray]:
    """Mask loss of one scan summed over decoder layers, each layer matched on its own (Hungarian).

    ``layer_logits``: (M, Q) per layer (the last is the final prediction). Returns the loss, its terms
    (floats, summed over layers), and the final layer's matched query of each instance (K,) (−1 if
    none). Computed through :class:`_LayerTerms` (the reference definitions, :func:`pairwise_cost` and
    :func:`matched_mask_losses`, where masks overlap); with ``sw.sampling.points`` > 0 on sampled
    voxels (:func:`sampled_scan_loss`), drawn from ``rng``."""
    k_inst = tgt.masks.shape[0]
    q_final = np.full(k_inst, -1, dtype=np.int64)
    zero = layer_logits[-1].sum() * 0.0
    if k_inst == 0:
        return zero, {"dice": 0.0, "bce": 0.0}, q_final
    if not sw.sampling.full and bool(tgt.valid.any()):
        if rng is None:
            raise ValueError("point-sampled mask losses (sampling.points > 0) need a generator (rng)")
        return sampled_scan_loss(layer_logits, tgt, disp_sq, sw, rng)
    view = _scan_view(tgt)
    valid = tgt.valid
    a_norm = motion_weights(disp_sq, sw)
    # the valid voxels' masks, once per scan: the reference path reads them
    masks_valid = tgt.masks[:, valid] if view is None else None
    total = zero
    dice_sum = bce_sum = 0.0
    # sums over every voxel: float32 even under bf16 autocast (CUDA)
    with torch.autocast(zero.device.type, enabled=False):
        for li, logits in enumerate(map(_full_precision, layer_logits)):
            terms = _LayerTerms(logits, view) if view is not None else None
            logits_valid = None if terms is not None else logits[valid]
            if terms is not None:
                cost = terms.cost()
            else:
                assert logits_valid is not None and masks_valid is not None
                cost = pairwise_cost(logits_valid.detach(), masks_valid)
            q_idx, k_idx = hungarian(cost)
            n = min(logits.shape[1], k_inst)
            qi = torch.as_tensor(q_idx, device=logits.device)
            ki = torch.as_tensor(k_idx, device=logits.device)
            if terms is not None:
                dice, bce = terms.matched(qi, ki, sw)
            else:
                assert logits_valid is not None and masks_valid is not None
                dice, bce = matched_mask_losses(logits_valid[:, qi].T, masks_valid[ki], sw)
            total = total + (a_norm[ki] * (dice + bce)).sum() / n
            total = total + unmatched_bce(logits, valid, q_idx, sw.unmatched) / n
            dice_sum += float(dice.detach().mean())
            bce_sum += float(bce.detach().mean())
            if li == len(layer_logits) - 1:
                q_final[k_idx] = q_idx
    return total, {"dice": dice_sum, "bce": bce_sum}, q_final


def sampled_scan_loss(
    layer_logits: list[torch.Tensor],
    tgt: ScanTargets,
    disp_sq: torch.Tensor,
    sw: LossSwitches,
    rng: np.random.Generator,
) -> tuple[torch.Tensor, dict[str, float], np.ndarray]:
    """:func:`scan_loss` with every layer's matching on ``sw.sampling.points`` = K voxels drawn
    uniformly and its matched pairs' Dice and BCE on K voxels each drawn by importance
    (:mod:`.loss_sampling`); the same as the full loss when K ≥ the valid voxels. Draws from ``rng``
    in a fixed order (per layer: the matching's points, then the pairs')."""
    ps = sw.sampling
    k_inst = tgt.masks.shape[0]
    q_final = np.full(k_inst, -1, dtype=np.int64)
    valid_voxels = torch.nonzero(tgt.valid).squeeze(1)
    m = len(valid_voxels)
    a_norm = motion_weights(disp_sq, sw)
    total = layer_logits[-1].sum() * 0.0
    dice_sum = bce_sum = 0.0
    with torch.autocast(total.device.type, enabled=False):
        for li, logits in enumerate(map(_full_precision, layer_logits)):
            q_idx, k_idx = hungarian(sampled_cost(logits, tgt.masks, uniform_points(rng, valid_voxels, ps.points), m))
            n = min(logits.shape[1], k_inst)
            qi = torch.as_tensor(q_idx, device=logits.device)
            ki = torch.as_tensor(k_idx, device=logits.device)
            rows = query_rows(logits, qi)  # (N, M), with gradient: both samplers read along rows
            points = importance_points_of(rng, rows.detach(), valid_voxels, ps)
            dice, bce = sampled_mask_losses(logits, tgt.masks, qi, ki, points, m, sw.cls, sw.alpha, sw.eps, rows)
            total = total + (a_norm[ki] * (dice + bce)).sum() / n
            total = total + unmatched_bce(logits, tgt.valid, q_idx, sw.unmatched) / n
            dice_sum += float(dice.detach().mean())
            bce_sum += float(bce.detach().mean())
            if li == len(layer_logits) - 1:
                q_final[k_idx] = q_idx
    return total, {"dice": dice_sum, "bce": bce_sum}, q_final


def unmatched_bce(logits: torch.Tensor, valid: torch.Tensor, matched: np.ndarray, weight: float) -> torch.Tensor:
    """``weight`` × Σ over the queries not in ``matched`` of BCE(logit, 0) = softplus(logit) averaged
    over the ``valid`` voxels of ``logits`` (M, Q): the mask loss of a query whose target is the empty
    mask. At weight 0, the default, a constant zero: no pass over the logits on the hot path."""
    zero = logits.new_zeros(())
    if weight <= 0:
        return zero
    free = np.setdiff1d(np.arange(logits.shape[1]), matched)
    if len(free) == 0 or not bool(valid.any()):
        return zero
    cols = torch.as_tensor(free, device=logits.device)
    return weight * F.softplus(logits[:, cols][valid]).mean(0).sum()


def pair_consistency(
    logits_t: torch.Tensor,
    tgt_t: ScanTargets,
    logits_u: torch.Tensor,
    tgt_u: ScanTargets,
    disp_sq_u: torch.Tensor,
    sw: LossSwitches,
) -> torch.Tensor:
    """(1/N) Σ_o A_norm,o · KL(H_o^t ‖ H_o^u) over the instances of scan u that are also in scan t.

    A_norm and N are scan u's (the scan whose mask losses the term joins)."""
    zero = logits_u.sum() * 0.0
    if not sw.consistency or len(tgt_t.ids) == 0 or len(tgt_u.ids) == 0:
        return zero
    match = tgt_u.ids[:, None] == tgt_t.ids[None, :]
    in_both = match.any(1)
    if not bool(in_both.any()):
        return zero
    iu = torch.nonzero(in_both).squeeze(1)
    it = match[iu].float().argmax(1)
    vt, vu = tgt_t.valid, tgt_u.valid
    kl = consistency_kl(logits_t[vt], tgt_t.masks[it][:, vt], logits_u[vu], tgt_u.masks[iu][:, vu])
    a_norm = motion_weights(disp_sq_u, sw)[iu]
    n = min(logits_u.shape[1], len(tgt_u.ids))
    return (a_norm * kl).sum() / n
