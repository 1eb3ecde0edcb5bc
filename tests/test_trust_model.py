"""Trusting trained models, attacked as a hostile user would (issue "trust the store, part two"):
damaged, truncated, edited, mismatched and non-finite model files; damaged checkpoints; SIGTERM
during training; a full disk while checkpointing or exporting; training that diverges; inputs that
would fail only after the upstream stages ran. Real training steps on a small simulated sequence."""

from __future__ import annotations

import hashlib
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

torch = pytest.importorskip("torch")

from conftest import REPO, TRAIN_SETS, sim_args  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

from sft3d.app.project import Options, open_pipeline  # noqa: E402
from sft3d.cli import main  # noqa: E402
from sft3d.sim.writer import simulate  # noqa: E402
from sft3d.train.loop import read_checkpoint  # noqa: E402

SETS = TRAIN_SETS + ("train.steps=4",)


def _args(root, store, *sets):
    return sim_args(root, store, SETS + sets)


def cli(*args, expect=0):
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert r.exit_code == expect, (r.output, r.exception)
    assert "Traceback" not in r.output
    return r


def sft3d(*args, limit_file_bytes: int | None = None, timeout: float = 400) -> subprocess.CompletedProcess:
    """The console entry point in a process of its own (optionally under ``ulimit -f``)."""

    def limit():  # pragma: no cover - runs in the child
        if limit_file_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_file_bytes, limit_file_bytes))

    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    return subprocess.run(
        [sys.executable, "-m", "sft3d.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=timeout,
        preexec_fn=limit,
    )


@pytest.fixture(scope="module")
def trained_store(sim8, tmp_path_factory):
    """A store with a trained model (4 steps) and the pseudo-labels under it; copied by each test."""
    store = tmp_path_factory.mktemp("trusted") / "store"
    r = cli(*_args(sim8, store), "train")
    assert re.search(r"stage 1 \(2 steps\) loss [\d.]+ → [\d.]+; stage 2 \(2 steps\) loss", r.output), r.output
    return store


@pytest.fixture
def store(trained_store, tmp_path):
    s = tmp_path / "store"
    shutil.copytree(trained_store, s)
    return s


def model_dir(sim8, store) -> Path:
    return (
        open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=SETS)).reader("train").model_dir()
    )


def flip_byte(path: Path, offset: int | None = None) -> None:
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if offset is None else offset
    data[i] ^= 0x01
    path.write_bytes(bytes(data))


def resign(folder: Path, **model_changes) -> None:
    """What a determined user could do by hand: edit config.json's model section and recompute both
    digests, so that only the checks on the weights themselves stand in the way."""
    doc = json.loads((folder / "config.json").read_text())
    for key, value in model_changes.items():
        section, name = key.split("__")
        doc["model"][section][name] = value
    text = json.dumps({"model": doc["model"], "train": doc["train"]}, sort_keys=True, separators=(",", ":"))
    doc["digest"] = hashlib.sha256(text.encode()).hexdigest()
    w = (folder / "weights.safetensors").read_bytes()
    doc["weights"] = {"sha256": hashlib.sha256(w).hexdigest(), "bytes": len(w)}
    (folder / "config.json").write_text(json.dumps(doc))


# --- 2. damaged model files -------------------------------------------------------------------------
def test_a_flipped_byte_in_the_stores_weights_stops_infer_export_and_inspect(sim8, store, tmp_path):
    weights = model_dir(sim8, store) / "weights.safetensors"
    flip_byte(weights)
    for command in (["infer"], ["export", "train", "--out", tmp_path / "m"], ["inspect", "train"]):
        r = cli(*_args(sim8, store), *command, expect=3)
        (line,) = r.output.strip().splitlines()
        assert line.startswith(f"error: {weights}: ") and "differs from what was written" in line, line
    assert not (tmp_path / "m").exists()
    # train itself does not report success over damaged weights
    r = cli(*_args(sim8, store), "train", expect=3)
    assert "weights.safetensors" in r.output and "--redo-unit model" in r.output


