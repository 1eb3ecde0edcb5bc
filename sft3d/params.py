"""The base of every stage's typed parameters, and how a bad value becomes one line."""

from __future__ import annotations

import typing
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import ConfigError


class StageParams(BaseModel):
    """A stage's parameters: frozen, unknown keys rejected, every value checked when it is built.

    A stage module declares ``class Params(StageParams)`` beside its stage (``Stage.Params``)."""

    # nan, inf (or 1e999, which parses to inf) are never a parameter: rejected with the key, before
    # any fingerprint (which cannot hold them) or unit is computed
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


_WHAT = {
    "int_parsing": "expected an integer",
    "int_from_float": "expected an integer",
    "int_type": "expected an integer",
    "bool_parsing": "expected true or false",
    "bool_type": "expected true or false",
    "float_parsing": "expected a number",
    "float_type": "expected a number",
    "finite_number": "expected a finite number",
    "string_type": "expected a string",
    "tuple_type": "expected a list",
}


# pydantic's numeric constraints and how a bound reads (errors here, the parameter reference)
BOUND_SIGNS = (("ge", "≥"), ("gt", ">"), ("le", "≤"), ("lt", "<"))


def _allowed(err: Any) -> str:
    ctx = err.get("ctx") or {}
    kind = err["type"]
    if kind in _WHAT:
        return _WHAT[kind]
    if kind == "literal_error":
        return f"expected one of {ctx.get('expected')}"
    if kind == "too_short":
        return f"expected at least {ctx.get('min_length')} values, got {ctx.get('actual_length')}"
    if kind == "too_long":
        return f"expected at most {ctx.get('max_length')} values, got {ctx.get('actual_length')}"
    each = "each value " if len(err.get("loc") or ()) > 1 else ""  # a list's element: loc (key, index)
    for key, sign in BOUND_SIGNS:
        if key in ctx:
            return f"{each}must be {sign} {ctx[key]}"
    return str(err.get("msg", "not allowed")).removeprefix("Value error, ")


def _split_list(value: Any, typ: Any) -> Any:
    """``"8,16,27,16"`` (from ``--set``) → a list, for tuple-typed parameters."""
    if typing.get_origin(typ) is tuple and isinstance(value, str):
        text = value.strip().strip("[]()")
        return [v for v in (p.strip() for p in text.split(",")) if v]
    return value


def build(
    cls: type[StageParams], base: StageParams | None, changes: dict[str, Any], stage: str, source: str
) -> StageParams:
    """``cls`` with ``changes`` applied on ``base`` (or the defaults), or a ConfigError naming key, value
    and what is allowed."""
    fields = cls.model_fields
    for key in changes:
        if key in getattr(cls, "RETIRED", {}):  # a deleted option: say so, not only that it is unknown
            raise ConfigError(
                f"{source}: unknown parameter {stage}.{key}: deleted after 9a7dcdc (measured worse and kept "
                "off; its record is in docs/results/archive/): remove it"
            )
        if key not in fields:
            raise ConfigError(f"{source}: unknown parameter {stage}.{key} (known: {', '.join(fields)})")
    values = dict(base) if base is not None else {}
    values.update({k: _split_list(v, fields[k].annotation) for k, v in changes.items()})
    try:
        return cls(**values)
    except ValidationError as e:
        err = e.errors()[0]
        key = str(err["loc"][0]) if err.get("loc") else ""
        given = changes.get(key, values.get(key)) if key else changes
        where = f"{stage}.{key}={given}" if key else f"{stage} {given}"
        raise ConfigError(f"{source}: {where}: {_allowed(err)}") from None
