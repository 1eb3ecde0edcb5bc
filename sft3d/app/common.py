"""What several workflows share: the "run X first" guard and per-point values of a stage."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from ..errors import PipelineError
from ..pipeline import Pipeline
from ..stages.protocols import PointValues


def require_complete(pipe: Pipeline, stage: str) -> None:
    """Raise one line when ``stage`` is not complete for the current configuration."""
    if not pipe.artifact(stage).is_complete():
        raise PipelineError(
            f"{stage} is {pipe.status_of(stage).label()} for the current configuration: run `sft3d run {stage}` first"
        )


def point_values(pipe: Pipeline, stage: str, verb: str = "export") -> Iterator[tuple[str, str, np.ndarray]]:
    """``(sequence, scan, (N,) int32)`` of a complete stage that has per-point values."""
    require_complete(pipe, stage)
    st = pipe.stages[stage]
    if not isinstance(st, PointValues):
        raise PipelineError(f"stage {stage!r} has no per-point output to {verb}")
    return st.scan_values(pipe.artifact(stage), pipe.units(stage))
