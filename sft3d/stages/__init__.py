"""The LiDAR stages, declared over the engine. ``STAGES`` is the pipeline graph in order."""

from __future__ import annotations

from ..pipeline.stage import Stage
from .ground import GroundStage


def all_stages() -> dict[str, Stage]:
    stages = [GroundStage()]
    return {s.name: s for s in stages}


__all__ = ["all_stages"]
