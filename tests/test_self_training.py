"""A second round of self-training end to end on a small simulated sequence: ``relabel`` (the trained
model online over its own training sequences) equals ``infer`` of that model there; ``retrain`` trains
stage 2 on those labels from the shared stage 1, or from the round-1 model's weights; an experiment
variant scores ``retrain``'s model (``model_stage``)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

torch = pytest.importorskip("torch")

from conftest import REPO, TRAIN_SETS, run_sft3d, sim_args  # noqa: E402

from sft3d.app.project import Options, open_pipeline  # noqa: E402
from sft3d.cli import main  # noqa: E402
from sft3d.stages.mixed_targets import kept_instances, mixed_sources, mixed_targets  # noqa: E402
from sft3d.stages.training import real_sources, with_weights_of  # noqa: E402
from sft3d.train.loop import read_checkpoint  # noqa: E402
from sft3d.train.modelfile import load_model  # noqa: E402

SETS = TRAIN_SETS + ("train.steps=6", "train.lr=1e-3")


def _invoke(root, store, *args, sets=()):
    res = CliRunner().invoke(main, [*sim_args(root, store, SETS + sets), *args])
    assert res.exit_code == 0, res.output
    return res


def _pipe(root, store, sets=()):
    return open_pipeline(Options(dataset="sim", root=str(root), store=str(store), sets=SETS + sets))


def _labels(pipe, stage):
    return [v for _, _, v in pipe.stages[stage].scan_values(pipe.artifact(stage), pipe.units(stage))]


@pytest.fixture(scope="module")
def relabelled(sim8, tmp_path_factory):
    store = tmp_path_factory.mktemp("store")
    _invoke(sim8, store, "run", "relabel", "-q")  # trains round 1 first (its upstream)
    return store


def test_relabel_is_the_models_online_labels_of_the_training_sequences(sim8, relabelled):
    pipe = _pipe(sim8, relabelled)
    assert pipe.artifact("train").is_complete() and pipe.artifact("relabel").is_complete()
    _invoke(sim8, relabelled, "infer", "--json")  # the same model, the same online rules, the same scans
    relabel, infer, link = _labels(pipe, "relabel"), _labels(_pipe(sim8, relabelled), "infer"), _labels(pipe, "link")
    assert len(relabel) == 8 and all(np.array_equal(a, b) for a, b in zip(relabel, infer))
    assert all(v.dtype == np.int32 and v.min() >= 0 for v in relabel)  # every point ground or an instance
    assert any(not np.array_equal(a, b) for a, b in zip(relabel, link))  # not the pseudo-labels
    # scored like any labels of these scans (the teacher's quality where it trains)
    ev = json.loads(_invoke(sim8, relabelled, "eval", "--pred-stage", "relabel", "--json").stdout)
    assert 0 <= ev["s_assoc_temp"] <= 1
    # its own parameters: scoring round 1 with the paper's id rule leaves the labels trained on alone
    assert _pipe(sim8, relabelled, ("infer.ids=query",)).fingerprint("relabel") == pipe.fingerprint("relabel")
    assert _pipe(sim8, relabelled, ("relabel.ids=query",)).fingerprint("retrain") != pipe.fingerprint("retrain")


def test_retrain_trains_stage_two_on_relabel_from_the_shared_stage_one(sim8, relabelled, tmp_path):
    _invoke(sim8, relabelled, "run", "retrain", "-q")
    pipe = _pipe(sim8, relabelled)
    first, second = pipe.reader("train").metrics(), pipe.reader("retrain").metrics()
    pre = pipe.reader("pretrain").metrics()
    assert second["step"] == list(range(6)) and second["stage"] == [1, 1, 1, 2, 2, 2]
    assert second["loss"][:3] == pre["loss"] == first["loss"][:3]  # stage 1 is the shared one
    # the same start, the same draws, other targets: other stage-2 losses
    assert second["loss"][3:] != first["loss"][3:]
    # its real sequences' targets are relabel's labels
    ctx = pipe.context("retrain")
    (source,) = real_sources(ctx, "relabel")
    relabel = _labels(pipe, "relabel")
    assert all(np.array_equal(source.targets(i), relabel[i]) for i in range(source.n_scans))
    summary = pipe.artifact("retrain").manifest()["summary"]
    assert summary["real_sequences"] == 1 and summary["synthetic_sequences"] >= 1
    cfg = json.loads((pipe.reader("retrain").model_dir() / "config.json").read_text())
    assert cfg["train"]["retrain"] == {"init": "pretrain", "steps": 0, "keep_pseudo_points": 0}
    # exported and run as train's model is
    out = tmp_path / "round2"
    res = _invoke(sim8, relabelled, "export", "retrain", "--out", str(out))
    assert "retrain: wrote the model (2 files)" in res.output
    assert (out / "weights.safetensors").read_bytes() == (
        pipe.reader("retrain").model_dir() / "weights.safetensors"
    ).read_bytes()
    _invoke(sim8, relabelled, "infer", "--model", str(out))


def test_retrain_from_the_round_one_model(sim8, relabelled):
    pipe = _pipe(sim8, relabelled)
    start = read_checkpoint(pipe.reader("pretrain").state_path())
    round1 = load_model(pipe.reader("train").model_dir(), "cpu").state_dict()
    state = with_weights_of(start, pipe.reader("train").model_dir(), "cpu")
    assert all(torch.equal(state["model"][k], round1[k]) for k in round1)
    assert state["step"] == start["step"] == 3 and state["rows"] == start["rows"]  # stage 1's end, else
    assert any(not torch.equal(start["model"][k], round1[k]) for k in round1)

    sets = ("retrain.init=train", "retrain.steps=2")
    _invoke(sim8, relabelled, "run", "retrain", "-q", sets=sets)
    p2 = _pipe(sim8, relabelled, sets)
    m = p2.reader("retrain").metrics()
    assert m["stage"] == [1, 1, 1, 2, 2]  # stage 1's rows, then this round's 2 stage-2 steps
    assert m["lr"][3] == pytest.approx(1e-3) and m["lr"][4] < m["lr"][3]  # stage 2's schedule again
    # the same draws and targets as the round started from stage 1, other weights: another first loss
    _invoke(sim8, relabelled, "run", "retrain", "-q")
    from_stage1 = pipe.reader("retrain").metrics()
    assert m["loss"][:3] == from_stage1["loss"][:3] and m["loss"][3] != from_stage1["loss"][3]
    assert p2.artifact("retrain").fp != pipe.artifact("retrain").fp


def test_mixed_targets_by_hand():
    """Instance 1 has 3 points in its largest scan (kept at > 2), 2 and 3 have fewer: the model's."""
    pseudo = [np.array([1, 1, 1, 2, 0, -1]), np.array([1, 1, 2, 2, 3, 0])]
    model = [np.array([5, 5, 0, 5, 7, 7]), np.array([0, 2, 2, 2, 2, 0])]
    kept = kept_instances(pseudo, 2)
    assert kept.tolist() == [False, True, False, False]
    # pseudo id 1 where it lies (ground or not under the model), else the model's ids shifted by 4
    assert mixed_targets(pseudo[0], model[0], kept).tolist() == [1, 1, 1, 9, 11, 11]
    # in the second scan instance 1 has 2 points only, and keeps its teacher and its id
    assert mixed_targets(pseudo[1], model[1], kept).tolist() == [1, 1, 6, 6, 6, 0]
    assert kept_instances(pseudo, 0).tolist() == [False, True, True, True]
    assert not kept_instances([np.array([0, -1])], 0).any()
    with pytest.raises(ValueError, match="6 pseudo-labels against 5 model labels"):
        mixed_targets(pseudo[0], model[0][:5], kept)


