"""Dataset adapters: one module per on-disk format, all behind ``sft3d.data.base``'s interface."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
from ..pipeline.stage import DatasetRef
from .base import BAD_SCAN_POLICIES, Dataset, Sequence

ADAPTERS = ("semantickitti", "synthetic")


def _adapter_class(name: str):
    if name == "semantickitti":
        from .semantickitti import SemanticKitti
        return SemanticKitti
    if name == "synthetic":
        from .synthetic import SyntheticDataset
        return SyntheticDataset
    raise ConfigError(f"no dataset adapter {name!r} (available: {', '.join(ADAPTERS)})")


def open_dataset(identity: dict, options: dict) -> Dataset:
    """Open a dataset from its fingerprinted identity (module-level, so it pickles into workers)."""
    cls = _adapter_class(identity["adapter"])
    return cls(identity["root"], identity["sequences"], on_bad_scan=options.get("on_bad_scan", "fail"))


def dataset_ref(adapter: str, root: str | Path, sequences: list[str] | None, on_bad_scan: str = "fail",
                preset: str | None = None) -> DatasetRef:
    """Resolve the dataset (absolute root, the actual sequence list) into a ``DatasetRef``; ``preset``
    (default: the adapter's name) picks the dataset's conventions, e.g. its evaluation rules."""
    if on_bad_scan not in BAD_SCAN_POLICIES:
        raise ConfigError(f"--on-bad-scan must be one of {', '.join(BAD_SCAN_POLICIES)}, got {on_bad_scan!r}")
    cls = _adapter_class(adapter)
    ds = cls(Path(root).resolve(), sequences, on_bad_scan=on_bad_scan)
    identity = {"adapter": adapter, "root": str(ds.root), "sequences": list(ds.sequence_ids)}
    return DatasetRef(identity=identity, opener=open_dataset,
                      options={"on_bad_scan": on_bad_scan, "preset": preset or adapter},
                      same_data=("adapter", "root"))


__all__ = ["ADAPTERS", "Dataset", "Sequence", "dataset_ref", "open_dataset"]
