"""The train and infer stages end to end on a small simulated sequence: real training steps, kill -9 and
resume, online causality, export → infer --model, bad checkpoints and models, gc keeping the working
folder."""

from __future__ import annotations

import json
import os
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
from sft3d.train.loop import read_checkpoint, write_checkpoint  # noqa: E402

SETS = TRAIN_SETS + ("train.steps=6", "train.lr=1e-3")
LOSS_COLUMNS = ("step", "stage", "loss", "dice", "bce", "consistency", "instances", "lr")


def _args(root, store, *sets):
    return sim_args(root, store, SETS + sets)


@pytest.fixture(scope="module")
def trained(sim8, tmp_path_factory):
    """An uninterrupted run: the reference for resume, and the model for inference tests."""
    store = tmp_path_factory.mktemp("store")
    # a process of its own, like the killed and resumed runs it is compared with (same threads)
    res = run_sft3d(*_args(sim8, store), "train", "--json", timeout=400)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    pipe = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=SETS))
    return pipe, summary


def _metrics(pipe):
    t = pipe.reader("train").metrics()
    return {k: t[k] for k in LOSS_COLUMNS}


def test_train_writes_model_metrics_and_plot(trained):
    pipe, summary = trained
    unit = pipe.artifact("train").unit_dir("model")
    assert summary["steps"] == 6
    m = _metrics(pipe)
    assert m["step"] == list(range(6)) and m["stage"] == [1, 1, 1, 2, 2, 2]
    assert all(np.isfinite(m["loss"])) and min(m["instances"]) > 0
    assert m["consistency"][3:] != [0.0, 0.0, 0.0]  # pairs share instances: the KL term is active
    # cosine per stage: full lr at each stage's first step, falling within the stage
    assert m["lr"][0] == pytest.approx(1e-3) and m["lr"][3] == pytest.approx(1e-3)
    assert m["lr"][1] < m["lr"][0] and m["lr"][4] < m["lr"][3]
    assert (unit / "model" / "weights.safetensors").stat().st_size > 100_000
    cfg = json.loads((unit / "model" / "config.json").read_text())
    assert cfg["model"]["voxel"] == 0.3 and cfg["train"]["steps"] == 6
    from PIL import Image

    img = np.asarray(Image.open(unit / "loss.png").convert("L"))
    assert img.shape[0] > 100 and img.std() > 5  # a drawn curve, not a blank canvas
    # the checkpoint stays in the working folder and gc does not touch it
    work = pipe.artifact("train").work_dir("model") / "checkpoint.pt"
    assert work.is_file()
    pipe.gc(dry_run=False)
    assert work.is_file()


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["pretrain", "train"])
def test_kill_and_resume_repeats_the_uninterrupted_run(trained, sim8, tmp_path, stage):
    """kill -9 inside stage 1 (the pretrain stage, first checkpoint at step 2) or stage 2 (step 4)."""
    pipe_ref, _ = trained
    store = tmp_path / "store"
    args = [sys.executable, "-m", "sft3d.cli", *_args(sim8, store), "train"]
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pipe = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=SETS))
    ckpt = pipe.artifact(stage).path / "model.work" / "checkpoint.pt"
    deadline = time.time() + 400
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = read_checkpoint(ckpt)["step"]
    assert (0 < killed_at < 3 if stage == "pretrain" else 3 < killed_at < 6) and not pipe.artifact(stage).is_complete()
    res = run_sft3d(*_args(sim8, store), "train", timeout=400)
    assert res.returncode == 0, res.stderr
    assert _metrics(pipe) == _metrics(pipe_ref)  # same losses, step for step, bit for bit
    a = (pipe.reader("train").model_dir() / "weights.safetensors").read_bytes()
    b = (pipe_ref.reader("train").model_dir() / "weights.safetensors").read_bytes()
    assert a == b


