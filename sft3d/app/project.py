"""Assemble a Pipeline from user-facing options (CLI, scripts, benchmarks all come through here):
:func:`resolve_run` turns the options, the ``--config`` file and the presets into one immutable
:class:`RunConfig` (the file read once), :func:`open_pipeline` builds the Pipeline from it."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from types import MappingProxyType

from ..config import DATASET_KEYS, FileConfig, load_config_file, parse_set, resolve_params
from ..data import Preset, dataset_ref, preset
from ..errors import ConfigError, InputError
from ..params import StageParams
from ..pipeline import Pipeline, Store
from ..pipeline.stage import DatasetRef
from ..stages import all_stages

DEFAULT_STORE = "artifacts"
DEFAULT_DATASET = "semantickitti"
# Libraries whose versions go into every manifest.
KEY_LIBRARIES = ("sft3d", "numpy", "scipy", "zarr", "pyarrow", "pypatchworkpp", "hdbscan", "fast-hdbscan", "joblib")


@dataclass(frozen=True)
class Options:
    """The global options every command takes, as given; None means "not given" (config file, then
    default). :func:`resolve_run` turns them into a run's configuration."""

    store: str | None = None
    dataset: str | None = None
    root: str | None = None
    sequences: str | None = None  # "00,01"
    config: str | None = None
    sets: tuple[str, ...] = field(default_factory=tuple)
    on_bad_scan: str = "fail"

    def with_sets(self, extra: tuple[str, ...]) -> Options:
        """These options with more ``--set`` overrides (applied last, so they win)."""
        return dataclasses.replace(self, sets=tuple(self.sets) + tuple(extra))

    def merged(self, other: Options) -> Options:
        """These options, with gaps filled from ``other`` (group-level options under command-level ones)."""
        return Options(
            store=self.store or other.store,
            dataset=self.dataset or other.dataset,
            root=self.root or other.root,
            sequences=self.sequences or other.sequences,
            config=self.config or other.config,
            sets=tuple(other.sets) + tuple(self.sets),
            on_bad_scan=self.on_bad_scan if self.on_bad_scan != "fail" else other.on_bad_scan,
        )


@functools.lru_cache(maxsize=1)
def library_versions() -> dict[str, str]:
    out = {}
    for name in KEY_LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    import platform

    out["python"] = platform.python_version()
    return out


def store_path(opts: Options, cfg: FileConfig | None = None) -> Path:
    """The store these options name (``--store``, else the ``--config`` file's ``store``, else
    ./artifacts), for commands that open a store without a dataset."""
    cfg = cfg or load_config_file(opts.config)
    return Path(opts.store or cfg.store or DEFAULT_STORE)


@dataclass(frozen=True)
class RunConfig:
    """One run's whole configuration, resolved once by :func:`resolve_run` from the command's options,
    the ``--config`` file and the dataset preset, and validated: what a workflow and its pipeline
    receive. ``options`` are the options as given (what ``.last`` records and reads back)."""

    options: Options
    store: Path
    dataset: DatasetRef
    params: Mapping[str, StageParams]  # every stage's (read-only; each StageParams is frozen)


def resolve_run(opts: Options | RunConfig) -> RunConfig:
    """The run configuration of ``opts`` (a RunConfig is returned as it is). Later wins: each stage's
    defaults → the dataset preset → the ``--config`` file (read here, once) → ``--set`` (a command's
    own options come in as ``--set``s); raises one line (Sft3dError) on a bad value."""
    if isinstance(opts, RunConfig):
        return opts
    cfg = load_config_file(opts.config)
    name = opts.dataset or cfg.dataset.get("name") or DEFAULT_DATASET
    root = opts.root or cfg.dataset.get("root")
    if root is None:
        raise ConfigError("no dataset root: pass --root PATH or set [dataset] root in a --config file")
    sequences = _sequences(opts, cfg)
    sets = parse_set(opts.sets)
    chosen = preset(name)
    params = resolve_params(chosen, cfg, {k: v for k, v in sets.items() if k != "dataset"})
    ref = dataset_ref(
        chosen.adapter.name, root, sequences, opts.on_bad_scan, preset=name, options=dataset_options(chosen, cfg, sets)
    )
    return RunConfig(opts, store_path(opts, cfg), ref, MappingProxyType(params))


def _sequences(opts: Options, cfg: FileConfig) -> list[str] | None:
    """``--sequences`` (comma-separated), else the config file's ``[dataset] sequences``; None: all."""
    if opts.sequences:
        sequences = [s.strip() for s in opts.sequences.split(",") if s.strip()]
    else:
        seqs = cfg.dataset.get("sequences")
        sequences = [str(s) for s in seqs] if seqs else None
    twice = sorted({s for s in sequences or () if sequences.count(s) > 1})
    if twice:
        raise ConfigError(f"--sequences {','.join(sequences)}: sequence {', '.join(twice)} given more than once")
    return sequences


def open_pipeline(opts: Options | RunConfig) -> Pipeline:
    """The Pipeline of a run configuration (options are resolved first); raises Sft3dError on bad options."""
    run = resolve_run(opts)
    pipe = Pipeline(Store(run.store), all_stages(), dict(run.params), run.dataset, versions=dict(library_versions()))
    return with_infer_model(pipe)


def dataset_options(chosen: Preset, cfg: FileConfig, sets: dict[str, dict[str, str]]) -> dict:
    """The reader's options as given: ``[dataset]`` keys of the config file other than
    name/root/sequences, then ``--set dataset.NAME=VALUE`` (which win). Each source is checked against
    the adapter's options here, so that a bad value names where it came from."""
    from ..data import reader_options

    a = chosen.adapter
    from_file = {k: v for k, v in cfg.dataset.items() if k not in DATASET_KEYS}
    from_sets = dict(sets.get("dataset", {}))
    if from_file:
        reader_options(a, from_file, str(cfg.path))
    if from_sets:
        reader_options(a, from_sets, "--set")
    return {**from_file, **from_sets}


def with_infer_model(pipe: Pipeline) -> Pipeline:
    """Fill in ``infer.model`` (default: this store's current ``train`` artifact, once complete) and the
    model's digest, so that an inference's fingerprint names the weights it ran."""
    p = pipe.params["infer"]
    model = p.model
    if not model:
        train = pipe.artifact("train")
        if not train.is_complete():
            return pipe  # nothing to run yet; `sft3d infer` says so
        model = str(train.unit_dir("model") / "model")
    from ..train.modelfile import model_digest  # importing it does not import torch

    path = Path(model).resolve()
    try:
        digest = model_digest(path)
    except InputError:
        # a damaged or foreign model: no digest, so nothing can run it; `sft3d infer` names the problem,
        # while status, verify and `run train --redo-unit model` (the fix) still work
        digest = ""
    pipe.params["infer"] = p.model_copy(update={"model": str(path), "model_digest": digest})
    return pipe
