"""Class-agnostic Mask3D-style query decoder (masked cross-attention → self-attention → FFN).

One scan at a time: voxel features at a few backbone strides (keys of the cross-attention) and the
stride-1 features (mask logits = mask features · query embeddings). Queries are (Q, D): learned for
the first scan of a sequence, the previous scan's output queries afterwards (the auto-regressive
online model). No class head: every query is a mask; ground is one of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

from . import cpu_kernels


@dataclass(frozen=True)
class DecoderConfig:
    n_queries: int = 100
    d_model: int = 64
    n_heads: int = 4
    ffn: int = 128
    # the stride each decoder layer attends to, in order (cycled as Mask3D cycles resolutions)
    layer_strides: tuple[int, ...] = (8, 4, 8)
    pos_scale: float = 50.0  # metres: voxel positions are divided by this before the position MLP
    # add a position embedding to the mask features: sparse convolutions are translation-invariant, so
    # without it two alike objects get alike features and one query cannot tell them apart
    mask_pos: bool = True
    # "mlp": a 2-layer MLP on xyz / pos_scale; "fourier": sin/cos of random projections whose
    # wavelengths spread log-uniformly over fourier_wavelengths (metres), then a linear layer
    pos_encoding: str = "mlp"
    fourier_wavelengths: tuple[float, float] = (1.0, 100.0)
    # "learned": Q learned content + position queries (UNIT); "fps": Mask3D's non-parametric queries,
    # at Q voxels of the coarsest attended stride picked by farthest-point sampling, content = their
    # projected features, position = their position embedding
    query_init: str = "learned"
    # mask logits minus w_q · ‖x − c_q‖ (w_q ≥ 0 predicted by the query, metres⁻¹), c_q the query's
    # centre: the softmax-weighted centroid of its previous mask (the FPS voxel at the start), as
    # relative coordinates in CondInst's mask heads. A translation-invariant backbone then needs no
    # instance-specific features to keep a query off alike objects elsewhere in the scan
    locality: bool = False
    # with fps: the first slots are learned queries without a centre (no locality term), for the
    # scan-wide masks (ground) that no one voxel stands for
    global_queries: int = 1
    # with locality: a carried query's content gets, added through a linear map (identity at the start),
    # the key of the voxel (coarsest attended stride) nearest its carried centre in the new scan, so a
    # query sees its object's features at once instead of content that drifted over many hand-overs
    carry_refresh: bool = False


class PositionMLP(nn.Module):
    """(M, 3) metres → (M, D) position embedding."""

    def __init__(self, d: int, scale: float):
        super().__init__()
        self.scale = scale
        self.net = nn.Sequential(nn.Linear(3, d), nn.ReLU(), nn.Linear(d, d))

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        return self.net(xyz / self.scale)


class FourierPosition(nn.Module):
    """(M, 3) metres → (M, D): sin and cos of D/2 fixed random projections, then a linear layer.

    Projection directions are Gaussian, wavelengths log-uniform in ``wavelengths`` (metres), drawn from
    a fixed generator so that a model file's buffers equal a fresh model's."""

    freq: torch.Tensor  # (3, D/2) radians per metre

    def __init__(self, d: int, wavelengths: tuple[float, float]):
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        n = d // 2
        direction = torch.randn(3, n, generator=gen)
        direction = direction / direction.norm(dim=0, keepdim=True)
        lo, hi = math.log(wavelengths[0]), math.log(wavelengths[1])
        wavelength = torch.exp(lo + (hi - lo) * torch.rand(n, generator=gen))
        self.register_buffer("freq", 2.0 * math.pi * direction / wavelength)
        self.out = nn.Linear(2 * n, d)

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        phase = xyz @ self.freq.to(xyz.dtype)
        return self.out(torch.cat([phase.sin(), phase.cos()], dim=1))


def position_encoder(cfg: DecoderConfig) -> nn.Module:
    if cfg.pos_encoding == "fourier":
        return FourierPosition(cfg.d_model, cfg.fourier_wavelengths)
    if cfg.pos_encoding == "mlp":
        return PositionMLP(cfg.d_model, cfg.pos_scale)
    raise ValueError(f"pos_encoding must be 'mlp' or 'fourier', got {cfg.pos_encoding!r}")


def farthest_points(xyz: torch.Tensor, n: int, avoid: torch.Tensor | None = None) -> torch.Tensor:
    """(n,) int64 rows of ``xyz`` (M, 3) by farthest-point sampling, from row 0, or, given points to
    keep away from (``avoid`` (K, 3)), from the row farthest from them; repeats when M < n."""
    m = xyz.shape[0]
    if m <= n:
        return torch.arange(n, device=xyz.device) % max(m, 1)
    picked = torch.empty(n, dtype=torch.long, device=xyz.device)
    dist = torch.full((m,), float("inf"), dtype=xyz.dtype, device=xyz.device)
    last = 0
    if avoid is not None and len(avoid):
        dist = (torch.cdist(xyz, avoid.to(xyz.dtype)) ** 2).min(1).values
        last = int(dist.argmax())
    for i in range(n):
        picked[i] = last
        dist = torch.minimum(dist, ((xyz - xyz[last]) ** 2).sum(1))
        last = int(dist.argmax())
    return picked


class DecoderLayer(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        d = cfg.d_model
        self.cross = nn.MultiheadAttention(d, cfg.n_heads, batch_first=True)
        self.self_attn = nn.MultiheadAttention(d, cfg.n_heads, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn), nn.ReLU(), nn.Linear(cfg.ffn, d))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(
        self, q: torch.Tensor, q_pos: torch.Tensor, keys: torch.Tensor, k_pos: torch.Tensor, blocked: torch.Tensor
    ) -> torch.Tensor:
        """``q`` (Q, D); ``keys`` (M, D); ``blocked`` (Q, M) bool, True where a query may not look."""
        q2, _ = self.cross((q + q_pos)[None], (keys + k_pos)[None], keys[None], attn_mask=blocked, need_weights=False)
        q = self.norm1(q + q2[0])
        qq = (q + q_pos)[None]
        q2, _ = self.self_attn(qq, qq, q[None], need_weights=False)
        q = self.norm2(q + q2[0])
        return self.norm3(q + self.ffn(q))


class _Locality(torch.autograd.Function):
    """``logits − w · ‖xyz − centres‖`` through the C++ kernel, in place on ``logits`` (M, Q); the
    positions carry no gradient, ``w`` (Q,) does."""

    @staticmethod
    def forward(ctx, logits, xyz, centres, w, lib):
        dtype = logits.dtype
        xyz, centres = xyz.to(dtype).contiguous(), centres.to(dtype).contiguous()
        lib.locality_apply_(logits, xyz, centres, w.to(dtype).contiguous())
        ctx.mark_dirty(logits)
        ctx.save_for_backward(xyz, centres)
        ctx.lib, ctx.w_dtype = lib, w.dtype
        return logits

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        xyz, centres = ctx.saved_tensors
        g_w = ctx.lib.locality_wgrad(g.contiguous(), xyz, centres).to(ctx.w_dtype) if ctx.needs_input_grad[3] else None
        return g, None, None, g_w, None


def pooled_blocked(logits: torch.Tensor, parent: torch.Tensor, n_coarse: int) -> torch.Tensor:
    """(Q, M_s) attention mask at a coarser stride: a coarse voxel is hidden from a query when the mean
    predicted probability of its stride-1 voxels is below 0.5; a query that would see nothing sees all.

    ``logits`` (M_1, Q); ``parent`` (M_1,) index of each stride-1 voxel's coarse voxel."""
    lib = cpu_kernels.for_tensor(logits)
    if lib is not None:  # one pass, no (M_1, Q) probabilities
        mean = lib.pooled_probability(logits.detach().contiguous(), parent.contiguous(), n_coarse)
    else:
        prob = logits.detach().sigmoid()
        sums = torch.zeros(n_coarse, prob.shape[1], dtype=prob.dtype, device=prob.device)
        sums.index_add_(0, parent, prob)
        counts = torch.bincount(parent, minlength=n_coarse).clamp(min=1).to(prob.dtype)
        mean = sums / counts[:, None]
    blocked = (mean < 0.5).T
    blocked[blocked.all(1)] = False
    return blocked


