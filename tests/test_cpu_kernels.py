"""The C++ sparse-conv kernel (sft3d/train/csrc/cpu_kernels.cpp) against the pure-PyTorch reference
and dense conv3d: values and gradients (float64 ≤ 1e-10, float32 ≤ 1e-5), its submanifold tables
against the reference search, and the backend switch. Built here when `make setup` has not (skipped
only where no C++ compiler exists)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_train_sparse import _at, _dense, _random_coords  # noqa: E402
from torch.nn import functional as F  # noqa: E402

from sft3d.train import cpu_kernels  # noqa: E402
from sft3d.train.sparse import MAX_COORD, Geometry, sparse_conv  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(scope="module")
def lib():
    if shutil.which("c++") is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler here: the kernel cannot be built (the pure-PyTorch conv runs instead)")
    cpu_kernels.build()
    mod = cpu_kernels._loaded()
    assert mod is not None, f"the kernel built but does not load from {cpu_kernels.built_library()}"
    return mod


def _run(backend, monkeypatch, feats, weight, kmap, grad_out):
    monkeypatch.setenv("SFT3D_CPU_KERNELS", backend)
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
    monkeypatch.setenv("SFT3D_CPU_KERNELS", "torch")  # the reference's own maps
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
    monkeypatch.setenv("SFT3D_CPU_KERNELS", "cpp")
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
        monkeypatch.setenv("SFT3D_CPU_KERNELS", backend)
        geom = Geometry(coords, num_levels=3)
        maps[backend] = [geom.subm_map(level) for level in range(3)]
    for ref, ours in zip(maps["torch"], maps["cpp"]):
        assert ours.kernel_volume == 27 and ours.num_in == ref.num_in
        for k in range(27):
            assert _pair_set(ours, k) == _pair_set(ref, k), f"offset {k}"
        assert torch.equal(ours.tables()[0], ref.tables()[0])
        assert torch.equal(ours.tables()[1], ref.tables()[1])


def test_backend_switch(lib, monkeypatch, tmp_path):
    monkeypatch.setenv("SFT3D_CPU_KERNELS", "torch")
    assert cpu_kernels.kernel() is None and "pure PyTorch" in cpu_kernels.describe()
    monkeypatch.setenv("SFT3D_CPU_KERNELS", "auto")
    assert cpu_kernels.kernel() is lib and "C++" in cpu_kernels.describe()
    monkeypatch.setenv("SFT3D_CPU_KERNELS", "fast")
    with pytest.raises(ValueError, match="SFT3D_CPU_KERNELS='fast'"):
        cpu_kernels.kernel()
    # an environment without the build: auto falls back, cpp refuses with how to build it
    monkeypatch.setenv("SFT3D_KERNEL_DIR", str(tmp_path))
    monkeypatch.setenv("SFT3D_CPU_KERNELS", "auto")
    assert cpu_kernels.kernel() is None and "no C++ build" in cpu_kernels.describe()
    monkeypatch.setenv("SFT3D_CPU_KERNELS", "cpp")
    with pytest.raises(cpu_kernels.KernelUnavailable, match="cpu_kernels build"):
        cpu_kernels.kernel()


def _loss_case(dtype, seed=31, m=400, q=12, k=5):
    """Random logits and a scan's targets: k disjoint instances, some voxels ignored."""
    from sft3d.train import losses as L

    g = torch.Generator().manual_seed(seed)
    logits = [torch.randn(m, q, generator=g, dtype=dtype) * 3 for _ in range(3)]
    owner = torch.randint(-1, k, (m,), generator=g)
    valid = torch.rand(m, generator=g) > 0.15
    owner[~valid] = -1
    masks = torch.zeros(k, m, dtype=dtype)
    masks[owner[owner >= 0], torch.nonzero(owner >= 0).squeeze(1)] = 1.0
    tgt = L.ScanTargets(masks=masks, ids=torch.arange(k), valid=valid, centroids=torch.randn(k, 3, dtype=dtype))
    return logits, tgt


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_fused_loss_terms_equal_the_reference_loss_and_gradients(lib, monkeypatch, dtype, tol):
    from sft3d.train import losses as L

    base, tgt = _loss_case(dtype)
    sw = L.LossSwitches()
    disp_sq = torch.linspace(0.0, 4.0, 5, dtype=dtype)
    results = {}
    for backend in ("torch", "cpp"):
        monkeypatch.setenv("SFT3D_CPU_KERNELS", backend)
        logits = [x.clone().requires_grad_(True) for x in base]
        loss, terms, matched = L.scan_loss(logits, tgt, disp_sq, sw)
        loss.backward()
        results[backend] = (loss.detach(), [x.grad for x in logits], terms, matched)
    (la, ga, ta, ma), (lb, gb, tb, mb) = results["torch"], results["cpp"]
    assert np.array_equal(ma, mb)  # the same matching
    assert abs(float(la - lb)) <= tol * abs(float(la))
    for a, b in zip(ga, gb):
        assert ((a - b).abs().max() / a.abs().max()).item() <= tol
    assert ta == pytest.approx(tb, rel=tol)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_fused_mask_centres_and_attention_masks_equal_the_reference(lib, monkeypatch, dtype, tol):
    from sft3d.train.decoder import DecoderConfig, MaskDecoder, pooled_blocked

    g = torch.Generator().manual_seed(41)
    m, q, n_coarse = 500, 16, 60
    logits = torch.randn(m, q, generator=g, dtype=dtype) * 4
    xyz = torch.randn(m, 3, generator=g, dtype=dtype) * 20
    parent = torch.randint(0, n_coarse, (m,), generator=g)
    dec = MaskDecoder(DecoderConfig(n_queries=q), {4: 8, 8: 8}, 8)
    out = {}
    for backend in ("torch", "cpp"):
        monkeypatch.setenv("SFT3D_CPU_KERNELS", backend)
        out[backend] = (dec.mask_centres(logits, xyz), pooled_blocked(logits, parent, n_coarse))
    (ca, ba), (cb, bb) = out["torch"], out["cpp"]
    # the centres are computed in float32 whatever the logits' dtype (the reference casts): its tolerance
    assert ((ca - cb).abs().max() / ca.abs().max()).item() <= 1e-5
    assert torch.equal(ba, bb)
    # the kernel's pooled probabilities are the means, by hand for one coarse voxel
    inside = parent == 3
    mean = torch.sigmoid(logits[inside]).mean(0)
    assert torch.allclose(lib.pooled_probability(logits.contiguous(), parent, n_coarse)[3], mean, rtol=tol, atol=tol)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_fused_locality_term_equals_the_reference_values_and_gradients(lib, monkeypatch, dtype, tol):
    from sft3d.train.decoder import DecoderConfig, MaskDecoder

    torch.manual_seed(3)
    q, m, d = 10, 300, 16
    dec = MaskDecoder(DecoderConfig(n_queries=q, d_model=d, locality=True), {4: 8, 8: 8}, 8).to(dtype)
    with torch.no_grad():
        dec.locality.weight.normal_(0, 0.3)  # per-query weights (zero at initialisation)
    g = torch.Generator().manual_seed(5)
    queries = torch.randn(q, d, generator=g, dtype=dtype)
    feats = torch.randn(m, d, generator=g, dtype=dtype)
    xyz = torch.randn(m, 3, generator=g, dtype=dtype) * 20
    centres = torch.randn(q, 3, generator=g, dtype=dtype) * 20
    centres[0] = float("nan")  # a query without a centre: no locality term
    out = {}
    for backend in ("torch", "cpp"):
        monkeypatch.setenv("SFT3D_CPU_KERNELS", backend)
        dec.zero_grad()
        logits = dec.predict(queries, feats, xyz, centres)
        (logits * torch.linspace(-1, 1, m, dtype=dtype)[:, None]).sum().backward()
        out[backend] = (logits.detach(), dec.locality.weight.grad.clone(), dec.mask_bias.grad.clone())
    for a, b in zip(out["torch"], out["cpp"]):
        assert ((a - b).abs().max() / a.abs().max().clamp_min(1e-30)).item() <= tol
