"""The resolved configuration as TOML that ``--config`` reads back (a small writer: tables of scalars
and lists, which is all a configuration holds)."""

from __future__ import annotations

import json
import math
from typing import Any


def toml_value(v: Any) -> str:
    """One value as TOML writes it (bool, int, finite float, str, list of those)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"non-finite value {v!r} has no TOML form")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string is a JSON string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__} {v!r}")


def dumps(doc: dict[str, Any], header: str = "") -> str:
    """Top-level scalars first, then one ``[table]`` per dict value (None values are left out)."""
    lines = [f"# {line}" for line in header.splitlines()]
    scalars = {k: v for k, v in doc.items() if not isinstance(v, dict) and v is not None}
    for k, v in scalars.items():
        lines.append(f"{k} = {toml_value(v)}")
    for name, table in doc.items():
        if isinstance(table, dict):
            lines.append("")
            lines.append(f"[{name}]")
            for k, v in table.items():
                if v is not None:
                    lines.append(f"{k} = {toml_value(v)}")
    return "\n".join(lines) + "\n"
