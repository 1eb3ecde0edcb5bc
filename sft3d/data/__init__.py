"""Dataset adapters: one module per on-disk format (its reader, presets and evaluation rules),
found by ``registry``. Adding a dataset = one new module here (or a plugin module, see registry)."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, InputError
from ..pipeline.safefs import NAME_RULE, is_name
from ..pipeline.stage import DatasetRef
from .base import BAD_SCAN_POLICIES, Dataset, EvalRules, Sequence
from .registry import Adapter, Preset, adapter, adapters, module_of, preset, presets, register


def open_dataset(identity: dict, options: dict) -> Dataset:
    """Open a dataset from its fingerprinted identity (module-level, so it pickles into workers)."""
    a = adapter(identity["adapter"], options.get("adapter_module"))
    return _reader(a)(
        identity["root"],
        identity["sequences"],
        on_bad_scan=options.get("on_bad_scan", "fail"),
        **identity.get("options", {}),
    )


def reader_options(a: Adapter, given: dict | None, source: str = "--set") -> dict:
    """The adapter's reader options from ``given`` (``--set dataset.NAME=VALUE``, ``[dataset]`` keys),
    validated against its ``options`` model; {} for an adapter that takes none."""
    given = dict(given or {})
    if a.options is None:
        if given:
            raise ConfigError(f"{source}: dataset {a.name!r} takes no options (got dataset.{next(iter(given))})")
        return {}
    from ..params import build

    return dict(build(a.options, None, given, "dataset", source))


def check_sequence_name(name: str, root: Path) -> None:
    """A sequence name becomes a unit name and a folder of every artifact and export: a folder called
    ``a b``, ``.hid`` or ``-x`` is refused with one line before anything runs."""
    if not is_name(name):
        raise InputError(
            root, f"sequence {name!r}: not usable as a sequence name ({NAME_RULE}); rename the folder or leave it out"
        )


def _reader(a: Adapter):
    if a.dataset is None:
        raise ConfigError(f"dataset {a.name!r}: its presets exist, its reader is not written yet")
    return a.dataset


def dataset_ref(
    adapter_name: str,
    root: str | Path,
    sequences: list[str] | None,
    on_bad_scan: str = "fail",
    preset: str | None = None,
    options: dict | None = None,
) -> DatasetRef:
    """Resolve the dataset (absolute root, the actual sequence list, the reader's options as it
    resolved them) into a ``DatasetRef``; ``preset`` (default: the adapter's name) picks the
    dataset's conventions, e.g. its evaluation rules."""
    if on_bad_scan not in BAD_SCAN_POLICIES:
        raise ConfigError(f"--on-bad-scan must be one of {', '.join(BAD_SCAN_POLICIES)}, got {on_bad_scan!r}")
    a = adapter(adapter_name)
    opts = reader_options(a, options)
    for s in sequences or ():
        check_sequence_name(s, Path(root))
    ds = _reader(a)(Path(root).resolve(), sequences, on_bad_scan=on_bad_scan, **opts)
    for s in ds.sequence_ids:
        check_sequence_name(s, ds.root)
    identity: dict = {"adapter": a.name, "root": str(ds.root), "sequences": list(ds.sequence_ids)}
    if a.options is not None:  # only adapters with options carry them (older identities unchanged)
        identity["options"] = dict(ds.options)
    options = {"on_bad_scan": on_bad_scan, "preset": preset or a.name}
    if module_of(a.name) and not module_of(a.name).startswith(__name__ + "."):
        options["adapter_module"] = module_of(a.name)  # a plugin: worker processes import it
    return DatasetRef(identity=identity, opener=open_dataset, options=options, same_data=("adapter", "root"))


def preset_ref(
    name: str, root: str | Path, sequences: list[str] | None, on_bad_scan: str = "fail", options: dict | None = None
) -> DatasetRef:
    """The ``DatasetRef`` of dataset preset ``name`` (e.g. ``sim``, read by the semantickitti adapter)."""
    return dataset_ref(preset(name).adapter.name, root, sequences, on_bad_scan, preset=name, options=options)


__all__ = [
    "Adapter",
    "Dataset",
    "EvalRules",
    "Preset",
    "Sequence",
    "adapter",
    "adapters",
    "dataset_ref",
    "open_dataset",
    "preset",
    "preset_ref",
    "presets",
    "reader_options",
    "register",
]
