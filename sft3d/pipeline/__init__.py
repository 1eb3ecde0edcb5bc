"""The pipeline engine: stages, fingerprints, an atomic artifact store, resumable execution, status.

It knows nothing of LiDAR; ``sft3d.stages`` declares the LiDAR stages on top of it.
"""

from .executors import ExecutorSpec
from .runner import Pipeline, Shard, StageStatus
from .stage import DatasetRef, Stage, StageContext
from .store import Artifact, Store

__all__ = [
    "Artifact",
    "DatasetRef",
    "ExecutorSpec",
    "Pipeline",
    "Shard",
    "Stage",
    "StageContext",
    "StageStatus",
    "Store",
]
