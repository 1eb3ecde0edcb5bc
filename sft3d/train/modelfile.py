"""A trained model on disk: ``weights.safetensors`` + ``config.json`` (the model's shape and the
training parameters that produced it). What ``sft3d export train`` writes and ``sft3d infer --model``
reads. Importing this module does not import torch (``model_digest`` serves the CLI without it)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import InputError

if TYPE_CHECKING:
    import torch

    from .model import OnlineSegmenter

WEIGHTS = "weights.safetensors"
CONFIG = "config.json"
FORMAT = "sft3d-model/1"


def save_model(model: OnlineSegmenter, out_dir: Path, train_params: dict) -> None:
    from safetensors.torch import save_file

    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(out_dir / WEIGHTS))
    doc = {"format": FORMAT, "model": model.cfg.to_dict(), "train": train_params}
    (out_dir / CONFIG).write_text(json.dumps(doc, indent=2, sort_keys=True, default=str) + "\n")


def read_model_config(model_dir: Path) -> dict:
    path = Path(model_dir) / CONFIG
    if not path.is_file():
        raise InputError(path, "not a trained model (config.json missing; give a folder from `sft3d export train`)")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(path, f"not valid JSON ({err.msg} at line {err.lineno})") from None
    if doc.get("format") != FORMAT:
        raise InputError(path, f"unknown model format {doc.get('format')!r} (expected {FORMAT})")
    return doc


def load_model(model_dir: Path, device: str | torch.device = "cpu") -> OnlineSegmenter:
    """The model in ``model_dir``, in eval mode on ``device``; one-line errors for damaged files."""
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
    if not wpath.is_file():
        raise InputError(wpath, "weights missing")
    try:
        state = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as err:
        raise InputError(wpath, f"unreadable weights ({err})") from None
    model = build_model(cfg)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise InputError(
            wpath,
            f"weights do not fit the configuration ({len(missing)} missing, "
            f"{len(unexpected)} unexpected tensors, e.g. {(missing + unexpected)[0]})",
        )
    return model.to(torch.device(device)).eval()


def model_digest(model_dir: Path) -> str:
    """sha256 of the weights and the configuration: what an inference's fingerprint depends on."""
    h = hashlib.sha256()
    for name in (CONFIG, WEIGHTS):
        path = Path(model_dir) / name
        if not path.is_file():
            raise InputError(path, "not a trained model (file missing)")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()