def test_truncated_weights_are_never_exported_and_train_says_so(sim8, store, tmp_path):
    weights = model_dir(sim8, store) / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    r = cli(*_args(sim8, store), "status")
    assert re.search(r"train\W+CORRUPT", r.output), r.output
    r = cli(*_args(sim8, store), "export", "train", "--out", tmp_path / "m", expect=3)
    assert f"{weights}: damaged: has 1000 bytes" in r.output and not (tmp_path / "m").exists()
    r = cli(*_args(sim8, store), "train", expect=3)
    assert str(weights) in r.output and "sft3d run train --redo-unit model" in r.output


def test_a_flipped_byte_in_the_checkpoint_is_refused_on_resume(sim8, store):
    pipe = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=SETS))
    ckpt = pipe.artifact("train").work_dir("model") / "checkpoint.pt"
    assert read_checkpoint(ckpt)["step"] == 4
    flip_byte(ckpt, offset=ckpt.stat().st_size - 5000)  # inside the weights' payload
    r = cli(*_args(sim8, store), "run", "train", "--redo-unit", "model", expect=2)
    assert r.output.strip().splitlines()[-1] == (
        f"error: {ckpt}: damaged checkpoint (its digest does not match its bytes); delete it to start over"
    )
    assert not pipe.artifact("train").is_complete()


def test_an_exported_model_carries_its_digest_and_refuses_every_tampering(sim8, store, tmp_path):
    good = tmp_path / "good"
    cli(*_args(sim8, store), "export", "train", "--out", good)
    doc = json.loads((good / "config.json").read_text())
    w = (good / "weights.safetensors").read_bytes()
    assert doc["weights"] == {"sha256": hashlib.sha256(w).hexdigest(), "bytes": len(w)}
    umask = os.umask(0)
    os.umask(umask)
    for f in ("weights.safetensors", "config.json"):
        assert (good / f).stat().st_mode & 0o777 == 0o666 & ~umask  # not 0600
        assert (model_dir(sim8, store) / f).stat().st_mode & 0o777 == 0o666 & ~umask

    def attacked(name, damage):
        folder = tmp_path / name
        shutil.copytree(good, folder)
        damage(folder)
        r = cli(*_args(sim8, tmp_path / f"s-{name}"), "infer", "--model", folder, expect=2)
        (line,) = r.output.strip().splitlines()
        return line

    line = attacked("flipped", lambda f: flip_byte(f / "weights.safetensors"))
    assert "weights.safetensors: damaged: differs from what was written" in line

    def nan_weights(f):
        state = load_file(str(f / "weights.safetensors"))
        save_file(
            {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in state.items()},
            str(f / "weights.safetensors"),
        )

    assert "sha256 mismatch" in attacked("nan", nan_weights)
    assert "weights hold NaN or infinite values" in attacked("nan-resigned", lambda f: (nan_weights(f), resign(f)))

    def voxel(f):
        doc = json.loads((f / "config.json").read_text())
        doc["model"]["voxel"] = 0.15
        (f / "config.json").write_text(json.dumps(doc))

    assert "config.json: edited since it was written" in attacked("voxel", voxel)
    line = attacked("queries", lambda f: resign(f, decoder__n_queries=50))
    assert "weights do not fit the configuration" in line and "(100" in line and "(50" in line

    def extra_field(f):
        doc = json.loads((f / "config.json").read_text())
        doc["note"] = "mine"
        (f / "config.json").write_text(json.dumps(doc))

    assert "config.json: not a model configuration: note: Extra inputs are not permitted" in attacked(
        "extra", extra_field
    )

    def other_preset(f):  # the paper-sized model's weights beside the tiny one's configuration
        from sft3d.train.model import MODEL_PRESETS, build_model

        big = build_model(MODEL_PRESETS["paper"])
        save_file({k: v.contiguous() for k, v in big.state_dict().items()}, str(f / "weights.safetensors"))
        resign(f)

    assert "weights do not fit the configuration" in attacked("paper", other_preset)


def test_export_refuses_an_existing_model_folder_and_a_full_disk_leaves_no_partial_file(sim8, store, tmp_path):
    out = tmp_path / "m"
    cli(*_args(sim8, store), "export", "train", "--out", out)
    r = cli(*_args(sim8, store), "export", "train", "--out", out, expect=2)
    assert "already holds a model; choose another --out or pass --force" in r.output
    cli(*_args(sim8, store), "export", "train", "--out", out, "--force")
    full = tmp_path / "full"
    r = sft3d(*_args(sim8, store), "export", "train", "--out", full, limit_file_bytes=1 << 20)  # ulimit -f 1 MB
    assert r.returncode == 4, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: ") and "Traceback" not in r.stderr
    assert not full.exists() or not list(full.iterdir())  # nothing partial, no .tmp left


