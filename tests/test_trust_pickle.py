"""Trusting training state, attacked as someone who hands a user a store would (issue "trust the
store, part three"): a crafted pickle in ``pretrain``'s ``model/state.pt`` or in a working folder's
``checkpoint.pt``, its digest header and the store's digests recomputed so that ``verify`` says intact,
must never run — the marker file its payload would create never appears, and the command ends with
one line. A checkpoint holds tensors (safetensors) and JSON only, and a wrong ``config_digest`` is
refused before any tensor is parsed. Real training steps on a small simulated sequence."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shlex
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

torch = pytest.importorskip("torch")

from conftest import TRAIN_SETS, sim_args  # noqa: E402

from sft3d.app.project import Options, open_pipeline  # noqa: E402
from sft3d.cli import main  # noqa: E402
from sft3d.errors import InputError  # noqa: E402
from sft3d.pipeline.digests import file_digest  # noqa: E402
from sft3d.train.loop import CHECKPOINT_MAGIC, PICKLED_MAGIC, read_checkpoint, write_checkpoint  # noqa: E402

STEPS = ("train.steps=2",)  # what `train --steps 2` sets: stage 1 one step (pretrain), stage 2 one


def invoke(*args) -> tuple[int, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    return r.exit_code, r.output


def args(sim8, store, *sets) -> list[str]:
    return sim_args(sim8, store, TRAIN_SETS + sets)


def pipeline(sim8, store):
    return open_pipeline(Options(dataset="sim", root=str(sim8), store=str(store), sets=TRAIN_SETS + STEPS))


@pytest.fixture(scope="module")
def trained(sim8, tmp_path_factory):
    """A store after `train --steps 2`: pretrain's state.pt and both working folders' checkpoints."""
    store = tmp_path_factory.mktemp("pickle") / "store"
    code, out = invoke(*args(sim8, store), "train", "--steps", "2")
    assert code == 0, out
    return store


@pytest.fixture
def store(trained, tmp_path):
    s = tmp_path / "store"
    shutil.copytree(trained, s)
    return s


class Payload:
    """Unpickling this runs ``touch MARKER``: what an attacker's state.pt would do (any command)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


def pickled(marker: Path, config_digest: str) -> bytes:
    """A torch pickle of a training state that runs the payload when loaded."""
    buf = io.BytesIO()
    torch.save({"config_digest": config_digest, "step": 1, "model": {}, "x": Payload(marker)}, buf)
    return buf.getvalue()


def with_header(magic: str, body: bytes) -> bytes:
    """``body`` behind a digest header anyone can recompute (blake2b-128 and the size)."""
    return f"{magic} {hashlib.blake2b(body, digest_size=16).hexdigest()} {len(body)}\n".encode() + body


def forge(unit_dir: Path, name: str, data: bytes) -> None:
    """Replace ``unit_dir/name`` and recompute what the store records of it (the unit record's and
    the manifest's entry): what a determined attacker does by hand."""
    (unit_dir / name).write_bytes(data)
    entry = {"blake2b": file_digest(unit_dir / name), "size": len(data)}
    record = json.loads((unit_dir / "unit.json").read_text())
    record["files"][name] = entry
    (unit_dir / "unit.json").write_text(json.dumps(record, indent=2, sort_keys=True))
    manifest_path = unit_dir.parent / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["units"][unit_dir.name]["files"][name] = entry
    manifest_path.write_text(json.dumps(manifest, indent=2, sort_keys=True))


def one_error_line(code: int, out: str, path: Path) -> str:
    """The command ended with one `error:` line naming ``path``, and no traceback."""
    assert code == 2 and "Traceback" not in out, out
    line = out.strip().splitlines()[-1]
    assert line.startswith(f"error: {path}: "), out
    return line


