"""Sparse voxel convolutions in pure PyTorch: voxelisation, multi-level geometry, kernel maps and convs.

Conventions
-----------
* Coordinates are ``(M, 4)`` int64 rows ``[batch, x, y, z]`` of voxel indices at one level (units:
  voxels of that level's size), all non-negative, rows unique. They pack into one int64 key
  (:func:`pack_keys`): ``batch`` takes the top :data:`BATCH_BITS` bits, each spatial axis
  :data:`SPATIAL_BITS` bits, so keys sort by batch, then x, y, z.
* Level ``l`` has stride ``2**l`` (units: stride-1 voxels); its coordinates are
  ``floor(coords_{l-1}[:, 1:] / 2)`` (the batch column unchanged), unique and sorted by key.
  Level 0 keeps the caller's row order (features are aligned with it).
* A kernel map (:class:`KernelMap`) lists, for each kernel offset ``k``, the pairs
  ``(in_idx, out_idx)`` of rows of the input and output levels that it connects. A sparse conv is
  ``out[o] = sum_k sum_{(i, o) in map_k} feats[i] @ weight[k]``, ``weight`` of shape ``(K, C_in, C_out)``.

  - submanifold 3x3x3 (input = output level): offset ``k = (dx+1)*9 + (dy+1)*3 + (dz+1)`` for
    ``d in {-1, 0, 1}^3`` pairs ``out`` with ``in = out + d``; this is exactly dense
    ``conv3d(padding=1)`` with ``weight[k] = w_dense[:, :, dx+1, dy+1, dz+1].T``. The centre ``k = 13`` is
    the identity; ``k`` and ``26 - k`` are mirrors, so 13 offsets are searched and the rest mirrored.
  - down (kernel 2, stride 2, level l -> l+1): each fine voxel ``f`` feeds its parent ``c`` at offset
    ``k = ox*4 + oy*2 + oz`` with ``o = f - 2c in {0, 1}^3``: dense ``conv3d(kernel 2, stride 2)``.
  - up (transposed, level l+1 -> l): the same pairs reversed: dense ``conv_transpose3d(kernel 2,
    stride 2)`` evaluated at the active fine voxels only.

The reference conv is one custom autograd function (gather rows per offset with ``index_select``,
``mm``, scatter with ``index_add_``) that saves only the features, the weight and the map; every conv
goes through :func:`sparse_conv`, which runs the optional C++ kernel instead on CPU where it is built
(:mod:`sft3d.train.cpu_kernels`: the same sums over the map's (rows, K) tables, fused).
Everything runs on the device of its inputs (indices are created there, no NumPy).
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from . import cpu_kernels

__all__ = [
    "SPATIAL_BITS",
    "BATCH_BITS",
    "MAX_COORD",
    "MAX_BATCH",
    "SUBM_OFFSETS",
    "STRIDE_OFFSETS",
    "pack_keys",
    "unpack_keys",
    "voxelize",
    "voxel_mean",
    "KernelMap",
    "Geometry",
    "sparse_conv",
    "SubMConv3d",
    "DownConv",
    "UpConv",
]

SPATIAL_BITS = 18  # bits per spatial axis: coordinates 0 .. 262,143 voxels
BATCH_BITS = 63 - 3 * SPATIAL_BITS  # 9 bits: batch items 0 .. 511 (the sign bit stays clear)
MAX_COORD = (1 << SPATIAL_BITS) - 1
MAX_BATCH = (1 << BATCH_BITS) - 1

SUBM_OFFSETS: tuple[tuple[int, ...], ...] = tuple(itertools.product((-1, 0, 1), repeat=3))
"""The 27 offsets (dx, dy, dz) of the submanifold 3x3x3 kernel, in weight order (centre = 13)."""
STRIDE_OFFSETS: tuple[tuple[int, ...], ...] = tuple(itertools.product((0, 1), repeat=3))
"""The 8 offsets (ox, oy, oz) of the kernel-2 stride-2 down/up convs, in weight order."""
SUBM_CENTRE = 13


# ----------------------------------------------------------------------------------------------- keys
def _pack(batch: Tensor, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
    """Unchecked packing of int64 columns into keys."""
    b = SPATIAL_BITS
    return (batch << (3 * b)) | (x << (2 * b)) | (y << b) | z


def _check_coords(coords: Tensor) -> None:
    if not isinstance(coords, Tensor) or coords.dtype != torch.int64 or coords.ndim != 2 or coords.shape[1] != 4:
        raise ValueError(
            f"coordinates must be an (N, 4) int64 tensor [batch, x, y, z], got "
            f"{getattr(coords, 'dtype', type(coords))} {tuple(getattr(coords, 'shape', ()))}"
        )
    if coords.shape[0] == 0:
        return
    lo = coords.amin(0).tolist()
    hi = coords.amax(0).tolist()
    if min(lo) < 0:
        raise ValueError(f"coordinates must be non-negative (shift them first), min per column {lo}")
    if hi[0] > MAX_BATCH:
        raise ValueError(f"batch index {hi[0]} exceeds {MAX_BATCH} ({BATCH_BITS} bits)")
    if max(hi[1:]) > MAX_COORD:
        raise ValueError(f"spatial coordinate {max(hi[1:])} exceeds {MAX_COORD} ({SPATIAL_BITS} bits per axis)")


def pack_keys(coords: Tensor) -> Tensor:
    """(N,) int64 keys of (N, 4) int64 coordinates ``[batch, x, y, z]``; the order of keys is the
    lexicographic order of rows. Raises ValueError for negative or out-of-range values."""
    _check_coords(coords)
    return _pack(coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3])


def unpack_keys(keys: Tensor) -> Tensor:
    """(N, 4) int64 coordinates ``[batch, x, y, z]`` of (N,) int64 keys (inverse of :func:`pack_keys`)."""
    b = SPATIAL_BITS
    return torch.stack([keys >> (3 * b), (keys >> (2 * b)) & MAX_COORD, (keys >> b) & MAX_COORD, keys & MAX_COORD], 1)


# ------------------------------------------------------------------------------------ voxelisation
def voxelize(xyz: Tensor, batch: Tensor, voxel: float) -> tuple[Tensor, Tensor]:
    """Voxel coordinates of points.

    Args:
        xyz: (N, 3) float positions, metres.
        batch: (N,) int64 batch item of each point (non-negative).
        voxel: voxel edge, metres (> 0).

    Returns:
        coords: (M, 4) int64 ``[batch, x, y, z]`` of the occupied voxels, ``floor(xyz / voxel)`` shifted
            per batch item so that each item's minimum is 0 on every axis; rows unique and sorted by
            key (batch, then x, y, z), so the order is deterministic.
        point_to_voxel: (N,) int64 row of ``coords`` holding each point.
    """
    if not (isinstance(voxel, (int, float)) and math.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel must be a positive finite size in metres, got {voxel!r}")
    if xyz.ndim != 2 or xyz.shape[1] != 3 or not xyz.is_floating_point():
        raise ValueError(f"xyz must be an (N, 3) float tensor, got {xyz.dtype} {tuple(xyz.shape)}")
    if batch.dtype != torch.int64 or batch.shape != (xyz.shape[0],):
        raise ValueError(f"batch must be an (N,) int64 tensor, got {batch.dtype} {tuple(batch.shape)}")
    dev = xyz.device
    n = xyz.shape[0]
    if n == 0:
        return torch.empty((0, 4), dtype=torch.int64, device=dev), torch.empty(0, dtype=torch.int64, device=dev)
    if not bool(torch.isfinite(xyz).all()):
        raise ValueError("xyz has non-finite values")
    if int(batch.min()) < 0:
        raise ValueError("batch indices must be non-negative")
    v = torch.floor(xyz / voxel).to(torch.int64)
    n_items = int(batch.max()) + 1
    lo = torch.full((n_items, 3), torch.iinfo(torch.int64).max, dtype=torch.int64, device=dev)
    lo.scatter_reduce_(0, batch[:, None].expand(n, 3), v, reduce="amin", include_self=True)
    coords = torch.cat([batch[:, None], v - lo[batch]], 1)
    keys, point_to_voxel = torch.unique(pack_keys(coords), sorted=True, return_inverse=True)
    return unpack_keys(keys), point_to_voxel


def voxel_mean(values: Tensor, point_to_voxel: Tensor, num_voxels: int) -> Tensor:
    """(M, C) mean of (N, C) per-point ``values`` over the points of each voxel (``point_to_voxel``:
    (N,) int64 rows in ``0 .. num_voxels - 1``); voxels without points get 0. Differentiable in
    ``values``."""
    if values.ndim != 2 or point_to_voxel.shape != (values.shape[0],):
        raise ValueError(
            f"values must be (N, C) and point_to_voxel (N,), got {tuple(values.shape)} "
            f"and {tuple(point_to_voxel.shape)}"
        )
    sums = values.new_zeros((num_voxels, values.shape[1])).index_add_(0, point_to_voxel, values.contiguous())
    counts = torch.bincount(point_to_voxel, minlength=num_voxels).to(values.dtype).clamp_min_(1)
    return sums / counts[:, None]


# -------------------------------------------------------------------------------------- kernel maps
class KernelMap:
    """The pairs of a sparse conv, one entry per kernel offset ``k`` (see the module docstring).

    Built from the pairs (``KernelMap(in_idx, out_idx, ...)``) or from a gather table
    (:meth:`from_gather`); the other form is derived on first use, so the pure-PyTorch conv (pairs)
    and the C++ kernel (tables) each pay only for what they read.

    Attributes:
        in_idx: K tensors (P_k,) int64, rows of the input level.
        out_idx: K tensors (P_k,) int64, rows of the output level, aligned with ``in_idx``.
        num_in: rows of the input level (M_in).
        num_out: rows of the output level (M_out).
        identity: the offset whose pairs are ``(i, i)`` for every row (the submanifold centre), or
            None; its tensors are still stored, but the conv uses a plain matmul for it.
    """

    def __init__(
        self,
        in_idx: tuple[Tensor, ...] | None,
        out_idx: tuple[Tensor, ...] | None,
        num_in: int,
        num_out: int,
        identity: int | None = None,
        gather: Tensor | None = None,
    ):
        if (in_idx is None) != (out_idx is None) or (in_idx is None and gather is None):
            raise ValueError("a kernel map needs its pairs (in_idx and out_idx) or a gather table")
        self._pairs = (in_idx, out_idx) if in_idx is not None and out_idx is not None else None
        self.num_in = int(num_in)
        self.num_out = int(num_out)
        self.identity = identity
        self._tables: dict[str, Tensor] = {} if gather is None else {"gather": gather}

    @classmethod
    def from_gather(cls, gather: Tensor, num_in: int, identity: int | None = None) -> KernelMap:
        """A map given as its (num_out, K) int32 gather table (-1: no pair)."""
        return cls(None, None, num_in, gather.shape[0], identity, gather=gather)

    def _derive_pairs(self) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
        if self._pairs is None:
            gather = self._tables["gather"]
            ins, outs = [], []
            for k in range(gather.shape[1]):
                o = torch.nonzero(gather[:, k] >= 0).squeeze(1)
                ins.append(gather[o, k].to(torch.int64))
                outs.append(o)
            self._pairs = (tuple(ins), tuple(outs))
        return self._pairs  # type: ignore[return-value]

    @property
    def in_idx(self) -> tuple[Tensor, ...]:
        return self._derive_pairs()[0]

    @property
    def out_idx(self) -> tuple[Tensor, ...]:
        return self._derive_pairs()[1]

    @property
    def kernel_volume(self) -> int:
        """K, the number of offsets (27 or 8)."""
        if self._pairs is not None:
            return len(self._pairs[0])
        return int(self._tables["gather"].shape[1])

    @property
    def num_pairs(self) -> int:
        """Total pairs over all offsets."""
        return sum(int(t.numel()) for t in self.in_idx)

    def tensors(self) -> list[Tensor]:
        """Every index tensor built so far (pairs and tables)."""
        out = list(self._tables.values())
        if self._pairs is not None:
            out += [*self._pairs[0], *self._pairs[1]]
        return out

    def tables(self) -> tuple[Tensor, Tensor]:
        """The map as two (rows, K) int32 tables, -1 where a row has no pair at an offset (built once):
        ``gather[o, k]`` the input row that output row ``o`` reads at offset ``k``, and ``scatter[i, k]``
        the output row that input row ``i`` feeds at offset ``k`` — what the C++ kernel reads. Every map
        here pairs a row with at most one row per offset (each offset's ``in_idx`` and ``out_idx`` hold
        no repeats), so the two tables are exact."""
        if "scatter" not in self._tables:
            k = self.kernel_volume
            if "gather" in self._tables:
                gather = self._tables["gather"]
            else:
                gather = torch.full((self.num_out, k), -1, dtype=torch.int32, device=self.in_idx[0].device)
                for off, (i, o) in enumerate(zip(self.in_idx, self.out_idx)):
                    gather[o, off] = i.to(torch.int32)
            scatter = torch.full((self.num_in, k), -1, dtype=torch.int32, device=gather.device)
            rows, offs = torch.nonzero(gather >= 0, as_tuple=True)
            scatter[gather[rows, offs].to(torch.int64), offs] = rows.to(torch.int32)
            self._tables["gather"], self._tables["scatter"] = gather, scatter
        return self._tables["gather"], self._tables["scatter"]


class Geometry:
    """The voxel levels of one batch of scans, with lazily built, cached kernel maps.

    Built from stride-1 coordinates; level ``l`` (stride ``2**l``) holds ``floor(coords_{l-1} / 2)``,
    unique and sorted. Reusable across steps for the same scan(s): maps are built on first use only.

    Args:
        coords: (M_1, 4) int64 ``[batch, x, y, z]`` stride-1 voxels, non-negative, unique rows, any order
            (level 0 keeps it).
        num_levels: number of levels (strides 1, 2, ..., 2**(num_levels-1)).

    Attributes:
        parent: dict stride -> (M_1,) int64 row, at that stride's level, of each stride-1 voxel's
            containing voxel (``parent[1]`` is ``arange(M_1)``).
    """

    def __init__(self, coords: Tensor, num_levels: int = 4):
        if num_levels < 1:
            raise ValueError(f"num_levels must be >= 1, got {num_levels}")
        _check_coords(coords)
        dev = coords.device
        keys = _pack(coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3])
        skeys, perm = torch.sort(keys)
        if skeys.numel() > 1 and bool((skeys[1:] == skeys[:-1]).any()):
            raise ValueError("coordinates have duplicate rows")
        self._coords: list[Tensor] = [coords]
        self._keys: list[Tensor] = [keys]
        self._sorted: list[tuple[Tensor, Tensor | None]] = [(skeys, perm)]
        self._level_parent: list[Tensor] = []
        for _ in range(1, num_levels):
            fine = self._coords[-1]
            ck = _pack(fine[:, 0], fine[:, 1] >> 1, fine[:, 2] >> 1, fine[:, 3] >> 1)
            uk, inv = torch.unique(ck, sorted=True, return_inverse=True)
            self._coords.append(unpack_keys(uk))
            self._keys.append(uk)
            self._sorted.append((uk, None))  # already sorted: row = position
            self._level_parent.append(inv)
        m1 = coords.shape[0]
        self.parent: dict[int, Tensor] = {1: torch.arange(m1, dtype=torch.int64, device=dev)}
        for lvl in range(1, num_levels):
            self.parent[1 << lvl] = self._level_parent[lvl - 1][self.parent[1 << (lvl - 1)]]
        self._maps: dict[tuple[str, int], KernelMap] = {}

    # --- levels
    @property
    def num_levels(self) -> int:
        return len(self._coords)

    @property
    def strides(self) -> tuple[int, ...]:
        """(1, 2, 4, ...), one per level."""
        return tuple(1 << lvl for lvl in range(self.num_levels))

    @property
    def device(self) -> torch.device:
        return self._coords[0].device

    def level_of(self, stride: int) -> int:
        """The level of a stride (1 -> 0, 2 -> 1, ...); ValueError if absent."""
        if stride not in self.parent:
            raise ValueError(f"stride {stride} is not one of {self.strides}")
        return int(stride).bit_length() - 1

    def coords(self, level: int) -> Tensor:
        """(M_l, 4) int64 ``[batch, x, y, z]`` at level ``level`` (units: voxels of stride ``2**level``)."""
        return self._coords[self._check_level(level)]

    def coords_at(self, stride: int) -> Tensor:
        """(M, 4) int64 coordinates at a stride (1, 2, 4, ...)."""
        return self._coords[self.level_of(stride)]

    def num_voxels(self, level: int) -> int:
        """M_l, the voxels at level ``level``."""
        return int(self._coords[self._check_level(level)].shape[0])

    def level_parent(self, level: int) -> Tensor:
        """(M_l,) int64 row at level ``level + 1`` of each voxel of level ``level``."""
        if not 0 <= level < self.num_levels - 1:
            raise ValueError(f"no level above {level} (levels 0 .. {self.num_levels - 1})")
        return self._level_parent[level]

    def _check_level(self, level: int) -> int:
        if not 0 <= level < self.num_levels:
            raise ValueError(f"level {level} is not in 0 .. {self.num_levels - 1}")
        return level

    # --- maps
    def subm_map(self, level: int) -> KernelMap:
        """The submanifold 3x3x3 map of level ``level`` (input = output level; 27 offsets, centre the
        identity, 13 offsets searched with ``torch.searchsorted`` and mirrored). Cached."""
        key = ("subm", self._check_level(level))
        if key not in self._maps:
            self._maps[key] = self._build_subm(level)
        return self._maps[key]

    def down_map(self, level: int) -> KernelMap:
        """The kernel-2 stride-2 map from level ``level`` to ``level + 1`` (8 offsets; every input row
        appears exactly once). Cached."""
        if not 0 <= level < self.num_levels - 1:
            raise ValueError(f"no level above {level} to go down to (levels 0 .. {self.num_levels - 1})")
        if ("down", level) not in self._maps:
            self._build_stride(level)
        return self._maps[("down", level)]

    def up_map(self, level: int) -> KernelMap:
        """The transposed kernel-2 stride-2 map from level ``level`` to ``level - 1`` (the down map of
        ``level - 1`` reversed; every output row appears exactly once). Cached."""
        if not 1 <= level < self.num_levels:
            raise ValueError(f"no level below {level} to go up to (levels 0 .. {self.num_levels - 1})")
        if ("up", level) not in self._maps:
            self._build_stride(level - 1)
        return self._maps[("up", level)]

    def build_maps(self) -> None:
        """Build every level's submanifold map and every down / up map now (what a U-Net over all
        levels uses), and their tables where the C++ convs run, so that the geometry's size no longer
        grows on use (see :meth:`nbytes`)."""
        maps = [self.subm_map(level) for level in range(self.num_levels)]
        maps += [self.down_map(level) for level in range(self.num_levels - 1)]
        maps += [self.up_map(level) for level in range(1, self.num_levels)]
        if cpu_kernels.for_tensor(torch.empty(1, device=self.device)) is not None:
            for kmap in maps:  # the C++ convs read tables: built now too
                kmap.tables()

    def nbytes(self) -> int:
        """Bytes held by the coordinates, keys, parents and the kernel maps built so far."""
        tensors = [*self._coords, *self._keys, *self._level_parent, *self.parent.values()]
        tensors += [perm for _, perm in self._sorted if perm is not None]
        for kmap in self._maps.values():
            tensors += kmap.tensors()
        # offsets share storage (the submanifold centre and mirrors, a stride map's split): count it once
        storages = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in tensors}
        return sum(storages.values())

    def _build_subm(self, level: int) -> KernelMap:
        coords = self._coords[level]
        keys = self._keys[level]
        skeys, perm = self._sorted[level]
        m = coords.shape[0]
        dev = coords.device
        lib = cpu_kernels.kernel() if dev.type == "cpu" and m > 0 else None
        if lib is not None:  # the same pairs, searched in C++ straight into the kernel's table
            offsets = torch.tensor(SUBM_OFFSETS[:SUBM_CENTRE], dtype=torch.int64)
            no_perm = torch.empty(0, dtype=torch.int64)
            table = lib.subm_table(
                keys.contiguous(),
                skeys.contiguous(),
                no_perm if perm is None else perm.contiguous(),
                offsets,
                SPATIAL_BITS,
            )
            return KernelMap.from_gather(table, m, identity=SUBM_CENTRE)
        rows = torch.arange(m, dtype=torch.int64, device=dev)
        ins: list[Tensor] = [rows] * 27
        outs: list[Tensor] = [rows] * 27
        axes = (coords[:, 1], coords[:, 2], coords[:, 3])
        for k in range(SUBM_CENTRE):
            d = SUBM_OFFSETS[k]
            if m == 0:
                ins[k] = outs[k] = ins[26 - k] = outs[26 - k] = rows
                continue
            valid = None
            for axis, dd in zip(axes, d):
                if dd == 0:
                    continue
                ok = axis >= 1 if dd < 0 else axis < MAX_COORD
                valid = ok if valid is None else valid & ok
            delta = (d[0] << (2 * SPATIAL_BITS)) + (d[1] << SPATIAL_BITS) + d[2]
            nk = keys + delta
            pos = torch.searchsorted(skeys, nk).clamp_(max=m - 1)
            hit = valid & (skeys[pos] == nk)
            out_rows = rows[hit]
            in_rows = pos[hit]
            if perm is not None:
                in_rows = perm[in_rows]
            ins[k], outs[k] = in_rows, out_rows  # in = out + d
            ins[26 - k], outs[26 - k] = out_rows, in_rows  # mirror: in = out - d
        return KernelMap(tuple(ins), tuple(outs), m, m, identity=SUBM_CENTRE)

    def _build_stride(self, level: int) -> None:
        fine = self._coords[level]
        coarse = self._coords[level + 1]
        par = self._level_parent[level]
        off = fine[:, 1:] - 2 * coarse[par, 1:]  # in {0, 1}^3
        k = off[:, 0] * 4 + off[:, 1] * 2 + off[:, 2]
        order = torch.argsort(k, stable=True)
        counts = torch.bincount(k, minlength=8).tolist()
        fine_rows = tuple(order.split(counts))
        coarse_rows = tuple(par[order].split(counts))
        mf, mc = fine.shape[0], coarse.shape[0]
        self._maps[("down", level)] = KernelMap(fine_rows, coarse_rows, mf, mc)
        self._maps[("up", level + 1)] = KernelMap(coarse_rows, fine_rows, mc, mf)

    def __repr__(self) -> str:
        sizes = ", ".join(f"s{s}: {c.shape[0]}" for s, c in zip(self.strides, self._coords))
        return f"Geometry({sizes}, device={self.device})"


# ---------------------------------------------------------------------------------------------- conv
def _conv_forward(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    cout = weight.shape[2]
    if kmap.identity is not None:
        out = torch.mm(feats, weight[kmap.identity])
    else:
        out = feats.new_zeros((kmap.num_out, cout))
    for k in range(kmap.kernel_volume):
        if k == kmap.identity:
            continue
        i, o = kmap.in_idx[k], kmap.out_idx[k]
        if i.numel() == 0:
            continue
        out.index_add_(0, o, torch.mm(feats.index_select(0, i), weight[k]))
    return out


class _GatherMMScatter(torch.autograd.Function):
    """out = sum_k scatter_{out_k}(gather_{in_k}(feats) @ weight[k]); saves feats, weight and the map."""

    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        return _conv_forward(feats, weight, kmap)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        need_feats, need_weight = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_out = grad_out.contiguous()
        grad_feats = feats.new_zeros(feats.shape) if need_feats else None
        grad_weight = torch.zeros_like(weight) if need_weight else None
        for k in range(kmap.kernel_volume):
            i, o = kmap.in_idx[k], kmap.out_idx[k]
            if i.numel() == 0:
                continue
            if k == kmap.identity:
                if need_weight:
                    grad_weight[k] = torch.mm(feats.t(), grad_out)
                if need_feats:
                    grad_feats.addmm_(grad_out, weight[k].t())
                continue
            go = grad_out.index_select(0, o)
            if need_weight:
                grad_weight[k] = torch.mm(feats.index_select(0, i).t(), go)
            if need_feats:
                grad_feats.index_add_(0, i, torch.mm(go, weight[k].t()))
        return grad_feats, grad_weight, None


class _KernelConv(torch.autograd.Function):
    """The same conv through the C++ kernel (``csrc/cpu_kernels.cpp``): forward, input and weight
    gradients each one call over the map's tables, no gathered or scattered intermediates."""

    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap, lib) -> Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap, ctx.lib = kmap, lib
        gather, _ = kmap.tables()
        return lib.gather_conv(feats.contiguous(), gather, weight.contiguous())

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        feats, weight = ctx.saved_tensors
        gather, scatter = ctx.kmap.tables()
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_feats = ctx.lib.gather_conv(grad_out, scatter, weight.transpose(1, 2).contiguous())
        if ctx.needs_input_grad[1]:
            grad_weight = ctx.lib.weight_grad(feats.contiguous(), gather, grad_out)
        return grad_feats, grad_weight, None, None


