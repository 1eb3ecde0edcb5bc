"""A residual sparse U-Net (MinkUNet / Res16UNet layout) on :mod:`sft3d.train.sparse`.

Layout for ``n = len(enc_channels)`` downsamplings (strides 1 .. 2**n, units: stride-1 voxels)::

    stem      SubMConv(in, stem)-BN-ReLU                                      stride 1
    enc i     DownConv(c, c)-BN-ReLU, enc_blocks[i] x BasicBlock -> enc[i]     stride 2**(i+1)
    dec i     UpConv(c, dec[i])-BN-ReLU, concat the encoder skip at that stride
              (the stem output at stride 1), dec_blocks[i] x BasicBlock -> dec[i]  stride 2**(n-1-i)

As in MinkowskiEngine's Res16UNet (``conv0p1s1``, ``conv1p1s2`` + ``block1``, ..., ``convtr7p2s2`` +
``block8``), except that the stem is 3x3x3 (only 3x3x3 submanifold kernels exist here). No final
classifier: the decoder-path features of every stride are returned for a Mask3D-style decoder.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .sparse import DownConv, Geometry, SubMConv3d, UpConv

__all__ = ["UNetConfig", "TINY", "PAPER", "BasicBlock", "UNetOutput", "SparseUNet"]


@dataclass(frozen=True)
class UNetConfig:
    """Channel and block counts of a :class:`SparseUNet`.

    Attributes:
        in_channels: input features per stride-1 voxel.
        stem: channels of the stride-1 stem (MinkUNet's INIT_DIM).
        enc_channels: channels after each downsampling stage (strides 2, 4, ..., 2**n).
        dec_channels: channels after each upsampling stage (strides 2**(n-1), ..., 1).
        enc_blocks, dec_blocks: residual blocks per stage (>= 1 each).
    """

    in_channels: int
    stem: int
    enc_channels: tuple[int, ...]
    dec_channels: tuple[int, ...]
    enc_blocks: tuple[int, ...]
    dec_blocks: tuple[int, ...]

    def __post_init__(self):
        n = len(self.enc_channels)
        if n < 1:
            raise ValueError("enc_channels needs at least one stage")
        for name in ("dec_channels", "enc_blocks", "dec_blocks"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} must have {n} entries like enc_channels, got {getattr(self, name)}")
        values = (
            self.in_channels,
            self.stem,
            *self.enc_channels,
            *self.dec_channels,
            *self.enc_blocks,
            *self.dec_blocks,
        )
        if any(int(v) != v or v < 1 for v in values):
            raise ValueError(f"channel and block counts must be positive integers: {self}")

    @property
    def num_levels(self) -> int:
        """Levels the geometry needs: ``len(enc_channels) + 1``."""
        return len(self.enc_channels) + 1

    @property
    def strides(self) -> tuple[int, ...]:
        """Output strides, coarsest first: (2**n, 2**(n-1), ..., 1)."""
        return tuple(1 << lvl for lvl in range(self.num_levels - 1, -1, -1))

    @property
    def out_channels(self) -> dict[int, int]:
        """Channels of the output features per stride (the bottleneck, then each decoder stage)."""
        ch = {self.strides[0]: self.enc_channels[-1]}
        ch.update(zip(self.strides[1:], self.dec_channels))
        return ch


TINY = UNetConfig(
    in_channels=2,
    stem=16,
    enc_channels=(32, 48, 64),
    dec_channels=(48, 32, 16),
    enc_blocks=(1, 1, 1),
    dec_blocks=(1, 1, 1),
)
"""Strides 1, 2, 4, 8; 0.71 M parameters."""

PAPER = UNetConfig(
    in_channels=2,
    stem=32,
    enc_channels=(32, 64, 128, 256),
    dec_channels=(256, 128, 96, 96),
    enc_blocks=(2, 3, 4, 6),
    dec_blocks=(2, 2, 2, 2),
)
"""MinkowskiEngine's Res16UNet34C (INIT_DIM 32, PLANES (32, 64, 128, 256, 256, 128, 96, 96), LAYERS
(2, 3, 4, 6, 2, 2, 2, 2)), strides 1 .. 16; 37.8 M parameters. ``in_channels`` as TINY; change it with
``dataclasses.replace``."""


class BasicBlock(nn.Module):
    """Residual block at one level: SubMConv-BN-ReLU-SubMConv-BN + skip, then ReLU. The skip is the
    identity, or Linear (1x1, no bias) + BN when the channels differ (MinkUNet's ``downsample``).
    (M_l, C_in) -> (M_l, C_out)."""

    def __init__(self, in_channels: int, out_channels: int, bn_momentum: float = 0.1):
        super().__init__()
        self.conv1 = SubMConv3d(in_channels, out_channels)
        self.bn1 = nn.BatchNorm1d(out_channels, momentum=bn_momentum)
        self.conv2 = SubMConv3d(out_channels, out_channels)
        self.bn2 = nn.BatchNorm1d(out_channels, momentum=bn_momentum)
        if in_channels != out_channels:
            self.proj = nn.Sequential(
                nn.Linear(in_channels, out_channels, bias=False), nn.BatchNorm1d(out_channels, momentum=bn_momentum)
            )
        else:
            self.proj = None

    def forward(self, x: Tensor, geometry: Geometry, level: int) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x, geometry, level)), inplace=True)
        out = self.bn2(self.conv2(out, geometry, level))
        skip = x if self.proj is None else self.proj(x)
        return F.relu(out + skip, inplace=True)


class _ConvBNReLU(nn.Module):
    def __init__(self, conv: nn.Module, channels: int, bn_momentum: float):
        super().__init__()
        self.conv = conv
        self.bn = nn.BatchNorm1d(channels, momentum=bn_momentum)

    def forward(self, x: Tensor, geometry: Geometry, level: int) -> Tensor:
        return F.relu(self.bn(self.conv(x, geometry, level)), inplace=True)


class _Stage(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, blocks: int, bn_momentum: float):
        super().__init__()
        chans = [in_channels] + [out_channels] * blocks
        self.blocks = nn.ModuleList(BasicBlock(a, b, bn_momentum) for a, b in zip(chans[:-1], chans[1:]))

    def forward(self, x: Tensor, geometry: Geometry, level: int) -> Tensor:
        for block in self.blocks:
            x = block(x, geometry, level)
        return x


@dataclass(frozen=True, eq=False)
class UNetOutput:
    """What :class:`SparseUNet` returns.

    Attributes:
        feats: stride -> (M_s, C_s) float decoder-path features, coarsest stride first: the bottleneck at
            ``2**n``, then each decoder stage; ``feats[1]`` are the final per-voxel features, rows aligned
            with the geometry's stride-1 coordinates.
        channels: stride -> C_s.
        geometry: the :class:`Geometry` the features live on.
    """

    feats: dict[int, Tensor]
    channels: dict[int, int]
    geometry: Geometry

    @property
    def strides(self) -> tuple[int, ...]:
        """The strides of ``feats``, coarsest first."""
        return tuple(self.feats)

    def coords(self, stride: int) -> Tensor:
        """(M_s, 4) int64 ``[batch, x, y, z]`` at ``stride`` (units: voxels of that stride)."""
        return self.geometry.coords_at(stride)

    def batch(self, stride: int) -> Tensor:
        """(M_s,) int64 batch item of each voxel at ``stride``."""
        return self.geometry.coords_at(stride)[:, 0]

    def parent(self, stride: int) -> Tensor:
        """(M_1,) int64 row at ``stride`` of each stride-1 voxel (``feats[stride][parent(stride)]``
        broadcasts stride-``stride`` features to stride 1)."""
        return self.geometry.parent[stride]


class SparseUNet(nn.Module):
    """The residual sparse U-Net of a :class:`UNetConfig` (see the module docstring)."""

    def __init__(self, config: UNetConfig = TINY, bn_momentum: float = 0.1):
        super().__init__()
        self.config = config
        n = len(config.enc_channels)
        self.stem = _ConvBNReLU(SubMConv3d(config.in_channels, config.stem), config.stem, bn_momentum)
        self.down = nn.ModuleList()
        self.enc = nn.ModuleList()
        skips = [config.stem]  # channels of the skip at each level
        c = config.stem
        for i in range(n):
            self.down.append(_ConvBNReLU(DownConv(c, c), c, bn_momentum))
            self.enc.append(_Stage(c, config.enc_channels[i], config.enc_blocks[i], bn_momentum))
            c = config.enc_channels[i]
            skips.append(c)
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for i in range(n):
            cd = config.dec_channels[i]
            self.up.append(_ConvBNReLU(UpConv(c, cd), cd, bn_momentum))
            self.dec.append(_Stage(cd + skips[n - 1 - i], cd, config.dec_blocks[i], bn_momentum))
            c = cd

    @property
    def out_channels(self) -> dict[int, int]:
        """stride -> channels of the output features (known before any forward)."""
        return self.config.out_channels

    def forward(self, feats: Tensor, geometry: Geometry) -> UNetOutput:
        """(M_1, in_channels) float features of the geometry's stride-1 voxels -> :class:`UNetOutput`.
        The geometry needs at least ``config.num_levels`` levels."""
        cfg = self.config
        n = len(cfg.enc_channels)
        if geometry.num_levels < cfg.num_levels:
            raise ValueError(f"the geometry has {geometry.num_levels} levels, the network needs {cfg.num_levels}")
        if feats.ndim != 2 or feats.shape != (geometry.num_voxels(0), cfg.in_channels):
            raise ValueError(
                f"features must be ({geometry.num_voxels(0)}, {cfg.in_channels}), got {tuple(feats.shape)}"
            )
        x = self.stem(feats, geometry, 0)
        skips = [x]
        for i in range(n):
            x = self.down[i](x, geometry, i)
            x = self.enc[i](x, geometry, i + 1)
            skips.append(x)
        out = {1 << n: x}
        for i in range(n):
            level = n - 1 - i
            x = self.up[i](x, geometry, level + 1)
            x = self.dec[i](torch.cat([x, skips[level]], 1), geometry, level)
            out[1 << level] = x
        return UNetOutput(feats=out, channels=dict(cfg.out_channels), geometry=geometry)