# --- pretrain's state.pt ---------------------------------------------------------------------------
def test_a_pickle_in_pretrains_state_never_runs_though_the_store_says_intact(sim8, store, tmp_path):
    pipe = pipeline(sim8, store)
    state = pipe.reader("pretrain").state_path()
    digest = read_checkpoint(state)["config_digest"]
    marker = tmp_path / "MARKER"
    forgeries = {
        # the old format as written before (a torch pickle after the header): the attack
        "old": with_header(PICKLED_MAGIC, pickled(marker, digest)),
        # the current header over a pickle, and a pickle where the tensors go
        "new-header": with_header(CHECKPOINT_MAGIC, pickled(marker, digest)),
        "tensors": with_header(
            CHECKPOINT_MAGIC,
            json.dumps({"config_digest": digest, "step": 1}).encode() + b"\n" + pickled(marker, digest),
        ),
    }
    expected = {
        "old": f"a checkpoint in the old pickled format ({PICKLED_MAGIC}), which sft3d no longer loads (a pickle "
        "can run code); recompute it with `sft3d run pretrain --redo-unit model`",
        "new-header": "unreadable checkpoint (its state line is not JSON); delete it to start over",
        "tensors": "unreadable checkpoint (SafetensorError); delete it to start over",
    }
    for kind, data in forgeries.items():
        forge(state.parent, state.name, data)
        code, out = invoke(*args(sim8, store, *STEPS), "verify", "pretrain")
        assert code == 0, (kind, out)  # the store's digests hold: only the format stands in the way
        shutil.rmtree(store / "train", ignore_errors=True)  # stage 2 must start from state.pt
        code, out = invoke(*args(sim8, store), "train", "--steps", "2")
        line = one_error_line(code, out, state)
        assert expected[kind] in line, (kind, line)
        assert not marker.exists(), kind
        with pytest.raises(InputError) as err:
            read_checkpoint(state)  # the library call itself: the same refusal, nothing run
        assert expected[kind] in str(err.value) and not marker.exists()


# --- a working folder's checkpoint.pt (resume) ----------------------------------------------------
def test_a_pickle_in_the_work_checkpoint_never_runs_on_resume(sim8, store, tmp_path):
    pipe = pipeline(sim8, store)
    art = pipe.artifact("train")
    ckpt = art.work_dir("model") / "checkpoint.pt"
    digest = read_checkpoint(ckpt)["config_digest"]  # the right configuration: only the format is wrong
    marker = tmp_path / "MARKER"
    ckpt.write_bytes(with_header(PICKLED_MAGIC, pickled(marker, digest)))  # a work folder has no record
    want = f"a checkpoint in the old pickled format ({PICKLED_MAGIC}), which sft3d no longer loads"
    # `run --redo-unit` resumes from the working folder
    code, out = invoke(*args(sim8, store, *STEPS), "run", "train", "--redo-unit", "model")
    line = one_error_line(code, out, ckpt)
    assert want in line and line.endswith("; delete it to start over") and not marker.exists()
    # a run killed in stage 2 (no unit, no manifest, the checkpoint kept): `train --steps 2` resumes
    shutil.rmtree(art.path / "model", ignore_errors=True)  # (the redo above may have taken it away)
    (art.path / "manifest.json").unlink(missing_ok=True)
    assert ckpt.is_file()
    code, out = invoke(*args(sim8, store), "train", "--steps", "2")
    assert want in one_error_line(code, out, ckpt) and not marker.exists()
    assert not art.is_complete()


def test_a_wrong_config_digest_is_refused_before_any_tensor_or_pickle_is_read(sim8, store, tmp_path):
    pipe = pipeline(sim8, store)
    ckpt = pipe.artifact("train").work_dir("model") / "checkpoint.pt"
    marker = tmp_path / "MARKER"
    # the case: another configuration's digest in a pickle (checked only after unpickling)
    ckpt.write_bytes(with_header(PICKLED_MAGIC, pickled(marker, "other")))
    code, out = invoke(*args(sim8, store, *STEPS), "run", "train", "--redo-unit", "model")
    assert "old pickled format" in one_error_line(code, out, ckpt) and not marker.exists()
    # the current format with another configuration and tensors that are not safetensors at all: the
    # configuration is refused first, so the tensors are never parsed
    tree = json.dumps({"config_digest": "other", "step": 1, "model": {"$tensor": "model/w"}}).encode()
    ckpt.write_bytes(with_header(CHECKPOINT_MAGIC, tree + b"\n" + pickled(marker, "other")))
    code, out = invoke(*args(sim8, store, *STEPS), "run", "train", "--redo-unit", "model")
    line = one_error_line(code, out, ckpt)
    assert line.endswith("checkpoint was written for another training configuration; delete it to start over")
    assert not marker.exists() and not pipe.artifact("train").is_complete()


