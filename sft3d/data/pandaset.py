"""PandaSet: parameter presets and evaluation rules (the reader of its files is not written yet)."""

from __future__ import annotations

from .base import EvalRules
from .registry import Adapter

ADAPTER = Adapter(
    name="pandaset",
    dataset=None,
    presets={"pandaset": {"aggregate": {"ego_radius": 0.0}}},  # points are already in the world frame
    rules={"*": EvalRules(ignore_classes=(), no_instance=())},  # every predicted label counts
    description="PandaSet (presets and rules only)",
)
