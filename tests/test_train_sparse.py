"""The pure-PyTorch sparse backbone: convs against dense conv3d / conv_transpose3d, gradcheck, kernel
maps against a naive 27-offset search, voxelisation, geometry parents, and the sparse U-Net."""

from __future__ import annotations

import itertools

import pytest

torch = pytest.importorskip("torch")

from torch.nn import functional as F  # noqa: E402

from sft3d.train.sparse import (  # noqa: E402
    MAX_BATCH,
    MAX_COORD,
    SUBM_OFFSETS,
    DownConv,
    Geometry,
    SubMConv3d,
    UpConv,
    pack_keys,
    sparse_conv,
    unpack_keys,
    voxel_mean,
    voxelize,
)
from sft3d.train.unet import PAPER, TINY, SparseUNet, UNetConfig  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _random_coords(n_per_item: int, grid: int, n_items: int = 2, seed: int = 0, shuffle: bool = True):
    """(M, 4) int64 unique voxels, n_per_item per batch item in a grid^3 box, rows shuffled."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for b in range(n_items):
        flat = torch.randperm(grid**3, generator=g)[:n_per_item]
        xyz = torch.stack([flat // (grid * grid), (flat // grid) % grid, flat % grid], 1)
        rows.append(torch.cat([torch.full((n_per_item, 1), b), xyz], 1))
    coords = torch.cat(rows)
    if shuffle:
        coords = coords[torch.randperm(len(coords), generator=g)]
    return coords


def _dense(feats, coords, n_items, grid):
    """(B, C, G, G, G) dense tensor with feats at coords, zero elsewhere."""
    d = feats.new_zeros((n_items, feats.shape[1], grid, grid, grid))
    d[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return d


def _at(dense, coords):
    """(M, C) values of a (B, C, X, Y, Z) tensor at coords."""
    return dense.permute(0, 2, 3, 4, 1)[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]]


# ------------------------------------------------------------------------------- exactness (dense)
@pytest.mark.parametrize("device", DEVICES)
def test_submconv_matches_dense_conv3d(device):
    grid, cin, cout = 8, 3, 4
    coords = _random_coords(100, grid).to(device)
    geom = Geometry(coords, num_levels=1)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(len(coords), cin, generator=g, dtype=torch.float64).to(device)
    w = torch.randn(cout, cin, 3, 3, 3, generator=g, dtype=torch.float64).to(device)
    conv = SubMConv3d(cin, cout, bias=True).double().to(device)
    with torch.no_grad():
        conv.weight.copy_(w.permute(2, 3, 4, 1, 0).reshape(27, cin, cout))
        conv.bias.copy_(torch.arange(cout, dtype=torch.float64))
    ours = conv(feats, geom, 0)
    ref = _at(F.conv3d(_dense(feats, coords, 2, grid), w, bias=conv.bias, padding=1), coords)
    assert ours.shape == (len(coords), cout)
    assert (ours - ref).abs().max().item() <= 1e-12


@pytest.mark.parametrize("device", DEVICES)
def test_downconv_matches_dense_strided_conv3d(device):
    grid, cin, cout = 8, 3, 4
    coords = _random_coords(100, grid, seed=2).to(device)
    geom = Geometry(coords, num_levels=2)
    g = torch.Generator().manual_seed(3)
    feats = torch.randn(len(coords), cin, generator=g, dtype=torch.float64).to(device)
    w = torch.randn(cout, cin, 2, 2, 2, generator=g, dtype=torch.float64).to(device)
    conv = DownConv(cin, cout).double().to(device)
    with torch.no_grad():
        conv.weight.copy_(w.permute(2, 3, 4, 1, 0).reshape(8, cin, cout))
    ours = conv(feats, geom, 0)
    coarse = geom.coords(1)
    ref = _at(F.conv3d(_dense(feats, coords, 2, grid), w, stride=2), coarse)
    assert ours.shape == (len(coarse), cout)
    assert (ours - ref).abs().max().item() <= 1e-12


@pytest.mark.parametrize("device", DEVICES)
def test_upconv_matches_dense_conv_transpose3d(device):
    grid, cin, cout = 8, 3, 4
    coords = _random_coords(100, grid, seed=4).to(device)
    geom = Geometry(coords, num_levels=2)
    coarse = geom.coords(1)
    g = torch.Generator().manual_seed(5)
    feats = torch.randn(len(coarse), cin, generator=g, dtype=torch.float64).to(device)
    w = torch.randn(cin, cout, 2, 2, 2, generator=g, dtype=torch.float64).to(device)
    conv = UpConv(cin, cout).double().to(device)
    with torch.no_grad():
        conv.weight.copy_(w.permute(2, 3, 4, 0, 1).reshape(8, cin, cout))
    ours = conv(feats, geom, 1)
    ref = _at(F.conv_transpose3d(_dense(feats, coarse, 2, grid // 2), w, stride=2), coords)
    assert ours.shape == (len(coords), cout)
    assert (ours - ref).abs().max().item() <= 1e-12


def test_convs_pass_gradcheck():
    coords = _random_coords(25, 5, seed=6)
    geom = Geometry(coords, num_levels=2)
    g = torch.Generator().manual_seed(7)
    m0, m1 = geom.num_voxels(0), geom.num_voxels(1)
    cases = [(geom.subm_map(0), m0, 27), (geom.down_map(0), m0, 8), (geom.up_map(1), m1, 8)]
    for kmap, m_in, k in cases:
        f = torch.randn(m_in, 2, generator=g, dtype=torch.float64, requires_grad=True)
        w = torch.randn(k, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b: sparse_conv(a, b, kmap), (f, w))


def test_conv_input_checks():
    geom = Geometry(_random_coords(10, 4), num_levels=2)
    conv = SubMConv3d(2, 3)
    with pytest.raises(ValueError):
        conv(torch.randn(geom.num_voxels(0) + 1, 2), geom, 0)
    with pytest.raises(ValueError):
        DownConv(2, 3)(torch.randn(geom.num_voxels(1), 2), geom, 1)  # no level 2
    with pytest.raises(ValueError):
        UpConv(2, 3)(torch.randn(geom.num_voxels(0), 2), geom, 0)  # no level -1


# ------------------------------------------------------------------------------------- kernel maps
def _pairs(kmap, k):
    return set(zip(kmap.in_idx[k].tolist(), kmap.out_idx[k].tolist()))


def test_subm_map_mirrored_equals_full_search():
    coords = _random_coords(100, 6, seed=8)
    # Edge rows: z = MAX_COORD next to (y + 1, z = 0) must not connect through key overflow.
    edge = torch.tensor([[2, 0, 1, 0], [2, 0, 0, MAX_COORD], [2, MAX_COORD, 0, 0]])
    coords = torch.cat([coords, edge])
    geom = Geometry(coords, num_levels=1)
    kmap = geom.subm_map(0)
    assert kmap.kernel_volume == 27 and kmap.identity == 13
    index = {tuple(c): i for i, c in enumerate(coords.tolist())}
    for k, d in enumerate(SUBM_OFFSETS):
        full = set()
        for j, (b, x, y, z) in enumerate(coords.tolist()):
            i = index.get((b, x + d[0], y + d[1], z + d[2]))
            if i is not None:
                full.add((i, j))
        assert _pairs(kmap, k) == full, k
    m = len(coords)
    assert torch.equal(kmap.in_idx[13], torch.arange(m)) and torch.equal(kmap.out_idx[13], torch.arange(m))
    for k in range(27):  # batch items never connect; edge rows only to themselves
        assert torch.equal(coords[kmap.in_idx[k], 0], coords[kmap.out_idx[k], 0])
        if k != 13:
            assert not (kmap.in_idx[k] >= m - 3).any()
    assert geom.subm_map(0) is kmap  # cached


def test_identical_batch_items_do_not_connect():
    one = _random_coords(40, 5, n_items=1, seed=9, shuffle=False)
    two = one.clone()
    two[:, 0] = 1
    geom = Geometry(torch.cat([one, two]), num_levels=1)
    alone = Geometry(one, num_levels=1).subm_map(0)
    kmap = geom.subm_map(0)
    m = len(one)
    for k in range(27):
        ins, outs = kmap.in_idx[k], kmap.out_idx[k]
        assert torch.equal(ins < m, outs < m)
        assert _pairs(kmap, k) == _pairs(alone, k) | {(i + m, o + m) for i, o in _pairs(alone, k)}


def test_stride_maps_partition_the_fine_level():
    coords = _random_coords(60, 8, seed=10)
    geom = Geometry(coords, num_levels=3)
    for lvl in (0, 1):
        down, up = geom.down_map(lvl), geom.up_map(lvl + 1)
        fine, coarse = geom.coords(lvl), geom.coords(lvl + 1)
        allf = torch.cat(down.in_idx)
        assert torch.equal(allf.sort().values, torch.arange(len(fine)))
        for k, (ox, oy, oz) in enumerate(itertools.product((0, 1), repeat=3)):
            f, c = down.in_idx[k], down.out_idx[k]
            assert torch.equal(fine[f, 1:], 2 * coarse[c, 1:] + torch.tensor([ox, oy, oz]))
            assert torch.equal(fine[f, 0], coarse[c, 0])
            assert torch.equal(up.in_idx[k], c) and torch.equal(up.out_idx[k], f)
        assert (down.num_in, down.num_out) == (up.num_out, up.num_in) == (len(fine), len(coarse))


# ------------------------------------------------------------------------- keys, voxels, geometry
def test_keys_round_trip_and_range_checks():
    coords = torch.tensor([[0, 0, 0, 0], [MAX_BATCH, MAX_COORD, MAX_COORD, MAX_COORD], [3, 1, 2, 3]])
    keys = pack_keys(coords)
    assert torch.equal(unpack_keys(keys), coords)
    assert (keys >= 0).all() and keys[0] < keys[2] < keys[1]
    for bad in ([[0, -1, 0, 0]], [[0, MAX_COORD + 1, 0, 0]], [[MAX_BATCH + 1, 0, 0, 0]]):
        with pytest.raises(ValueError):
            pack_keys(torch.tensor(bad))
    with pytest.raises(ValueError):
        pack_keys(torch.zeros(3, 4, dtype=torch.int32))
    with pytest.raises(ValueError):
        Geometry(torch.tensor([[0, 1, 2, 3], [0, 5, 5, 5], [0, 1, 2, 3]]))


def test_voxelize_and_voxel_mean_by_hand():
    xyz = torch.tensor(
        [
            [0.1, 0.1, 0.1],
            [0.4, 0.2, 0.3],
            [-0.6, 0.0, 1.2],  # batch 0
            [10.0, 10.0, 10.0],
            [10.6, 10.0, 10.0],
        ],
        dtype=torch.float64,
    )  # batch 1
    batch = torch.tensor([0, 0, 0, 1, 1])
    coords, p2v = voxelize(xyz, batch, 0.5)
    # batch 0: floor -> (0,0,0), (0,0,0), (-2,0,2); min (-2,0,0). batch 1: (20,20,20), (21,20,20).
    assert coords.tolist() == [[0, 0, 0, 2], [0, 2, 0, 0], [1, 0, 0, 0], [1, 1, 0, 0]]
    assert p2v.tolist() == [1, 1, 0, 2, 3]
    values = torch.tensor([[1.0, 10.0], [3.0, 20.0], [5.0, 30.0], [7.0, 40.0], [9.0, 50.0]])
    mean = voxel_mean(values, p2v, len(coords))
    assert mean.tolist() == [[5.0, 30.0], [2.0, 15.0], [7.0, 40.0], [9.0, 50.0]]
    e_coords, e_p2v = voxelize(torch.empty(0, 3), torch.empty(0, dtype=torch.int64), 0.5)
    assert e_coords.shape == (0, 4) and e_p2v.shape == (0,)
    with pytest.raises(ValueError):
        voxelize(xyz, batch, 0.0)


def test_geometry_levels_and_parents():
    coords = _random_coords(150, 40, seed=11)
    geom = Geometry(coords, num_levels=4)
    assert geom.strides == (1, 2, 4, 8) and torch.equal(geom.coords(0), coords)
    for s in geom.strides:
        level_coords = geom.coords_at(s)
        keys = pack_keys(level_coords)
        assert (keys[1:] > keys[:-1]).all() or s == 1  # coarse levels unique and sorted
        expected = torch.cat([coords[:, :1], coords[:, 1:] // s], 1)
        assert set(map(tuple, level_coords.tolist())) == set(map(tuple, expected.tolist()))
        index = {tuple(c): i for i, c in enumerate(level_coords.tolist())}
        assert geom.parent[s].tolist() == [index[tuple(c)] for c in expected.tolist()]
    for lvl in range(3):  # level parents compose to the stride-1 parents
        assert torch.equal(geom.level_parent(lvl)[geom.parent[1 << lvl]], geom.parent[2 << lvl])


# ------------------------------------------------------------------------------------------- U-Net
def _scan_coords(seed: int, batch: int = 0):
    """A small surface-like scan: a holed 28x28 ground plane and a box, ~900 voxels."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.stack(torch.meshgrid(torch.arange(28), torch.arange(28), indexing="ij"), -1).reshape(-1, 2)
    xy = xy[torch.rand(len(xy), generator=g) < 0.9]
    ground = torch.cat([xy, torch.randint(0, 2, (len(xy), 1), generator=g)], 1)
    ox, oy = torch.randint(2, 18, (2,), generator=g).tolist()
    box = torch.tensor(
        [[ox + i, oy + j, 2 + h] for i in range(8) for j in range(8) for h in range(4) if i in (0, 7) or j in (0, 7)]
    )
    xyz = torch.unique(torch.cat([ground, box]), dim=0)
    return torch.cat([torch.full((len(xyz), 1), batch), xyz], 1)