def test_bad_checkpoint_and_config_mismatch_are_one_line_errors(sim8, tmp_path):
    store = tmp_path / "store"
    pipe = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=SETS))
    pipe.run("synth")
    ckpt = pipe.artifact("train").work_dir("model") / "checkpoint.pt"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    ckpt.write_bytes(b"not a checkpoint")
    res = CliRunner().invoke(main, [*_args(sim8, store), "train"])
    assert res.exit_code == 2
    assert (
        res.output.strip().splitlines()[-1]
        == f"error: {ckpt}: not an sft3d checkpoint (no digest header); delete it to start over"
    )
    write_checkpoint(ckpt, {"config_digest": "other", "step": 1})
    res = CliRunner().invoke(main, [*_args(sim8, store), "train"])
    assert res.exit_code == 2
    assert "checkpoint was written for another training configuration" in res.output
    assert "Traceback" not in res.output
    assert not pipe.artifact("train").is_complete()


def test_infer_online_export_and_eval(trained, sim8, tmp_path):
    pipe, summary = trained
    res = CliRunner().invoke(main, [*_args(sim8, pipe.store.root), "infer", "--json"])
    assert res.exit_code == 0, res.output
    inf = json.loads(res.stdout)
    assert inf["n_scans"] == 8 and inf["n_ids"] >= 1
    # every point labelled: ground 0 or an id, never −1; stable schema with link
    p2 = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(pipe.store.root), sets=SETS))
    values = list(p2.stages["infer"].scan_values(p2.artifact("infer"), p2.units("infer")))
    assert len(values) == 8 and all(v.dtype == np.int32 and v.min() >= 0 for _, _, v in values)
    # ground is the query most frequent on the first scan: no id has more points there
    first = values[0][2]
    assert (first == 0).sum() >= np.bincount(first[first > 0]).max(initial=0)
    # eval of the stage equals what infer reported
    ev = CliRunner().invoke(main, [*_args(sim8, pipe.store.root), "eval", "--pred-stage", "infer", "--json"])
    assert json.loads(ev.stdout)["s_assoc_temp"] == inf["scores"]["s_assoc_temp"]
    # export → infer --model on another store: the same model digest, the same labels
    out = tmp_path / "model"
    res = CliRunner().invoke(main, [*_args(sim8, pipe.store.root), "export", "train", "--out", str(out)])
    assert res.exit_code == 0 and (out / "weights.safetensors").is_file()
    store2 = tmp_path / "store2"
    res = CliRunner().invoke(main, [*_args(sim8, store2), "infer", "--model", str(out), "--json"])
    assert res.exit_code == 0, res.output
    p3 = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store2), sets=SETS + (f"infer.model={out}",)))
    assert p3.fingerprint("infer") == p2.fingerprint("infer")
    other = list(p3.stages["infer"].scan_values(p3.artifact("infer"), p3.units("infer")))
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(values, other))

    # the paper's id rule (a query keeps its id), and links without splitting or joining: split, the
    # segments are the query rule's cut into connected parts; linking alone only renames the query
    # rule's; the default then joins some of the split segments (unions only)
    def labels_with(*sets):
        res = CliRunner().invoke(
            main, [*_args(sim8, pipe.store.root), "infer", *[a for x in sets for a in ("--set", x)]]
        )
        assert res.exit_code == 0, res.output
        p = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(pipe.store.root), sets=SETS + sets))
        return [v for _, _, v in p.stages["infer"].scan_values(p.artifact("infer"), p.units("infer"))]

    by_query = labels_with("infer.ids=query")
    unsplit = labels_with("infer.split=0", "infer.link_join=0")
    split = labels_with("infer.link_join=0")
    for a, b, c, d in zip(by_query, unsplit, split, (v for _, _, v in values)):
        assert np.array_equal(a == 0, b == 0) and np.array_equal(a == 0, c == 0) and np.array_equal(a == 0, d == 0)
        assert len(np.unique(np.stack([a, b], 1), axis=0)) == len(np.unique(a)) == len(np.unique(b))
        assert len(np.unique(np.stack([a, c], 1), axis=0)) == len(np.unique(c)) >= len(np.unique(a))
        assert len(np.unique(np.stack([c, d], 1), axis=0)) == len(np.unique(c)) >= len(np.unique(d))
    assert sum(len(np.unique(c)) for c in split) > sum(len(np.unique(a)) for a in by_query)
    bad = CliRunner().invoke(main, [*_args(sim8, pipe.store.root), "infer", "--set", "infer.ids=nearest"])
    assert bad.exit_code != 0 and "infer.ids" in bad.output, bad.output