# --- 3. SIGTERM ------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_during_training_saves_a_checkpoint_and_exits_143(sim8, trained_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(trained_store, store)
    shutil.rmtree(store / "train")  # the pseudo-labels stay: the signal lands in training
    sets = ("train.checkpoint_every=100", "train.steps=40")
    args = [sys.executable, "-m", "sft3d.cli", *_args(sim8, store, *sets), "train"]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:  # stage 1 (the pretrain stage) is training too: the signal lands there
        seen.append(line)
        if "] pretrain: step" in line:
            break
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    err = "".join(seen) + err
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1].startswith("terminated (SIGTERM)") and "Traceback" not in err
    pipe = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=SETS + sets))
    state = read_checkpoint(pipe.artifact("pretrain").work_dir("model") / "checkpoint.pt")
    assert 1 <= state["step"] < 20  # saved on the signal (checkpoint_every is 100; stage 1 has 20 steps)
    r = sft3d(*_args(sim8, store, *sets, "train.steps=" + str(state["step"] + 1)), "train")
    assert r.returncode == 0, r.stderr  # another step count is another configuration: trains afresh


# --- 4. one line where a traceback was -------------------------------------------------------------
def test_a_full_disk_while_checkpointing_is_one_line_exit_4_and_no_leftover(sim8, trained_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(trained_store, store)
    shutil.rmtree(store / "train")
    r = sft3d(*_args(sim8, store), "train", limit_file_bytes=4 << 20)  # a checkpoint is ≈ 20 MB
    assert r.returncode == 4, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "checkpoint.pt: File too large" in last and "Traceback" not in r.stderr
    assert not list(store.glob("train/*/model.work/*.tmp"))


def test_a_diverging_training_stops_with_one_line_naming_the_step(sim8, trained_store, tmp_path):
    """``train.lr`` is bounded (≤ 1: the CLI refuses 1e6 before anything runs), so the divergence itself
    is driven through the real Trainer with the loop's own unbounded configuration: the step, the last
    finite loss, the lr and what was kept, in one line."""
    import dataclasses

    from sft3d.errors import Sft3dError
    from sft3d.stages.training import real_sources, synthetic_sources, train_config
    from sft3d.train.loop import Trainer

    r = cli(*_args(sim8, tmp_path / "refused", "train.lr=1e6"), "train", expect=2)
    assert "train.lr" in r.output.strip().splitlines()[-1]
    store = tmp_path / "store"
    shutil.copytree(trained_store, store)
    pipe = open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=SETS + ("train.steps=12",)))
    ctx = pipe.context("train")
    cfg = dataclasses.replace(train_config(pipe.params["train"]), lr=1e6)
    trainer = Trainer(cfg, real_sources(ctx), synthetic_sources(ctx), tmp_path / "work")
    with pytest.raises(Sft3dError) as err:
        trainer.run()
    line = str(err.value)
    assert "\n" not in line
    m = re.fullmatch(
        r"(pre)?train: (the loss|the matching cost|the weights after the update) is not finite at step (\d+) "
        r"\((last finite loss \S+ at step \d+|no finite step before it), lr 1e\+06\); the training diverged — "
        r"lower train.lr; (the checkpoint of step \d+ in \S+ is kept|no checkpoint was written yet)",
        line,
    )
    assert m, line


def test_one_scan_and_a_missing_gpu_are_refused_before_any_stage_runs(tmp_path):
    one = tmp_path / "one"
    simulate(one, n_sequences=1, n_scans=1, seed=5)
    store = tmp_path / "store"
    r = cli(*_args(one, store), "train", expect=2)
    assert "every sequence has fewer than 2 scans (00: 1)" in r.output
    assert not store.exists()  # not even the ground stage ran
    if not torch.cuda.is_available():
        r = cli(*_args(one, store, "train.stage1_fraction=1"), "train", "--device", "cuda", expect=2)
        assert r.output.strip().startswith("error: train.device=cuda: this torch") and "--device cpu" in r.output
        assert not store.exists()