def test_retrain_on_mixed_targets(sim8, relabelled):
    sets = ("retrain.keep_pseudo_points=40",)
    # 0, the default, is the round on the model's labels alone: the same fingerprint as before the option
    assert _pipe(sim8, relabelled, ("retrain.keep_pseudo_points=0",)).fingerprint("retrain") == _pipe(
        sim8, relabelled
    ).fingerprint("retrain")
    _invoke(sim8, relabelled, "run", "retrain", "-q", sets=sets)
    pipe = _pipe(sim8, relabelled, sets)
    (source,) = mixed_sources(pipe.context("retrain"), 40)
    link, relabel = _labels(pipe, "link"), _labels(pipe, "relabel")
    kept = kept_instances(link, 40)
    assert kept.any() and not kept.all()  # some instances of this sequence are large, some small
    targets = [source.targets(i) for i in range(source.n_scans)]
    assert all(np.array_equal(t, mixed_targets(a, b, kept)) for t, a, b in zip(targets, link, relabel))
    assert any(not np.array_equal(t, r) for t, r in zip(targets, relabel))
    assert any(not np.array_equal(t, a) for t, a in zip(targets, link))
    # trained on them: the same stage 1 and draws as the plain round, other stage-2 losses
    _invoke(sim8, relabelled, "run", "retrain", "-q")
    plain, mixed = _pipe(sim8, relabelled).reader("retrain").metrics(), pipe.reader("retrain").metrics()
    assert mixed["loss"][:3] == plain["loss"][:3] and mixed["loss"][3:] != plain["loss"][3:]


