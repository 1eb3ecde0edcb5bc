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

# The counts a model section may hold, (low, high) for the value or for each entry of a list, checked
# on every read before anything is built from them (a resigned ``d_model = 1e6`` asked for 4 TB): the
# highs are ≥ 8× the paper preset's (channels ≤ 256, ≤ 6 blocks, 300 queries × 128, ffn 1024, 12
# layers); a list has at most MAX_ENTRIES entries.
COUNT_BOUNDS: Final[dict[str, tuple[int, int]]] = {
    "unet.in_channels": (1, 64),
    "unet.stem": (1, 4096),
    "unet.enc_channels": (1, 4096),
    "unet.dec_channels": (1, 4096),
    "unet.enc_blocks": (1, 64),
    "unet.dec_blocks": (1, 64),
    "decoder.n_queries": (1, 4096),
    "decoder.d_model": (1, 4096),
    "decoder.n_heads": (1, 256),
    "decoder.ffn": (1, 65536),
    "decoder.layer_strides": (1, 256),
    "decoder.global_queries": (0, 4096),
}
MAX_ENTRIES: Final = 64
VOXEL_BOUNDS: Final = (0.01, 10.0)  # metres
# A fixed cap, not the memory this machine has free: a store or a model folder is shared between
# machines, and a configuration should be refused (or not) the same on each. 2**30 float32
# parameters are 4 GiB of weights (16 GiB while training, with gradients and AdamW's moments), 25×
# the paper preset's 42.8 M.
MAX_PARAMETERS: Final = 2**30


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
    check_model_section(path, doc.model)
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


def check_model_section(path: Path, model: dict) -> None:
    """The counts of a ``model`` section (``ModelConfig.to_dict()``) within ``COUNT_BOUNDS``, the voxel
    within ``VOXEL_BOUNDS``, heads that divide ``d_model``; one line naming ``path``, the key and the
    value otherwise. Counts that are missing are left to ``ModelConfig.from_dict`` (one line too)."""
    for key, (low, high) in COUNT_BOUNDS.items():
        section, name = key.split(".")
        part = model.get(section)
        if isinstance(part, dict) and name in part:
            _check_count(path, f"model.{key}", part[name], low, high)
    voxel = model.get("voxel")
    if not (isinstance(voxel, (int, float)) and VOXEL_BOUNDS[0] <= voxel <= VOXEL_BOUNDS[1]):  # NaN fails too
        raise InputError(path, f"model.voxel = {voxel!r}: must be {VOXEL_BOUNDS[0]}..{VOXEL_BOUNDS[1]} (metres)")
    dec = model.get("decoder")
    if isinstance(dec, dict) and isinstance(dec.get("d_model"), int) and isinstance(dec.get("n_heads"), int):
        if dec["d_model"] % dec["n_heads"]:
            raise InputError(
                path, f"model.decoder.n_heads = {dec['n_heads']}: must divide model.decoder.d_model = {dec['d_model']}"
            )


def _check_count(path: Path, key: str, value: Any, low: int, high: int) -> None:
    """``value`` an integer in ``low..high``, or a list of at most ``MAX_ENTRIES`` of them."""
    if isinstance(value, list):
        if not 1 <= len(value) <= MAX_ENTRIES:
            raise InputError(path, f"{key} has {len(value)} entries: must have 1..{MAX_ENTRIES}")
        for i, v in enumerate(value):
            _check_count(path, f"{key}[{i}]", v, low, high)
        return
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise InputError(path, f"{key} = {_shown(value)}: must be an integer in {low}..{high}")


def _shown(value: Any) -> str:
    """A value for a message: short lists whole, long ones by their start and length, long text cut."""
    if isinstance(value, (list, tuple)) and len(value) > 4:
        return f"[{', '.join(map(str, value[:3]))}, …] ({len(value)} entries)"
    text = str(list(value)) if isinstance(value, tuple) else repr(value)
    return text if len(text) <= 40 else text[:40] + "…"


def _parameter_count(cfg: Any, path: Path) -> int:
    """The parameters the model of ``cfg`` (a ``ModelConfig``) has, counted on torch's meta device:
    the modules are built, nothing is allocated (≈ 50 ms for the paper preset); one line naming
    ``path`` over ``MAX_PARAMETERS``, with the counts above the paper preset's."""
    import torch

    from .model import MODEL_PRESETS, build_model

    # meta tensors draw nothing from torch's RNG; fork_rng keeps it so should that ever change
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        n = sum(p.numel() for p in build_model(cfg).parameters())
    if n <= MAX_PARAMETERS:
        return n
    paper = MODEL_PRESETS["paper"].to_dict()
    mine = cfg.to_dict()
    big = [
        f"model.{key} = {_shown(v)}"
        for key in COUNT_BOUNDS
        for v in [mine[key.split(".")[0]][key.split(".")[1]]]
        if _size(v) > _size(paper[key.split(".")[0]][key.split(".")[1]])
    ]
    raise InputError(
        path,
        f"the model it describes has {n / 1e9:.1f} G parameters ({4 * n / 2**30:.0f} GiB of float32 weights), over "
        f"the fixed cap of 2**30 ({MAX_PARAMETERS / 1e9:.2f} G)" + (f": {', '.join(big)}" if big else ""),
    )


def _size(value: Any) -> int:
    """A count, or a list's largest entry times its length: what the parameters grow with."""
    return max(value, default=0) * len(value) if isinstance(value, (list, tuple)) else int(value)


def load_model(model_dir: Path, device: str | torch.device = "cpu") -> OnlineSegmenter:
    """The model in ``model_dir``, in eval mode on ``device``; one-line errors for damaged, edited,
    mismatched or non-finite weights."""
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from .model import ModelConfig, build_model

    doc = read_model_config(model_dir)
    cpath = Path(model_dir) / CONFIG
    try:
        cfg = ModelConfig.from_dict(doc["model"])
        _parameter_count(cfg, cpath)  # before anything is allocated
        model = build_model(cfg)
    except (KeyError, TypeError, ValueError, AssertionError) as err:  # a value the modules refuse
        raise InputError(cpath, f"model configuration is incomplete or wrong ({err})") from None
    wpath = Path(model_dir) / WEIGHTS
    try:
        state = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as err:
        raise InputError(wpath, f"unreadable weights ({err})") from None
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
