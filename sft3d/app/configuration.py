"""``sft3d config``: the whole resolved configuration, as TOML that ``--config`` reads back."""

from __future__ import annotations

from ..config import derived_params
from ..config.toml import dumps
from ..pipeline.fingerprint import to_jsonable
from .project import Options, open_pipeline


def resolved_config(opts: Options) -> dict:
    """``{"store", "dataset": {name, root, sequences, options}, <stage>: {param: value}}`` after presets, the
    config file and ``--set`` (validated: a bad value has already raised)."""
    pipe = open_pipeline(opts)
    doc: dict = {"store": str(pipe.store.root)}
    doc["dataset"] = {
        "name": pipe.dataset.options.get("preset"),
        "root": pipe.dataset.identity.get("root"),
        "sequences": list(pipe.dataset.identity.get("sequences", [])),
        **pipe.dataset.identity.get("options", {}),  # the reader's options, as it resolved them
    }
    derived = derived_params()  # computed from another stage's (e.g. pretrain from train): not settable
    for name in pipe.order():
        if name not in derived:
            doc[name] = to_jsonable(pipe.params[name])
    return doc


def config_toml(opts: Options) -> str:
    return dumps(resolved_config(opts), header="sft3d configuration (sft3d config); pass it back with --config FILE")
