"""The LiDAR stages, declared over the engine. ``STAGES`` is the pipeline graph in order."""

from __future__ import annotations

from ..pipeline.stage import Stage
from .aggregate import AggregateStage
from .cluster import ClusterStage
from .ground import GroundStage
from .infer import InferStage
from .link import LinkStage
from .objects import ObjectsStage
from .pretrain import PretrainStage
from .synth import SynthStage
from .train import TrainStage
from .validmap import ValidMapStage


def all_stages() -> dict[str, Stage]:
    stages = [
        GroundStage(),
        AggregateStage(),
        ClusterStage(),
        LinkStage(),
        ValidMapStage(),
        ObjectsStage(),
        SynthStage(),
        PretrainStage(),
        TrainStage(),
        InferStage(),
    ]
    return {s.name: s for s in stages}


__all__ = ["all_stages"]
