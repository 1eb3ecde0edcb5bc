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
from torch import nn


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


class PositionMLP(nn.Module):
    """(M, 3) metres → (M, D) position embedding."""

    def __init__(self, d: int, scale: float):
        super().__init__()
        self.scale = scale
        self.net = nn.Sequential(nn.Linear(3, d), nn.ReLU(), nn.Linear(d, d))

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        return self.net(xyz / self.scale)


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


def pooled_blocked(logits: torch.Tensor, parent: torch.Tensor, n_coarse: int) -> torch.Tensor:
    """(Q, M_s) attention mask at a coarser stride: a coarse voxel is hidden from a query when the mean
    predicted probability of its stride-1 voxels is below 0.5; a query that would see nothing sees all.

    ``logits`` (M_1, Q); ``parent`` (M_1,) index of each stride-1 voxel's coarse voxel."""
    prob = logits.detach().sigmoid()
    sums = torch.zeros(n_coarse, prob.shape[1], dtype=prob.dtype, device=prob.device)
    sums.index_add_(0, parent, prob)
    counts = torch.bincount(parent, minlength=n_coarse).clamp(min=1).to(prob.dtype)
    blocked = (sums / counts[:, None] < 0.5).T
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
        self.pos = PositionMLP(d, cfg.pos_scale)
        self.mask_proj = nn.Linear(mask_channels, d)
        self.mask_pos = PositionMLP(d, cfg.pos_scale) if cfg.mask_pos else None
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in cfg.layer_strides)
        self.out_norm = nn.LayerNorm(d)
        self.mask_embed = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d))
        # mask-logit bias at the prior of a voxel belonging to one of Q masks (as a focal-loss prior):
        # starting at 0, the BCE of the many negatives first drives every logit far below 0, where the
        # sigmoid saturates and the Dice of small masks has no gradient left (measured: a collapse)
        self.mask_bias = nn.Parameter(torch.tensor(-math.log(cfg.n_queries - 1.0)))

    def initial_queries(self) -> torch.Tensor:
        """(Q, D) the learned queries a sequence starts from."""
        return self.query_feat

    def predict(self, q: torch.Tensor, mask_feats: torch.Tensor) -> torch.Tensor:
        """(M_1, Q) mask logits."""
        return mask_feats @ self.mask_embed(self.out_norm(q)).T + self.mask_bias

    def forward(
        self,
        mask_feats: torch.Tensor,
        mask_xyz: torch.Tensor,
        level_feats: dict[int, torch.Tensor],
        level_xyz: dict[int, torch.Tensor],
        parent: dict[int, torch.Tensor],
        queries: torch.Tensor | None = None,
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """One scan.

        ``mask_feats`` (M_1, C_1) stride-1 features and ``mask_xyz`` (M_1, 3) their positions (metres);
        ``level_feats[s]`` (M_s, C_s) and ``level_xyz[s]``
        (M_s, 3) metres (voxel centres, sensor frame) at each attended stride; ``parent[s]`` (M_1,);
        ``queries`` (Q, D) or None for the learned ones. Returns the mask logits before the first layer
        and after every layer (each (M_1, Q); the last is the prediction) and the output queries (Q, D)."""
        q = self.initial_queries() if queries is None else queries
        mf = self.mask_proj(mask_feats)
        if self.cfg.mask_pos:
            mf = mf + self.mask_pos(mask_xyz)
        keys = {s: self.level_proj[str(s)](level_feats[s]) for s in self.level_proj_strides()}
        k_pos = {s: self.pos(level_xyz[s]) for s in keys}
        outputs = [self.predict(q, mf)]
        for layer, s in zip(self.layers, self.cfg.layer_strides):
            blocked = pooled_blocked(outputs[-1], parent[s], keys[s].shape[0])
            blocked = torch.repeat_interleave(blocked[None], self.cfg.n_heads, dim=0)
            q = layer(q, self.query_pos, keys[s], k_pos[s], blocked)
            outputs.append(self.predict(q, mf))
        return outputs, q

    def level_proj_strides(self) -> list[int]:
        return sorted(int(s) for s in self.level_proj.keys())
