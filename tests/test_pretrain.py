"""Stage 1 as its own artifact (``pretrain``): shared between training variants that differ only in
stage-2 parameters, new when a stage-1 parameter changes, and — split or not — the same training to
the bit as one uninterrupted run over both stages. Real training steps on a small simulated sequence."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

torch = pytest.importorskip("torch")

from conftest import TRAIN_SETS  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from sft3d.app.project import Options, open_pipeline  # noqa: E402
from sft3d.cli import main  # noqa: E402

SETS = TRAIN_SETS + ("train.steps=6",)


def pipeline(root, store, *sets):
    return open_pipeline(Options(dataset="sim", root=str(root), store=str(store), sets=SETS + sets))


def test_pretrain_derives_exactly_stage_1s_parameters_and_cannot_be_set(sim8, tmp_path):
    base = pipeline(sim8, tmp_path)
    p = base.params["pretrain"]
    assert p.steps == 3 and p.seed == 0 and p.preset == "tiny"
    stage2_only = ("train.consistency=false", "train.fts_max_gap=2", "train.pcss=false", "train.track_match=true")
    for s in stage2_only:
        other = pipeline(sim8, tmp_path, s)
        assert other.fingerprint("pretrain") == base.fingerprint("pretrain"), s
        assert other.fingerprint("train") != base.fingerprint("train"), s
    stage1 = ("train.lr=2e-3", "train.seed=1", "train.stage1_fraction=0.4", "train.cls=false", "train.min_voxels=5")
    for s in (*stage1, "train.backbone=tiny-deep"):
        assert pipeline(sim8, tmp_path, s).fingerprint("pretrain") != base.fingerprint("pretrain"), s
    r = CliRunner().invoke(main, ["status", "--dataset", "sim", "--root", str(sim8), "--set", "pretrain.lr=1"])
    assert r.exit_code == 2 and "pretrain's parameters are train's (e.g. --set train.lr=…, or [train])" in r.output


def test_a_deeper_backbone_trains_saves_and_segments_and_the_preset_keeps_old_fingerprints(sim8, tmp_path):
    """``train.backbone``: at "preset" (and "tiny", the tiny preset's own U-Net, the same model) the
    runs made before it existed keep their fingerprints; "tiny-deep" trains both stages, and its model
    file loads back as the five-level U-Net and segments a sequence online."""
    from sft3d.pipeline.runner import fingerprinted_params
    from sft3d.stages.pretrain import PretrainParams
    from sft3d.stages.training import TrainParams, train_config
    from sft3d.train.modelfile import load_model
    from sft3d.train.online import segment_sequence
    from sft3d.train.unet import TINY, TINY_DEEP

    for params in (TrainParams(), PretrainParams.derive(TrainParams())):
        assert "backbone" not in fingerprinted_params(params)
    assert train_config(TrainParams(backbone="tiny")).model == train_config(TrainParams()).model
    assert train_config(TrainParams()).model.unet == TINY
    deep = pipeline(sim8, tmp_path, "train.backbone=tiny-deep")
    assert fingerprinted_params(deep.params["pretrain"])["backbone"] == "tiny-deep"
    outcome = deep.run("train")
    assert outcome["pretrain"] == "ran" and outcome["train"] == "ran"
    assert deep.reader("train").metrics()["stage"] == [1, 1, 1, 2, 2, 2]
    model = load_model(deep.reader("train").model_dir())
    assert model.cfg.unet == TINY_DEEP and model.backbone.out_channels[16] == 96
    seq = deep.dataset.open().sequence("00")
    scans = [(seq.points(s), seq.pose(s)) for s in seq.scan_ids[:3]]
    labels = list(segment_sequence(model, scans, 10.0))
    assert [len(x) for x in labels] == [len(p) for p, _ in scans]
    assert all(len(np.unique(x)) > 1 for x in labels)


def test_variants_share_stage_1_and_split_training_equals_one_uninterrupted_run(sim8, tmp_path):
    from sft3d.stages.training import real_sources, synthetic_sources, train_config
    from sft3d.train.loop import Trainer, read_checkpoint

    store = tmp_path / "store"
    a = pipeline(sim8, store)
    assert a.run("train")["pretrain"] == "ran"
    b = pipeline(sim8, store, "train.consistency=false")
    outcome = b.run("train")
    assert outcome["pretrain"] == "fresh" and outcome["train"] == "ran"  # the second finds it cached
    assert len(b.store.artifacts("pretrain")) == 1
    # both stage 2s started from the same stage-1 state: their first three rows are the same rows
    ra, rb = a.reader("train").metrics(), b.reader("train").metrics()
    assert ra["loss"][:3] == rb["loss"][:3] and ra["stage"] == [1, 1, 1, 2, 2, 2]
    assert ra["loss"][3:] != rb["loss"][3:]
    start = read_checkpoint(a.reader("pretrain").state_path())
    assert start["step"] == 3 and start["rows"]["loss"] == ra["loss"][:3]

    # one Trainer over both stages, as before stage 1 was its own stage: the same losses and weights
    ctx = a.context("train")
    cfg = train_config(a.params["train"])
    whole = Trainer(cfg, real_sources(ctx), synthetic_sources(ctx), tmp_path / "whole")
    rows = whole.run()
    assert rows["loss"] == ra["loss"]
    weights = load_file(str(a.reader("train").model_dir() / "weights.safetensors"))
    for k, v in whole.model.state_dict().items():
        assert np.array_equal(v.numpy(), weights[k].numpy()), k

    # a stage-1 parameter makes a new pretrain artifact
    c = pipeline(sim8, store, "train.lr=2e-3")
    assert c.run("train")["pretrain"] == "ran" and len(c.store.artifacts("pretrain")) == 2


def test_export_infer_and_eval_act_on_what_train_and_infer_just_built(sim8, tmp_path):
    """After `sft3d train --set …`, `export train` and `infer` without the same --set act on that model
    (saying so); after `infer --model M`, `eval --pred-stage infer` scores those labels."""
    store = tmp_path / "store"
    base = ["--dataset", "sim", "--root", str(sim8), "--store", str(store)]
    sets = [a for s in (*SETS, "train.consistency=false") for a in ("--set", s)]
    runner = CliRunner()
    r = runner.invoke(main, [*base, *sets, "train"])
    assert r.exit_code == 0, r.output
    model = tmp_path / "model"
    r = runner.invoke(main, [*base, "export", "train", "--out", str(model)])
    assert r.exit_code == 0, r.output
    assert "note: train: the artifact of your last run (--set aggregate.window=4" in r.output
    trained = pipeline(sim8, store, "train.consistency=false").reader("train").model_dir()
    assert (model / "weights.safetensors").read_bytes() == (trained / "weights.safetensors").read_bytes()
    r = runner.invoke(main, [*base, "infer", "--json"])
    assert r.exit_code == 0, r.output
    assert "note: infer: the model of your last run" in r.output
    other = tmp_path / "other-store"
    r = runner.invoke(
        main, ["--dataset", "sim", "--root", str(sim8), "--store", str(other), "infer", "--model", str(model)]
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        main,
        ["--dataset", "sim", "--root", str(sim8), "--store", str(other), "eval", "--pred-stage", "infer", "--json"],
    )
    assert r.exit_code == 0, r.output
    assert "note: infer: the artifact of your last run (--set infer.model=" in r.output
