"""Canonical JSON and the content fingerprint of a stage's output."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any


def to_jsonable(obj: Any) -> Any:
    """Plain JSON types for dataclasses, parameter models (``model_dump``), tuples, paths and numpy scalars, recursively."""
    if hasattr(obj, "model_dump") and not isinstance(obj, type):  # a typed parameter model
        return to_jsonable(obj.model_dump())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"non-finite float {obj!r} cannot be fingerprinted")
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalar
        return to_jsonable(obj.item())
    return obj


def canonical_json(obj: Any) -> str:
    """One byte string per value: sorted keys, no whitespace, no NaN."""
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def fingerprint(doc: Any) -> str:
    """sha256 hex digest of the canonical JSON of ``doc``."""
    return hashlib.sha256(canonical_json(doc).encode("utf-8")).hexdigest()
