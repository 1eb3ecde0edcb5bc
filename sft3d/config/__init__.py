"""Configuration: loading TOML + ``--set``, dataset presets, and validation of the whole resolved
configuration before any unit runs.

Resolution order (later wins): the stage's defaults → the dataset preset (declared by its adapter in
``sft3d/data/``) → the ``--config`` TOML file → ``--set stage.param=value`` overrides. Each stage's
parameters are a typed, frozen model beside the stage (``Stage.Params``, a ``sft3d.params.StageParams``);
a bad value is one line naming the key, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError
from ..params import StageParams, build

if TYPE_CHECKING:
    from ..data.registry import Preset


def stage_params() -> dict[str, type[StageParams]]:
    """The parameter model of every stage whose parameters are set (``--set``, config files,
    presets), in pipeline order; not the derived ones (see :func:`derived_params`)."""
    from ..stages import all_stages

    return {name: st.Params for name, st in all_stages().items() if not _derived_from(st.Params)}


def derived_params() -> dict[str, type[StageParams]]:
    """Stages whose parameters are computed from another stage's (``Params.derived_from`` names it,
    ``Params.derive(its params)`` computes them), e.g. ``pretrain`` from ``train``."""
    from ..stages import all_stages

    return {name: st.Params for name, st in all_stages().items() if _derived_from(st.Params)}


def _derived_from(cls: type) -> str | None:
    return getattr(cls, "derived_from", None)


def _refuse_derived(stage: str, where: str) -> None:
    """A derived stage's parameters are set through the stage they derive from."""
    cls = derived_params().get(stage)
    if cls is not None:
        source = _derived_from(cls)
        raise ConfigError(f"{where}: {stage}'s parameters are {source}'s (e.g. --set {source}.lr=…, or [{source}])")


def apply_overrides(params: StageParams, overrides: dict[str, Any], stage: str, source: str) -> StageParams:
    """A copy of ``params`` with ``overrides`` applied and validated."""
    if not overrides:
        return params
    return build(type(params), params, overrides, stage, source)


DATASET_KEYS = ("name", "root", "sequences")  # [dataset] keys that are not the reader's options


def parse_set(items: tuple[str, ...] | list[str]) -> dict[str, dict[str, str]]:
    """``["ground.sensor_height=1.8"]`` → ``{"ground": {"sensor_height": "1.8"}}``; ``dataset.NAME``
    (the reader's options, e.g. ``dataset.version``) comes out under ``"dataset"``."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        stage, dot, param = key.strip().partition(".")
        if not sep or not dot or not stage or not param:
            raise ConfigError(f"--set {item!r}: expected stage.param=value, e.g. ground.sensor_height=1.8")
        out.setdefault(stage, {})[param] = value.strip()
    return out


@dataclass
class FileConfig:
    """What a ``--config`` TOML file holds: ``[dataset]`` (name, root, sequences and the reader's options,
    e.g. ``version`` for nuScenes), ``store``, stage tables."""

    path: Path | None = None
    dataset: dict[str, Any] = dataclasses.field(default_factory=dict)
    store: str | None = None
    stages: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)


def load_config_file(path: str | Path | None) -> FileConfig:
    if path is None:
        return FileConfig()
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None
    cfg = FileConfig(path=p)
    known = stage_params()
    for key, value in doc.items():
        if key == "dataset":
            if not isinstance(value, dict):
                raise ConfigError(f"{p}: [dataset] must be a table (name, root, sequences, reader options)")
            cfg.dataset = dict(value)  # keys other than name/root/sequences: the adapter's options
        elif key == "store":
            cfg.store = str(value)
        elif key in known or key in derived_params():
            _refuse_derived(key, f"{p}: [{key}]")
            if not isinstance(value, dict):
                raise ConfigError(f"{p}: [{key}] must be a table of parameters")
            cfg.stages[key] = dict(value)
        else:
            raise ConfigError(f"{p}: unknown section [{key}] (known: dataset, store, {', '.join(known)})")
    return cfg


def resolve_params(dataset: str | Preset, file_cfg: FileConfig, overrides: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Every stage's parameters for one run of dataset preset ``dataset`` (declared by its adapter; its
    name, or the preset itself when the caller has looked it up)."""
    from ..data.registry import preset

    chosen = preset(dataset) if isinstance(dataset, str) else dataset
    preset_params = chosen.params
    known = stage_params()
    derived = derived_params()
    for stage in overrides:
        _refuse_derived(stage, f"--set {stage}.…")
        if stage not in known:
            raise ConfigError(f"--set: unknown stage {stage!r} (stages: {', '.join(known)})")
    resolved = {}
    for stage, cls in known.items():
        p = cls()
        p = apply_overrides(p, preset_params.get(stage, {}), stage, f"preset {chosen.name}")
        p = apply_overrides(p, file_cfg.stages.get(stage, {}), stage, str(file_cfg.path))
        p = apply_overrides(p, overrides.get(stage, {}), stage, "--set")
        resolved[stage] = p
    for stage, cls in derived.items():
        resolved[stage] = cls.derive(resolved[_derived_from(cls)])  # type: ignore[attr-defined]
    return resolved


def __getattr__(name: str) -> Any:
    """``from sft3d.config import GroundParams`` still works: the models live beside their stages."""
    if name.endswith("Params"):
        for cls in stage_params().values():
            if cls.__name__ == name:
                return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
