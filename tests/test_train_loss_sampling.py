"""Point-sampled matching and mask losses (sft3d/train/loss_sampling.py): equal to the full loss when
every voxel is sampled, unbiased where the estimator is, the importance draw picks the least certain
voxels, and a resumed run repeats the uninterrupted one to the bit."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sft3d.train import losses as L  # noqa: E402
from sft3d.train.loss_sampling import (  # noqa: E402
    PointSampling,
    importance_points,
    sampled_mask_losses,
    uniform_points,
)


def _scan(seed: int, m: int = 60, q: int = 5, k: int = 3, dtype=torch.float64):
    """A hand-built scan: ``m`` voxels, the last 6 ignored, ``k`` disjoint instances over the rest
    (sizes 30, 14, 10), ``q`` queries' logits in [−4, 4] (instance 0 well predicted by query 1)."""
    gen = torch.Generator().manual_seed(seed)
    inst = torch.full((m,), -1, dtype=torch.long)
    inst[:30], inst[30:44], inst[44:54] = 0, 1, 2
    masks = torch.zeros(k, m, dtype=dtype)
    masks[inst[inst >= 0], torch.nonzero(inst >= 0).squeeze(1)] = 1.0
    valid = inst >= 0
    logits = (torch.rand(m, q, generator=gen, dtype=dtype) - 0.5) * 8
    logits[:30, 1] += 3.0
    tgt = L.ScanTargets(masks=masks, ids=torch.arange(k), valid=valid, centroids=torch.zeros(k, 3, dtype=dtype))
    return logits, tgt


@pytest.mark.parametrize("cls", [True, False])
@pytest.mark.parametrize("points", [54, 55, 1000])
def test_the_sampled_loss_equals_the_full_loss_when_every_voxel_is_sampled(cls, points):
    """K ≥ the 54 valid voxels: every valid voxel once, for the matching and every pair — the loss,
    its gradient and the matching are the full loss's (to 1e-6), whatever the generator draws."""
    logits, tgt = _scan(0)
    layers = [logits.clone().requires_grad_(), (logits * 0.5 + 1.0).requires_grad_()]
    disp = torch.tensor([0.0, 1.0, 4.0], dtype=torch.float64)
    full_sw = L.LossSwitches(cls=cls)
    sampled_sw = L.LossSwitches(cls=cls, sampling=PointSampling(points=points))
    full, full_terms, full_q = L.scan_loss(layers, tgt, disp, full_sw)
    samp, samp_terms, samp_q = L.scan_loss(layers, tgt, disp, sampled_sw, np.random.default_rng(7))
    assert samp.item() == pytest.approx(full.item(), abs=1e-6, rel=1e-6)
    assert samp_terms == pytest.approx(full_terms, abs=1e-6)
    assert list(samp_q) == list(full_q)
    g_full = torch.autograd.grad(full, layers)
    g_samp = torch.autograd.grad(samp, layers)
    for a, b in zip(g_full, g_samp):
        assert torch.allclose(a, b, atol=1e-6, rtol=0)


def test_a_sampled_loss_without_a_generator_is_refused():
    logits, tgt = _scan(0)
    with pytest.raises(ValueError, match="generator"):
        L.scan_loss([logits], tgt, torch.zeros(3), L.LossSwitches(sampling=PointSampling(points=10)))


def test_sampling_parameters_are_validated():
    with pytest.raises(ValueError, match="points"):
        PointSampling(points=-1)
    with pytest.raises(ValueError, match="oversample"):
        PointSampling(points=10, oversample=0.5)
    with pytest.raises(ValueError, match="importance"):
        PointSampling(points=10, importance=1.5)
    from pydantic import ValidationError

    from sft3d.stages.training import TrainParams

    with pytest.raises(ValidationError):
        TrainParams(mask_points=-1)
    with pytest.raises(ValidationError):
        TrainParams(mask_importance=2.0)