@pytest.mark.parametrize("budget", ["nan", "inf", "1e999", "0", "-3"])
def test_experiment_budget_must_be_a_finite_positive_number(budget):
    r = CliRunner().invoke(main, ["experiment", "components", "--budget", budget, "--dry-run"])
    assert r.exit_code == 2 and "--budget" in r.output and "Traceback" not in r.output


# --- 5. small ones ---------------------------------------------------------------------------------
def test_steps_0_is_named_as_the_option_given():
    r = CliRunner().invoke(main, ["train", "--steps", "0"])
    assert r.exit_code == 2 and "Invalid value for '--steps': 0 is not in the range x>=1" in r.output


def test_experiment_tables_go_under_the_store_unless_asked(tmp_path):
    from sft3d.app.experiment import Settings, tables_dir

    store = tmp_path / "store"
    d = tables_dir(Options(store=str(store)), Settings())
    assert d == store / "experiments" and (d / ".results").exists()  # a results folder gc leaves alone
    assert tables_dir(Options(store=str(store)), Settings(out=str(tmp_path / "docs"))) == tmp_path / "docs"


# --- 6. counts in config.json (issue "trust the store, part three") ---------------------------------
def test_a_resigned_config_with_huge_or_odd_counts_is_one_line_before_anything_is_built(sim8, store, tmp_path):
    """``d_model = 1e6`` asked for a 4 TB allocation (and a traceback): every count is bounded, and the
    parameters of counts within their bounds are counted (on torch's meta device) against a fixed cap
    before the model is built. Each is refused before any stage of the fresh store runs."""
    good = tmp_path / "good"
    cli(*_args(sim8, store), "export", "train", "--out", good)
    huge = {"decoder__d_model": 4096, "decoder__ffn": 65536, "decoder__layer_strides": [8] * 64}
    cases = {
        "float": ({"decoder__d_model": 1e6}, "model.decoder.d_model = 1000000.0: must be an integer in 1..4096"),
        "int": ({"decoder__d_model": 10**6}, "model.decoder.d_model = 1000000: must be an integer in 1..4096"),
        "bool": ({"unet__stem": True}, "model.unet.stem = True: must be an integer in 1..4096"),
        "entry": ({"unet__enc_channels": [32, 48, 10**9]}, "model.unet.enc_channels[2] = 1000000000: must be"),
        "layers": ({"decoder__layer_strides": [8] * 65}, "model.decoder.layer_strides has 65 entries: must have 1..64"),
        "heads": ({"decoder__n_heads": 3}, "model.decoder.n_heads = 3: must divide model.decoder.d_model = 64"),
        "stride": ({"decoder__layer_strides": [3]}, "model configuration is incomplete or wrong"),
        "huge": (
            huge,
            "the model it describes has 43.0 G parameters (160 GiB of float32 weights), over the fixed cap of "
            "2**30 (1.07 G): model.decoder.d_model = 4096, model.decoder.ffn = 65536, "
            "model.decoder.layer_strides = [8, 8, 8, …] (64 entries)",
        ),
    }
    for name, (changes, want) in cases.items():
        folder = tmp_path / name
        shutil.copytree(good, folder)
        resign(folder, **changes)
        fresh = tmp_path / f"s-{name}"
        r = cli(*_args(sim8, fresh), "infer", "--model", folder, expect=2)
        (line,) = r.output.strip().splitlines()
        assert line.startswith(f"error: {folder / 'config.json'}: ") and want in line, (name, line)
        assert not (fresh / "ground").exists(), name  # refused before the pseudo-labels were computed
    # the voxel too (a float: metres)
    folder = tmp_path / "voxel"
    shutil.copytree(good, folder)
    doc = json.loads((folder / "config.json").read_text())
    doc["model"]["voxel"] = float("nan")
    text = json.dumps({"model": doc["model"], "train": doc["train"]}, sort_keys=True, separators=(",", ":"))
    doc["digest"] = hashlib.sha256(text.encode()).hexdigest()
    (folder / "config.json").write_text(json.dumps(doc))
    r = cli(*_args(sim8, tmp_path / "s-voxel"), "infer", "--model", folder, expect=2)
    assert "model.voxel = nan: must be 0.01..10.0 (metres)" in r.output