def test_bad_retrain_values_are_one_line_errors(sim8, tmp_path):
    res = CliRunner().invoke(main, [*sim_args(sim8, tmp_path, SETS + ("retrain.init=scratch",)), "run", "retrain"])
    assert res.exit_code != 0 and "retrain.init" in res.output and "Traceback" not in res.output


@pytest.mark.slow
def test_kill_and_resume_of_the_second_round_repeats_the_uninterrupted_run(sim8, relabelled, tmp_path):
    """kill -9 inside retrain's stage 2 (from round 1's weights: the start the checkpoint replaces)."""
    sets = ("retrain.init=train", "retrain.steps=5")
    stores = [tmp_path / "killed", tmp_path / "whole"]
    for s in stores:  # round 1 and its labels, as they are: only retrain runs below
        shutil.copytree(relabelled, s, ignore=shutil.ignore_patterns("retrain"))
        assert _pipe(sim8, s, sets).artifact("relabel").is_complete()
    args = [*sim_args(sim8, stores[0], SETS + sets), "run", "retrain", "-q"]
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    proc = subprocess.Popen([sys.executable, "-m", "sft3d.cli", *args], cwd=REPO, env=env, stderr=subprocess.DEVNULL)
    pipe = _pipe(sim8, stores[0], sets)
    ckpt = pipe.artifact("retrain").work_dir("model") / "checkpoint.pt"
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 < read_checkpoint(ckpt)["step"] < 8 and not pipe.artifact("retrain").is_complete()
    for s in stores:
        res = run_sft3d(*sim_args(sim8, s, SETS + sets), "run", "retrain", "-q", timeout=300)
        assert res.returncode == 0, res.stderr
    killed, whole = (_pipe(sim8, s, sets).reader("retrain") for s in stores)
    assert killed.metrics()["loss"] == whole.metrics()["loss"]  # step for step, bit for bit
    weights = [(r.model_dir() / "weights.safetensors").read_bytes() for r in (killed, whole)]
    assert weights[0] == weights[1]


def test_every_dataset_preset_relabels_with_its_online_rules():
    """A preset's online rules (e.g. nuScenes' 5 m jump) hold for the model labelling its training
    sequences as for its inference."""
    from sft3d.data.registry import presets

    for name, p in presets().items():
        assert p.params.get("relabel", {}) == p.params.get("infer", {}), name