class MaskDecoder(nn.Module):
    def __init__(self, cfg: DecoderConfig, level_channels: dict[int, int], mask_channels: int):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.query_feat = nn.Parameter(torch.randn(cfg.n_queries, d))
        self.query_pos = nn.Parameter(torch.randn(cfg.n_queries, d))
        self.level_proj = nn.ModuleDict(
            {str(s): nn.Linear(level_channels[s], d) for s in sorted(set(cfg.layer_strides))}
        )
        if cfg.query_init not in ("learned", "fps"):
            raise ValueError(f"query_init must be 'learned' or 'fps', got {cfg.query_init!r}")
        self.pos = position_encoder(cfg)
        self.mask_proj = nn.Linear(mask_channels, d)
        self.mask_pos = position_encoder(cfg) if cfg.mask_pos else None
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in cfg.layer_strides)
        self.out_norm = nn.LayerNorm(d)
        self.mask_embed = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d))
        # mask-logit bias at the prior of a voxel belonging to one of Q masks (as a focal-loss prior):
        # starting at 0, the BCE of the many negatives first drives every logit far below 0, where the
        # sigmoid saturates and the Dice of small masks has no gradient left (measured: a collapse)
        self.mask_bias = nn.Parameter(torch.tensor(-math.log(cfg.n_queries - 1.0)))
        if cfg.carry_refresh:
            self.refresh = nn.Linear(d, d)
            with torch.no_grad():
                self.refresh.weight.copy_(torch.eye(d))
                self.refresh.bias.zero_()
        if cfg.locality:
            self.locality = nn.Linear(d, 1)
            nn.init.zeros_(self.locality.weight)
            nn.init.constant_(self.locality.bias, math.log(math.expm1(0.3)))  # w = 0.3 m⁻¹ at the start

    def initial_queries(self, keys=None, k_pos=None, centres=None) -> torch.Tensor:
        """(Q, 2D + 3) the queries a sequence starts from: content ‖ position embedding ‖ centre (metres).

        Learned (centres NaN: unknown until a mask exists), or (``fps``) the keys (Q, D), their position
        embeddings (Q, D) and positions (Q, 3) at farthest-point-sampled voxels."""
        nan = torch.full((self.cfg.n_queries, 3), float("nan"), device=self.query_feat.device)
        learned = torch.cat([self.query_feat, self.query_pos, nan], dim=1)
        if self.cfg.query_init == "learned" or keys is None:
            return learned
        g = self.n_global
        return torch.cat([learned[:g], torch.cat([keys, k_pos, centres], dim=1)[: self.cfg.n_queries - g]])

    @property
    def n_global(self) -> int:
        """Slots that never get a centre (learned, scan-wide)."""
        return min(self.cfg.global_queries, self.cfg.n_queries) if self.cfg.query_init == "fps" else 0

    def predict(
        self, q: torch.Tensor, mask_feats: torch.Tensor, xyz: torch.Tensor, centres: torch.Tensor
    ) -> torch.Tensor:
        """(M_1, Q) mask logits; ``xyz`` (M_1, 3) and ``centres`` (Q, 3) metres (NaN rows: no centre yet)."""
        qn = self.out_norm(q)
        # fused (bias in the matmul, the locality term in one multiply-add): each (M_1, Q) pass counts
        logits = torch.addmm(self.mask_bias.to(mask_feats.dtype), mask_feats, self.mask_embed(qn).T)
        if self.cfg.locality:
            known = ~torch.isnan(centres[:, 0])
            if bool(known.any()):
                w = F.softplus(self.locality(qn)[:, 0]) * known.to(qn.dtype)
                at = torch.where(known[:, None], centres, torch.zeros_like(centres)).detach()
                lib = cpu_kernels.for_tensor(logits)
                if lib is not None and not xyz.requires_grad:  # one pass, in place, no (M_1, Q) distances
                    logits = _Locality.apply(logits, xyz.detach(), at, w, lib)
                else:
                    dist = torch.cdist(xyz, at, compute_mode="donot_use_mm_for_euclid_dist")
                    logits = torch.addcmul(logits, dist, w.to(dist.dtype), value=-1.0)
        return logits

    def mask_centres(self, logits: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        """(Q, 3) each query's centre: the centroid of ``xyz`` (M, 3) weighted by a softmax over voxels of
        its logits (M, Q), without gradient (a reference point, as the anchors of DAB-DETR); NaN for
        the global slots."""
        lib = cpu_kernels.for_tensor(logits)
        if lib is not None:  # one pass over the logits, no (M, Q) weights
            centres = lib.softmax_centres(logits.detach().float().contiguous(), xyz.detach().float().contiguous())
        else:
            w = torch.softmax(logits.detach().float(), dim=0)
            centres = w.T @ xyz.detach().float()
        centres = centres.to(xyz.dtype)
        centres[: self.n_global] = float("nan")
        return centres

    def forward(
        self,
        mask_feats: torch.Tensor,
        mask_xyz: torch.Tensor,
        level_feats: dict[int, torch.Tensor],
        level_xyz: dict[int, torch.Tensor],
        parent: dict[int, torch.Tensor],
        queries: torch.Tensor | None = None,
    ) -> tuple[list[torch.Tensor], torch.Tensor, list[torch.Tensor]]:
        """One scan.

        ``mask_feats`` (M_1, C_1) stride-1 features and ``mask_xyz`` (M_1, 3) their positions (metres);
        ``level_feats[s]`` (M_s, C_s) and ``level_xyz[s]``
        (M_s, 3) metres (voxel centres, sensor frame) at each attended stride; ``parent[s]`` (M_1,);
        ``queries`` (Q, 2D + 3) content ‖ position embedding ‖ centre, or None for the initial ones.
        Returns the mask logits before the first layer and after every layer (each (M_1, Q); the last is
        the prediction), the output queries (Q, 2D + 3): the centre is the final mask's, and, with
        ``locality``, the position embedding is the centre's; and the centres (Q, 3) each of those
        logits was computed from (NaN: none; no gradient)."""
        mf = self.mask_proj(mask_feats)
        if self.cfg.mask_pos:
            mf = mf + self.mask_pos(mask_xyz)
        keys = {s: self.level_proj[str(s)](level_feats[s]) for s in self.level_proj_strides()}
        k_pos = {s: self.pos(level_xyz[s]) for s in keys}
        if queries is None and self.cfg.query_init == "fps":
            s0 = max(keys)
            idx = farthest_points(level_xyz[s0].detach(), self.cfg.n_queries - self.n_global)
            queries = self.initial_queries(keys[s0][idx], k_pos[s0][idx], level_xyz[s0][idx].detach())
        elif queries is None:
            queries = self.initial_queries()
        elif self.cfg.carry_refresh:
            queries = self.refreshed(queries, keys, level_xyz)
        d = self.cfg.d_model
        q, q_pos, centres = queries[:, :d], queries[:, d : 2 * d], queries[:, 2 * d :]
        outputs = [self.predict(q, mf, mask_xyz, centres)]
        used = [centres.detach()]
        for layer, s in zip(self.layers, self.cfg.layer_strides):
            centres = self.mask_centres(outputs[-1], mask_xyz)
            used.append(centres)
            q_pos = self.centre_positions(centres, q_pos)
            blocked = pooled_blocked(outputs[-1], parent[s], keys[s].shape[0])
            blocked = torch.repeat_interleave(blocked[None], self.cfg.n_heads, dim=0)
            q = layer(q, q_pos, keys[s], k_pos[s], blocked)
            outputs.append(self.predict(q, mf, mask_xyz, centres))
        centres = self.mask_centres(outputs[-1], mask_xyz)
        q_pos = self.centre_positions(centres, q_pos)
        return outputs, torch.cat([q, q_pos, centres], dim=1), used

    def refreshed(
        self, queries: torch.Tensor, keys: dict[int, torch.Tensor], level_xyz: dict[int, torch.Tensor]
    ) -> torch.Tensor:
        """Carried ``queries`` (Q, 2D + 3) with, for each query with a centre, the refresh map of the
        key nearest its centre among this scan's coarsest attended voxels added to its content."""
        d = self.cfg.d_model
        s0 = max(keys)
        centres = queries[:, 2 * d :]
        known = ~torch.isnan(centres[:, 0])
        if not bool(known.any()) or keys[s0].shape[0] == 0:
            return queries
        nearest = torch.cdist(centres[known].to(level_xyz[s0].dtype), level_xyz[s0].detach()).argmin(1)
        content = queries[:, :d].clone()
        content[known] = content[known] + self.refresh(keys[s0][nearest])
        return torch.cat([content, queries[:, d:]], dim=1)

    def reseed(
        self,
        queries: torch.Tensor,
        slots: torch.Tensor,
        level_feats: dict[int, torch.Tensor],
        level_xyz: dict[int, torch.Tensor],
    ) -> torch.Tensor:
        """``queries`` (Q, 2D + 3) with the rows ``slots`` (S,) replaced by fresh FPS seeds of this scan:
        voxels of the coarsest attended stride farthest from the other queries' centres (a query
        whose object left the scan starts over on what entered it; the caller gives it a new id)."""
        if len(slots) == 0:
            return queries
        s0 = max(self.level_proj_strides())
        xyz = level_xyz[s0].detach()
        d = self.cfg.d_model
        keep = torch.ones(queries.shape[0], dtype=torch.bool, device=queries.device)
        keep[slots] = False
        centres = queries[keep, 2 * d :]
        centres = centres[~torch.isnan(centres[:, 0])]
        idx = farthest_points(xyz, len(slots), centres)
        keys = self.level_proj[str(s0)](level_feats[s0][idx])
        seeds = torch.cat([keys, self.pos(xyz[idx]), xyz[idx]], dim=1).to(queries.dtype)
        out = queries.clone()
        out[slots] = seeds
        return out

    def carry(self, queries: torch.Tensor, sensor_to_sensor: torch.Tensor) -> torch.Tensor:
        """Output queries of one scan as the next scan's input: centres moved into the next scan's
        sensor frame by ``sensor_to_sensor`` (4, 4) (this scan's frame → the next one's), and, with
        ``locality``, the position embedding recomputed from them."""
        d = self.cfg.d_model
        q, q_pos, centres = queries[:, :d], queries[:, d : 2 * d], queries[:, 2 * d :]
        t = sensor_to_sensor.to(centres.dtype)
        centres = centres @ t[:3, :3].T + t[:3, 3]
        return torch.cat([q, self.centre_positions(centres, q_pos), centres], dim=1)

    def centre_positions(self, centres: torch.Tensor, q_pos: torch.Tensor) -> torch.Tensor:
        """(Q, D) with ``locality``, the position embedding of each centre (Q, 3); ``q_pos`` where a
        centre is NaN (global slots) or without ``locality``."""
        if not self.cfg.locality:
            return q_pos
        known = ~torch.isnan(centres[:, :1])
        return torch.where(known, self.pos(torch.nan_to_num(centres)), q_pos)

    def level_proj_strides(self) -> list[int]:
        return sorted(int(s) for s in self.level_proj.keys())
