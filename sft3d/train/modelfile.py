"""A trained model on disk: ``weights.safetensors`` + ``config.json`` (the model's shape and the
training parameters that produced it). What ``sft3d export train`` writes and ``sft3d infer --model``
reads. Importing this module does not import torch (``model_digest`` serves the CLI without it)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import InputError
from ..pipeline.digests import file_digest

if TYPE_CHECKING:
    import torch

    from .model import OnlineSegmenter

WEIGHTS = "weights.safetensors"
CONFIG = "config.json"
# 2: config.json records the weights' sha256 and size and the digest of its own model and training
#    sections; format 1 folders (no digests) are refused with how to re-export them
FORMAT: Final = "sft3d-model/2"


class WeightsRecord(BaseModel):
    """What ``weights.safetensors`` was when it was written."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=0)


class ModelFile(BaseModel):
    """``config.json``: written and read through this model only, so a field that is missing, added or
    of the wrong type is one line naming the file. ``digest``: sha256 of the canonical JSON of
    ``model`` and ``train``, so that an edited configuration (e.g. another voxel size) is refused
    instead of run with weights trained for another one."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    format: Literal["sft3d-model/2"]
    model: dict[str, Any]
    train: dict[str, Any]
    weights: WeightsRecord
    digest: str = Field(pattern=r"^[0-9a-f]{64}$")


def _sections_digest(model: dict, train: dict) -> str:
    text = json.dumps({"model": model, "train": train}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def save_model(model: OnlineSegmenter, out_dir: Path, train_params: dict) -> None:
    """``out_dir/weights.safetensors`` + ``out_dir/config.json`` (with the weights' digest). The
    weights are serialised in memory and written as a plain file: hashed without reading them back,
    and with the umask's mode (safetensors' ``save_file`` writes 0600)."""
    from safetensors.torch import save

    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    weights = save(state)
    (out_dir / WEIGHTS).write_bytes(weights)
    sections = json.loads(json.dumps({"model": model.cfg.to_dict(), "train": train_params}, default=str))
    doc = ModelFile(
        format=FORMAT,
        model=sections["model"],
        train=sections["train"],
        weights=WeightsRecord(sha256=hashlib.sha256(weights).hexdigest(), bytes=len(weights)),
        digest=_sections_digest(sections["model"], sections["train"]),
    )
    (out_dir / CONFIG).write_text(json.dumps(doc.model_dump(), indent=2, sort_keys=True) + "\n")


def read_model_config(model_dir: Path, check_weights: bool = True) -> dict:
    """``config.json`` of a model folder, validated, its sections checked against their digest and
    (``check_weights``) ``weights.safetensors`` against its recorded size and sha256; any mismatch is
    one line naming the file. Reads the weights once (≈ 20 ms for the tiny model's 7 MB)."""
    path = Path(model_dir) / CONFIG
    if not path.is_file():
        raise InputError(path, "not a trained model (config.json missing; give a folder from `sft3d export train`)")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(path, f"not valid JSON ({err})") from None
    if isinstance(raw, dict) and raw.get("format") != FORMAT:
        hint = " (written by an older sft3d without digests: train it again, or export it again with this one)"
        raise InputError(
            path, f"unknown model format {raw.get('format')!r}, expected {FORMAT}" + (hint if raw.get("format") else "")
        )
    try:
        doc = ModelFile.model_validate(raw)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(x) for x in first["loc"]) or "the document"
        raise InputError(path, f"not a model configuration: {where}: {first['msg']}") from None
    if _sections_digest(doc.model, doc.train) != doc.digest:
        raise InputError(path, "edited since it was written: its model/train sections do not match their digest")
    if check_weights:
        wpath = Path(model_dir) / WEIGHTS
        if not wpath.is_file():
            raise InputError(wpath, "weights missing")
        size = wpath.stat().st_size
        if size != doc.weights.bytes:
            raise InputError(wpath, f"damaged: {size} bytes, {doc.weights.bytes} were written (truncated or replaced)")
        if file_digest(wpath, "sha256") != doc.weights.sha256:
            raise InputError(wpath, "damaged: differs from what was written (sha256 mismatch with config.json)")
    return doc.model_dump()


def load_model(model_dir: Path, device: str | torch.device = "cpu") -> OnlineSegmenter:
    """The model in ``model_dir``, in eval mode on ``device``; one-line errors for damaged, edited,
    mismatched or non-finite weights."""
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from .model import ModelConfig, build_model

    doc = read_model_config(model_dir)
    try:
        cfg = ModelConfig.from_dict(doc["model"])
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(Path(model_dir) / CONFIG, f"model configuration is incomplete or wrong ({err})") from None
    wpath = Path(model_dir) / WEIGHTS
    try:
        state = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as err:
        raise InputError(wpath, f"unreadable weights ({err})") from None
    model = build_model(cfg)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise InputError(
            wpath,
            f"weights do not fit the configuration ({len(missing)} missing, "
            f"{len(unexpected)} unexpected tensors, e.g. {(missing + unexpected)[0]})",
        )
    for name, tensor in state.items():
        if tuple(tensor.shape) != tuple(expected[name].shape):
            raise InputError(
                wpath,
                f"weights do not fit the configuration: {name} is {tuple(tensor.shape)}, "
                f"the configuration makes {tuple(expected[name].shape)}",
            )
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise InputError(wpath, f"weights hold NaN or infinite values ({name}): the training diverged")
    model.load_state_dict(state)
    return model.to(torch.device(device)).eval()


def model_digest(model_dir: Path) -> str:
    """sha256 of the (validated) configuration, which holds the weights' sha256: what an inference's
    fingerprint depends on. The weights themselves are not read here (every command computes this):
    ``load_model`` checks them against it before anything runs them."""
    read_model_config(model_dir, check_weights=False)
    return file_digest(Path(model_dir) / CONFIG, "sha256")


def copy_model(src: Path, out: Path, force: bool = False) -> int:
    """Copy a checked model folder into ``out``: each file written aside and renamed into place, so a
    full disk never leaves a partial model; a folder that already holds a model needs ``force``."""
    read_model_config(src)
    out = Path(out)
    if (out / CONFIG).exists() or (out / WEIGHTS).exists():
        if not force:
            raise InputError(out, "already holds a model; choose another --out or pass --force to replace it")
    out.mkdir(parents=True, exist_ok=True)
    names = (WEIGHTS, CONFIG)  # config last: a folder with a new config.json has its new weights
    for name in names:
        tmp = out / f".{name}.{uuid.uuid4().hex}.tmp"
        try:
            shutil.copyfile(src / name, tmp)
            os.replace(tmp, out / name)
        finally:
            tmp.unlink(missing_ok=True)
    read_model_config(out)
    return len(names)
