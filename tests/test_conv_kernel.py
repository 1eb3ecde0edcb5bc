"""The C++ sparse-conv kernel (sft3d/train/csrc/sparse_conv.cpp) against the pure-PyTorch reference
and dense conv3d: values and gradients (float64 ≤ 1e-10, float32 ≤ 1e-5), its submanifold tables
against the reference search, and the backend switch. Built here when `make setup` has not (skipped
only where no C++ compiler exists)."""

from __future__ import annotations

import shutil

import pytest

torch = pytest.importorskip("torch")

from test_train_sparse import _at, _dense, _random_coords  # noqa: E402
from torch.nn import functional as F  # noqa: E402

from sft3d.train import conv_kernel  # noqa: E402
from sft3d.train.sparse import MAX_COORD, Geometry, sparse_conv  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(scope="module")
def lib():
    if shutil.which("c++") is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler here: the kernel cannot be built (the pure-PyTorch conv runs instead)")
    conv_kernel.build()
    mod = conv_kernel._loaded()
    assert mod is not None, f"the kernel built but does not load from {conv_kernel.built_library()}"
    return mod


def _run(backend, monkeypatch, feats, weight, kmap, grad_out):
    monkeypatch.setenv("SFT3D_SPARSE_CONV", backend)
    f = feats.detach().clone().requires_grad_(True)
    w = weight.detach().clone().requires_grad_(True)
    out = sparse_conv(f, w, kmap)
    out.backward(grad_out)
    return out.detach(), f.grad, w.grad


def _cases(geom):
    m0, m1 = geom.num_voxels(0), geom.num_voxels(1)
    return {"subm": (geom.subm_map(0), m0), "down": (geom.down_map(0), m0), "up": (geom.up_map(1), m1)}


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
@pytest.mark.parametrize("kind", ["subm", "down", "up"])
@pytest.mark.parametrize("channels", [(16, 16), (5, 7), (32, 48)])
def test_kernel_equals_reference_values_and_gradients(lib, monkeypatch, dtype, tol, kind, channels):
    monkeypatch.setenv("SFT3D_SPARSE_CONV", "torch")  # the reference's own maps
    geom = Geometry(_random_coords(1500, 20, seed=11), num_levels=2)
    kmap, m_in = _cases(geom)[kind]
    ci, co = channels
    g = torch.Generator().manual_seed(12)
    feats = torch.randn(m_in, ci, generator=g, dtype=dtype)
    weight = torch.randn(kmap.kernel_volume, ci, co, generator=g, dtype=dtype)
    grad_out = torch.randn(kmap.num_out, co, generator=g, dtype=dtype)
    ref = _run("torch", monkeypatch, feats, weight, kmap, grad_out)
    ours = _run("cpp", monkeypatch, feats, weight, kmap, grad_out)
    for name, a, b in zip(("output", "input gradient", "weight gradient"), ours, ref):
        err = ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()
        assert err <= tol, f"{kind} {name}: relative error {err:.2e}"


def test_kernel_equals_dense_conv3d_and_passes_gradcheck(lib, monkeypatch):
    monkeypatch.setenv("SFT3D_SPARSE_CONV", "cpp")
    grid, cin, cout = 8, 3, 4
    coords = _random_coords(100, grid)
    geom = Geometry(coords, num_levels=2)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(len(coords), cin, generator=g, dtype=torch.float64)
    w = torch.randn(cout, cin, 3, 3, 3, generator=g, dtype=torch.float64)
    ours = sparse_conv(feats, w.permute(2, 3, 4, 1, 0).reshape(27, cin, cout), geom.subm_map(0))
    ref = _at(F.conv3d(_dense(feats, coords, 2, grid), w, padding=1), coords)
    assert (ours - ref).abs().max().item() <= 1e-12
    wd = torch.randn(cout, cin, 2, 2, 2, generator=g, dtype=torch.float64)
    down = sparse_conv(feats, wd.permute(2, 3, 4, 1, 0).reshape(8, cin, cout), geom.down_map(0))
    assert (down - _at(F.conv3d(_dense(feats, coords, 2, grid), wd, stride=2), geom.coords(1))).abs().max() <= 1e-12
    small = Geometry(_random_coords(25, 5, seed=6), num_levels=2)
    for kmap, m_in in _cases(small).values():
        f = torch.randn(m_in, 2, generator=g, dtype=torch.float64, requires_grad=True)
        wk = torch.randn(kmap.kernel_volume, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b, m=kmap: sparse_conv(a, b, m), (f, wk))


def _pair_set(kmap, k):
    return set(zip(kmap.in_idx[k].tolist(), kmap.out_idx[k].tolist()))


def test_kernel_subm_table_equals_reference_search(lib, monkeypatch):
    # two batch items, voxels on both ends of an axis' range: no pair may wrap around or cross items
    coords = _random_coords(400, 9, seed=21)
    edge = torch.tensor([[0, MAX_COORD, 0, 0], [0, MAX_COORD - 1, 0, 0], [1, 0, MAX_COORD, 3], [1, 0, 0, 3]])
    coords = torch.cat([coords, edge])
    maps = {}
    for backend in ("torch", "cpp"):
        monkeypatch.setenv("SFT3D_SPARSE_CONV", backend)
        geom = Geometry(coords, num_levels=3)
        maps[backend] = [geom.subm_map(level) for level in range(3)]
    for ref, ours in zip(maps["torch"], maps["cpp"]):
        assert ours.kernel_volume == 27 and ours.num_in == ref.num_in
        for k in range(27):
            assert _pair_set(ours, k) == _pair_set(ref, k), f"offset {k}"
        assert torch.equal(ours.tables()[0], ref.tables()[0])
        assert torch.equal(ours.tables()[1], ref.tables()[1])


def test_backend_switch(lib, monkeypatch, tmp_path):
    monkeypatch.setenv("SFT3D_SPARSE_CONV", "torch")
    assert conv_kernel.kernel() is None and "pure PyTorch" in conv_kernel.describe()
    monkeypatch.setenv("SFT3D_SPARSE_CONV", "auto")
    assert conv_kernel.kernel() is lib and "C++ kernel" in conv_kernel.describe()
    monkeypatch.setenv("SFT3D_SPARSE_CONV", "fast")
    with pytest.raises(ValueError, match="SFT3D_SPARSE_CONV='fast'"):
        conv_kernel.kernel()
    # an environment without the build: auto falls back, cpp refuses with how to build it
    monkeypatch.setenv("SFT3D_KERNEL_DIR", str(tmp_path))
    monkeypatch.setenv("SFT3D_SPARSE_CONV", "auto")
    assert conv_kernel.kernel() is None and "no kernel built" in conv_kernel.describe()
    monkeypatch.setenv("SFT3D_SPARSE_CONV", "cpp")
    with pytest.raises(conv_kernel.KernelUnavailable, match="conv_kernel build"):
        conv_kernel.kernel()