def test_the_uniform_bce_gradient_is_unbiased_and_dice_nearly():
    """A fixed pair (query 1, instance 0) on K = 12 of 54 valid voxels drawn uniformly (importance 0):
    over 4,000 draws the mean gradient of BCE (a mean over the points) is the full gradient within 4
    standard errors; Dice (a ratio of scaled sums) within 10 % of the full gradient's norm."""
    logits, tgt = _scan(1)
    logits.requires_grad_()
    valid_voxels = torch.nonzero(tgt.valid).squeeze(1)
    m = len(valid_voxels)
    qi, ki = torch.tensor([1]), torch.tensor([0])
    every = valid_voxels[None, :]
    dice_f, bce_f = sampled_mask_losses(logits, tgt.masks, qi, ki, every, m, True, 0.6, 0.1)
    ref_dice = L.matched_mask_losses(logits[tgt.valid][:, qi].T, tgt.masks[ki][:, tgt.valid], L.LossSwitches())
    assert dice_f.item() == pytest.approx(ref_dice[0].item(), rel=1e-12)
    assert bce_f.item() == pytest.approx(ref_dice[1].item(), rel=1e-12)
    g_bce_full = torch.autograd.grad(bce_f.sum(), logits, retain_graph=True)[0][:, 1]
    g_dice_full = torch.autograd.grad(dice_f.sum(), logits)[0][:, 1]
    ps = PointSampling(points=12, importance=0.0)
    rng = np.random.default_rng(0)
    g_bce, g_dice = [], []
    for _ in range(4000):
        pts = importance_points(rng, logits, qi, valid_voxels, ps)
        assert pts.shape == (1, 12)
        d, b = sampled_mask_losses(logits, tgt.masks, qi, ki, pts, m, True, 0.6, 0.1)
        g_bce.append(torch.autograd.grad(b.sum(), logits, retain_graph=True)[0][:, 1])
        g_dice.append(torch.autograd.grad(d.sum(), logits)[0][:, 1])
    gb_all, gd_all = torch.stack(g_bce), torch.stack(g_dice)
    se = gb_all.std(0) / np.sqrt(len(gb_all))
    assert ((gb_all.mean(0) - g_bce_full).abs() <= 4 * se + 1e-12).all()
    assert float((gd_all.mean(0) - g_dice_full).norm()) < 0.1 * float(g_dice_full.norm())
    assert (gb_all.mean(0)[~tgt.valid] == 0).all()  # ignored voxels are never drawn


def test_the_importance_draw_takes_the_least_certain_candidates():
    """Importance 0.75, oversample 3: of each query's 3K candidates the 0.75·K with |logit| smallest
    are taken (every taken one at most as certain as every candidate left out), the rest uniform;
    on logits where 8 voxels sit at 0 and the rest at ±9, the importance part takes those 8."""
    m, k = 200, 8
    logits = torch.full((m, 2), 9.0, dtype=torch.float64)
    logits[::2] = -9.0
    uncertain = torch.tensor([3, 17, 40, 77, 101, 150, 188, 199])
    logits[uncertain, 0] = 0.0
    logits[uncertain + 0, 1] = 9.0
    valid_voxels = torch.arange(m)
    ps = PointSampling(points=k, oversample=25.0, importance=1.0)  # 200 candidates, K = 8 most uncertain
    hit = 0
    for seed in range(20):
        pts = importance_points(np.random.default_rng(seed), logits, torch.tensor([0]), valid_voxels, ps)
        hit += len(set(pts[0].tolist()) & set(uncertain.tolist()))
        # whichever candidates were drawn: the taken ones are the least certain among them
        rng = np.random.default_rng(seed)
        cand = valid_voxels[torch.as_tensor(rng.integers(0, m, size=(1, 200)))]
        taken = set(pts[0].tolist())
        left = [int(c) for c in cand[0] if int(c) not in taken]
        if left:
            assert logits[pts[0], 0].abs().max() <= logits[torch.tensor(left), 0].abs().min()
    assert hit / (20 * 8) > 0.55  # each uncertain voxel is among 200 candidates with p ≈ 0.63
    # the split between importance and uniform points, and ignored voxels never drawn
    ps = PointSampling(points=k, oversample=3.0, importance=0.75)
    valid_voxels = torch.arange(0, m, 2)
    pts = importance_points(np.random.default_rng(0), logits, torch.tensor([0, 1]), valid_voxels, ps)
    assert pts.shape == (2, k) and bool((pts % 2 == 0).all())
    u = uniform_points(np.random.default_rng(0), valid_voxels, 30)
    assert len(set(u.tolist())) == 30 and bool((u[1:] > u[:-1]).all()) and bool((u % 2 == 0).all())
    assert torch.equal(uniform_points(np.random.default_rng(0), valid_voxels, 500), valid_voxels)