# --- the format itself ----------------------------------------------------------------------------
def test_a_checkpoint_holds_json_and_safetensors_and_round_trips_every_field_exactly(tmp_path):
    """A real training state (weights, AdamW's moments and int-keyed state, betas as a tuple, the
    RNG) comes back bit for bit, with its types; the file holds no pickle (its tensors are plain
    safetensors, readable by any tool); a damaged or reordered file is one line."""
    from safetensors.torch import load

    from sft3d.train.model import MODEL_PRESETS, build_model

    torch.manual_seed(0)
    model = build_model(MODEL_PRESETS["tiny"])
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for p in model.parameters():
        p.grad = torch.randn_like(p)
    opt.step()
    rows = {"step": [0, 1], "loss": [0.1 + 1e-17, 1 / 3], "instances": [3, 4]}
    state = {"config_digest": "c" * 64, "step": 2, "model": model.state_dict(), "optimizer": opt.state_dict()}
    state |= {"rows": rows, "torch_rng": torch.get_rng_state()}
    path = tmp_path / "checkpoint.pt"
    write_checkpoint(path, state)
    data = path.read_bytes()
    head, tree, weights = data.split(b"\n", 2)
    assert head.decode().split(" ")[0] == CHECKPOINT_MAGIC and b"\x80" not in tree  # no pickle opcode
    assert json.loads(tree)["step"] == 2 and json.loads(tree)["rows"] == rows
    tensors = load(weights)
    assert torch.equal(tensors["model/decoder.query_feat"], model.state_dict()["decoder.query_feat"])

    back = read_checkpoint(path, config_digest="c" * 64)
    assert back["rows"] == rows and back["step"] == 2 and type(back["step"]) is int
    assert torch.equal(back["torch_rng"], state["torch_rng"])
    for k, v in model.state_dict().items():
        assert back["model"][k].dtype == v.dtype and torch.equal(back["model"][k], v), k
    saved = opt.state_dict()
    assert back["optimizer"]["param_groups"] == saved["param_groups"]  # betas a tuple again, params ints
    assert sorted(back["optimizer"]["state"]) == sorted(saved["state"])  # int keys, as torch needs them
    for i, s in saved["state"].items():
        for k, v in s.items():
            assert torch.equal(back["optimizer"]["state"][i][k], v), (i, k)
    again = torch.optim.AdamW(build_model(MODEL_PRESETS["tiny"]).parameters(), lr=1e-3)
    again.load_state_dict(back["optimizer"])  # torch takes it: every moment found by its key
    assert torch.equal(again.state_dict()["state"][0]["exp_avg"], saved["state"][0]["exp_avg"])

    with pytest.raises(InputError, match="checkpoint was written for another training configuration"):
        read_checkpoint(path, config_digest="d" * 64)
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(InputError, match=r"damaged checkpoint \(its digest does not match its bytes\)"):
        read_checkpoint(path)
    path.write_bytes(with_header(CHECKPOINT_MAGIC, tree + b"\n" + b"\0" * 16))
    with pytest.raises(InputError, match=r"unreadable checkpoint \(SafetensorError\)"):
        read_checkpoint(path)
    forged = json.dumps({"step": {"$eval": "os.system('x')"}}).encode()  # an unknown tag: refused, never run
    path.write_bytes(with_header(CHECKPOINT_MAGIC, forged + b"\n" + weights))
    with pytest.raises(InputError, match=r"unreadable checkpoint \(unknown tag"):
        read_checkpoint(path)


def test_a_planted_temporary_file_symlink_leaves_its_target_untouched(tmp_path):
    """``checkpoint.pt.tmp`` made a symlink to a user's file: the checkpoint is written beside it, the
    file keeps its bytes."""
    victim = tmp_path / "victim.txt"
    victim.write_text("mine")
    work = tmp_path / "model.work"
    work.mkdir()
    (work / "checkpoint.pt.tmp").symlink_to(victim)
    write_checkpoint(work / "checkpoint.pt", {"config_digest": "c", "step": 1, "w": torch.ones(3)})
    assert victim.read_text() == "mine" and not (work / "checkpoint.pt.tmp").exists()
    assert torch.equal(read_checkpoint(work / "checkpoint.pt")["w"], torch.ones(3))