def _apply(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    lib = cpu_kernels.for_tensor(feats)
    if lib is not None:
        return _KernelConv.apply(feats, weight, kmap, lib)
    return _GatherMMScatter.apply(feats, weight, kmap)


def sparse_conv(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """The one entry point of every sparse conv: the C++ kernel on CPU where it is built
    (:mod:`sft3d.train.cpu_kernels`, ``$SFT3D_CPU_KERNELS``), else the pure-PyTorch reference.

    Args:
        feats: (M_in, C_in) float features of the map's input level.
        weight: (K, C_in, C_out) float, K = ``kmap.kernel_volume``.
        kmap: the kernel map.

    Returns:
        (M_out, C_out) ``out[o] = sum_k sum_{(i, o) in map_k} feats[i] @ weight[k]``. Under autocast the
        conv runs in the autocast dtype (inputs cast, autocast off inside).
    """
    if feats.ndim != 2 or feats.shape[0] != kmap.num_in:
        raise ValueError(f"features must be ({kmap.num_in}, C_in), got {tuple(feats.shape)}")
    if weight.ndim != 3 or weight.shape[0] != kmap.kernel_volume or weight.shape[1] != feats.shape[1]:
        raise ValueError(f"weight must be ({kmap.kernel_volume}, {feats.shape[1]}, C_out), got {tuple(weight.shape)}")
    dev = feats.device.type
    if torch.is_autocast_enabled(dev):
        dtype = torch.get_autocast_dtype(dev)
        with torch.autocast(dev, enabled=False):
            return _apply(feats.to(dtype), weight.to(dtype), kmap)
    return _apply(feats, weight, kmap)


class _SparseConvBase(nn.Module):
    kernel_volume = 0

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__()
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.weight = nn.Parameter(torch.empty(self.kernel_volume, self.in_channels, self.out_channels))
        if bias:
            self.bias = nn.Parameter(torch.empty(self.out_channels))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming normal (ReLU gain, fan_out = K * C_out, as MinkUNet initialises its kernels); bias 0."""
        std = math.sqrt(2.0 / (self.kernel_volume * self.out_channels))
        with torch.no_grad():
            self.weight.normal_(0.0, std)
            if self.bias is not None:
                self.bias.zero_()

    def _map(self, geometry: Geometry, level: int) -> KernelMap:
        raise NotImplementedError

    def forward(self, feats: Tensor, geometry: Geometry, level: int) -> Tensor:
        out = sparse_conv(feats, self.weight, self._map(geometry, level))
        return out if self.bias is None else out + self.bias

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, bias={self.bias is not None}"


class SubMConv3d(_SparseConvBase):
    """Submanifold 3x3x3 conv: (M_l, C_in) features at level ``level`` -> (M_l, C_out) at the same
    sites. ``weight``: (27, C_in, C_out), offset order :data:`SUBM_OFFSETS`."""

    kernel_volume = 27

    def _map(self, geometry: Geometry, level: int) -> KernelMap:
        return geometry.subm_map(level)


class DownConv(_SparseConvBase):
    """Kernel-2 stride-2 conv: (M_l, C_in) features at level ``level`` -> (M_{l+1}, C_out) at level
    ``level + 1``. ``weight``: (8, C_in, C_out), offset order :data:`STRIDE_OFFSETS`."""

    kernel_volume = 8

    def _map(self, geometry: Geometry, level: int) -> KernelMap:
        return geometry.down_map(level)


class UpConv(_SparseConvBase):
    """Transposed kernel-2 stride-2 conv: (M_l, C_in) features at level ``level`` -> (M_{l-1}, C_out)
    at the active voxels of level ``level - 1``. ``weight``: (8, C_in, C_out), offset order
    :data:`STRIDE_OFFSETS` (the fine voxel's offset within its parent)."""

    kernel_volume = 8

    def _map(self, geometry: Geometry, level: int) -> KernelMap:
        return geometry.up_map(level)