def test_unet_tiny_forward_backward_shapes():
    torch.manual_seed(0)
    coords = _scan_coords(0)
    geom = Geometry(coords, num_levels=TINY.num_levels)
    model = SparseUNet(TINY)
    feats = torch.randn(len(coords), TINY.in_channels)
    out = model(feats, geom)
    assert out.strides == (8, 4, 2, 1)
    assert out.channels == {8: 64, 4: 48, 2: 32, 1: 16} == model.out_channels
    for s, f in out.feats.items():
        assert f.shape == (geom.num_voxels(geom.level_of(s)), out.channels[s])
        assert out.coords(s).shape == (f.shape[0], 4) and out.parent(s).shape == (len(coords),)
    loss = sum((f**2).mean() for f in out.feats.values())
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    with pytest.raises(ValueError):
        model(feats, Geometry(coords, num_levels=3))


def test_unet_batched_equals_alone_and_is_deterministic():
    a, b = _scan_coords(1), _scan_coords(2)
    b_in_batch = b.clone()
    b_in_batch[:, 0] = 1
    g = torch.Generator().manual_seed(3)
    fa = torch.randn(len(a), 2, generator=g, dtype=torch.float64)
    fb = torch.randn(len(b), 2, generator=g, dtype=torch.float64)
    torch.manual_seed(1)
    model = SparseUNet(TINY).double()
    both = Geometry(torch.cat([a, b_in_batch]), num_levels=4)
    model(torch.cat([fa, fb]), both)  # train mode once: non-trivial running statistics
    model.eval()
    with torch.no_grad():
        out = model(torch.cat([fa, fb]), both)
        out_a = model(fa, Geometry(a, num_levels=4))
        out_b = model(fb, Geometry(b, num_levels=4))
    for s in out.strides:
        ma = out_a.feats[s].shape[0]
        assert (out.batch(s)[:ma] == 0).all() and (out.batch(s)[ma:] == 1).all()
        assert torch.allclose(out.feats[s][:ma], out_a.feats[s], rtol=0, atol=1e-10)
        assert torch.allclose(out.feats[s][ma:], out_b.feats[s], rtol=0, atol=1e-10)

    def run():
        torch.manual_seed(5)
        m = SparseUNet(TINY)
        f = fa.float()
        o = m(f, Geometry(a, num_levels=4))
        o.feats[1].square().sum().backward()
        return o.feats[1].detach(), m.stem.conv.weight.grad

    (o1, g1), (o2, g2) = run(), run()
    assert torch.equal(o1, o2) and torch.equal(g1, g2)


def test_unet_config_presets_and_checks():
    assert PAPER.num_levels == 5 and PAPER.strides == (16, 8, 4, 2, 1)
    assert PAPER.out_channels == {16: 256, 8: 256, 4: 128, 2: 96, 1: 96}
    assert TINY.strides == (8, 4, 2, 1)
    with pytest.raises(ValueError):
        UNetConfig(in_channels=2, stem=8, enc_channels=(16, 32), dec_channels=(16,), enc_blocks=(1, 1), dec_blocks=(1,))