def _unit_model():
    """A fresh model with UNIT's learned queries (the decoder style "hop" is defined for)."""
    from sft3d.train.model import MODEL_PRESETS, build_model, with_decoder_style

    torch.manual_seed(0)
    return build_model(with_decoder_style(MODEL_PRESETS["tiny"], "unit")).eval()


@pytest.mark.parametrize(
    "carry,ids,merge,join",
    [
        ("chain", "query", 0.0, 0.0),
        ("hop", "query", 0.0, 0.0),
        ("chain", "link", 0.0, 0.0),
        ("chain", "link", 0.5, 0.0),
        ("chain", "link", 0.5, 0.5),
    ],
)
def test_online_causality(trained, sim8, carry, ids, merge, join):
    """Changing the scans after t leaves every label of scans ≤ t unchanged (the trained tiny model
    for "chain", a learned-query model for "hop"; ids by query or linked scan to scan; queries that
    claim each other merged or not; segments on one previous id joined or not)."""
    from sft3d.ops.tracking import OnlineOptions
    from sft3d.train.modelfile import load_model
    from sft3d.train.online import segment_sequence

    pipe, _ = trained
    model = load_model(pipe.reader("train").model_dir()) if carry == "chain" else _unit_model()
    seq = pipe.dataset.open().sequence("00")
    scans = [(seq.points(s), seq.pose(s)) for s in seq.scan_ids]
    split = 1.0 if ids == "link" else 0.0  # masks split into their connected parts, linked
    opts = OnlineOptions(jump=10.0, carry=carry, ids=ids, split=split, merge=merge, join=join)
    a = list(segment_sequence(model, scans, opts))
    rng = np.random.default_rng(0)
    t = 3
    changed = scans[: t + 1] + [
        (np.asarray(p[rng.permutation(len(p))][: len(p) // 2]), pose) for p, pose in scans[t + 1 :]
    ]
    b = list(segment_sequence(model, changed, opts))
    for i in range(t + 1):
        assert np.array_equal(a[i], b[i])
    assert any(len(a[i]) != len(b[i]) for i in range(t + 1, len(scans)))


def test_merge_only_joins_segments(trained):
    """Ids linked (each id one segment of a scan): merged, every scan has at most as many segments,
    each a union of unmerged ones (every unmerged segment inside one merged segment); with the
    paper's id rule, merge changes nothing (like split, it is sft3d's rule's)."""
    from sft3d.ops.tracking import OnlineOptions
    from sft3d.train.modelfile import load_model
    from sft3d.train.online import segment_sequence

    pipe, _ = trained
    model = load_model(pipe.reader("train").model_dir())
    seq = pipe.dataset.open().sequence("00")
    scans = [(seq.points(s), seq.pose(s)) for s in seq.scan_ids]
    plain = list(segment_sequence(model, scans, OnlineOptions(merge=0.0, join=0.0)))
    # the fixture's model trained a few steps: its masks claim little of each other's segments
    merged = list(segment_sequence(model, scans, OnlineOptions(merge=0.05, join=0.0)))
    fewer = 0
    for p, m in zip(plain, merged):
        assert len(np.unique(m)) <= len(np.unique(p))
        fewer += len(np.unique(m)) < len(np.unique(p))
        pairs = np.unique(np.stack([p, m], 1), axis=0)
        assert len(np.unique(pairs[:, 0])) == len(pairs)  # each unmerged segment in one merged segment
    assert fewer > 0  # the trained model's queries do claim each other somewhere
    by_query = [list(segment_sequence(model, scans, OnlineOptions(ids="query", merge=m))) for m in (0.0, 0.05)]
    assert all(np.array_equal(a, b) for a, b in zip(*by_query))


def test_hop_and_chain_hand_over(trained):
    """Scans 0 and 1 see the same queries either way (learned, then scan 0's from the learned ones);
    from scan 2 on, "chain" feeds scan 1's carried output and "hop" scan 1's output from the learned
    queries, so the labels may differ."""
    import torch

    from sft3d.ops.tracking import OnlineOptions
    from sft3d.train.data import make_input
    from sft3d.train.online import segment_sequence

    pipe, _ = trained
    model = _unit_model()
    seq = pipe.dataset.open().sequence("00")
    scans = [(seq.points(s), seq.pose(s)) for s in seq.scan_ids[:4]]
    chain = list(segment_sequence(model, scans, OnlineOptions(carry="chain", ids="query")))
    hop = list(segment_sequence(model, scans, OnlineOptions(carry="hop", ids="query")))
    assert np.array_equal(chain[0], hop[0]) and np.array_equal(chain[1], hop[1])
    # hop on scan 2 is exactly the pair (scan 1 from the learned queries → scan 2)
    with torch.no_grad():
        vb1 = model.batch([make_input(*scans[1])], torch.device("cpu"))
        q1 = model.carry(model(vb1)[0].queries, scans[1][1], scans[2][1])
        vb2 = model.batch([make_input(*scans[2])], torch.device("cpu"))
        logits = model(vb2, [q1])[0].layers[-1]
    pq = logits.argmax(1)[vb2.point_to_voxel[0]].numpy()
    # same partition of the points into queries (ids are renumbered by the tracker)
    pairs = np.unique(np.stack([pq, hop[2]], 1), axis=0)
    assert len(pairs) == len(np.unique(pq)) == len(np.unique(hop[2]))


def test_hop_needs_learned_queries(trained):
    """With FPS-seeded queries a slot means another place on every scan: "hop" would renumber every
    object on every scan, so it is refused in one line."""
    from sft3d.ops.tracking import OnlineOptions
    from sft3d.train.modelfile import load_model
    from sft3d.train.online import segment_sequence

    pipe, _ = trained
    model = load_model(pipe.reader("train").model_dir())
    with pytest.raises(ValueError, match="carry 'hop' needs learned queries"):
        next(segment_sequence(model, [], OnlineOptions(carry="hop")))


def test_infer_without_model_and_with_a_bad_model(sim8, tmp_path):
    res = CliRunner().invoke(main, [*_args(sim8, tmp_path / "s"), "infer"])
    assert res.exit_code != 0
    assert (
        res.output.strip()
        == "error: no trained model: run `sft3d train` first (same store and data) or give --model DIR"
    )
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text("{ not json")
    (bad / "weights.safetensors").write_bytes(b"x")
    res = CliRunner().invoke(main, [*_args(sim8, tmp_path / "s"), "infer", "--model", str(bad)])
    assert res.exit_code == 2
    assert res.output.strip().startswith(f"error: {bad / 'config.json'}: not valid JSON")


@pytest.mark.slow
def test_ctrl_c_saves_a_checkpoint_and_exits_cleanly(sim8, tmp_path):
    store = tmp_path / "store"
    pipe = open_pipeline(
        Options(dataset="sim", root=str(sim8), store=str(store), sets=SETS + ("train.checkpoint_every=100",))
    )
    pipe.run("synth")
    pipe.run("pretrain")  # upstream first (stage 1 too), so that the interrupt lands in stage 2
    args = [sys.executable, "-m", "sft3d.cli", *_args(sim8, store, "train.checkpoint_every=100"), "train"]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:  # wait for the first training step, so that the interrupt lands in training
        seen.append(line)
        if "] train: step" in line:
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    err = "".join(seen) + err
    assert proc.returncode == 130, (out, err)
    assert err.strip().splitlines()[-1].startswith("interrupted")
    assert "Traceback" not in err
    ckpt = pipe.artifact("train").work_dir("model") / "checkpoint.pt"
    state = read_checkpoint(ckpt)  # saved on the interrupt (checkpoint_every is 100)
    assert 3 < state["step"] < 6  # stage 2's steps (stage 1's three are the pretrain stage's)
    assert not pipe.artifact("train").is_complete()