def test_a_run_with_sampled_losses_resumes_to_the_bit(tmp_path):
    """Stage 1 and stage 2 steps with sampled losses: the losses are not the full loss's, the same
    seed repeats them, and a run stopped after 2 steps and resumed from its checkpoint repeats the
    uninterrupted run's losses and weights exactly."""
    from test_train_losses import _toy_scans

    from sft3d.train.data import CallableSource
    from sft3d.train.loop import TrainConfig, Trainer
    from sft3d.train.model import MODEL_PRESETS, with_decoder_style

    scans = _toy_scans(3)
    src = CallableSource("toy", 3, lambda i: scans[i][0], lambda i: scans[i][1], lambda i: np.eye(4))
    model = with_decoder_style(MODEL_PRESETS["tiny"], "local")
    sampled = L.LossSwitches(sampling=PointSampling(points=256))
    cfg = TrainConfig(model=model, steps=4, stage1_fraction=0.5, min_voxels=0, checkpoint_every=2, losses=sampled)
    whole = Trainer(cfg, [src], [], tmp_path / "whole").run()
    again = Trainer(cfg, [src], [], tmp_path / "again").run()
    assert whole["loss"] == again["loss"]
    full_cfg = TrainConfig(model=model, steps=4, stage1_fraction=0.5, min_voxels=0, checkpoint_every=2)
    full = Trainer(full_cfg, [src], [], tmp_path / "full").run()
    assert full["loss"][0] != whole["loss"][0]
    assert full_cfg.digest() != cfg.digest()
    part = Trainer(cfg, [src], [], tmp_path / "part")
    part.run(until=2)
    resumed = Trainer(cfg, [src], [], tmp_path / "part")
    rows = resumed.run()
    assert rows["loss"] == whole["loss"]
    a = Trainer(cfg, [src], [], tmp_path / "whole")
    assert a.load_checkpoint()
    for (name, w1), w2 in zip(a.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(w1, w2), name


def test_the_full_loss_keeps_the_digest_and_fingerprint_it_had():
    """K = 0 (the default): the training digest and the stage fingerprints have no trace of the
    sampling fields, so checkpoints and artifacts made before them stay current."""
    from sft3d.pipeline.runner import fingerprinted_params
    from sft3d.stages.training import TrainParams, train_config

    fp = fingerprinted_params(TrainParams())
    assert not {"mask_points", "mask_oversample", "mask_importance"} & set(fp)
    assert fingerprinted_params(TrainParams(mask_points=2048))["mask_points"] == 2048
    cfg = train_config(TrainParams())
    assert cfg.losses.sampling.full
    # the digests of HEAD 3ad573e, before the sampling fields existed (default tiny; paper at seed 3)
    assert cfg.digest() == "cc4b14d99037af33084f2ee9d7b9b65e61b923e88e40271b8b3177d513716535"
    paper = train_config(TrainParams(preset="paper", seed=3))
    assert paper.digest() == "70623866a161c32c19d0984d375203c1b2b38079e1eed0392a7d0bc3844d4620"
    assert cfg.digest() != train_config(TrainParams(mask_points=5)).digest()
