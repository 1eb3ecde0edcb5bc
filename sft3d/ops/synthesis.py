"""The two ways ``synth`` builds a synthetic window, one placement strategy per mode.

A strategy says what a base scan contributes (``base_scan``), which frame the objects are read in
(``recorded``) and where they go (``place``); ``place_objects`` adds what both modes share (an empty
database, a window without valid ground). ``synth``'s ``run_unit`` reads the arrays, calls these and
writes; ``compose_scan`` (``ops.placement``) then builds each scan alike in both modes.

- ``PaperPlacement`` (SFT3D's PCSS, ``ops.pcss``): a base scan keeps its ground points only, objects
  keep their recorded place relative to their sensor, up to ``n_objects`` per scan.
- ``ScenePlacement`` (sft3d's extension, ``ops.placement``): a base scan keeps its whole scene, and
  ``n_objects`` are tried per window on random valid cells with a random yaw and scale, clear of it.

Everything is plain numpy; positions in metres in the base sequence frame, poses (4, 4) sensor →
sequence frame."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from .bev import pack_cells, unpack_cells
from .frames import to_frame
from .pcss import RecordedSnippet, place_recorded
from .placement import Placement, SceneFrame, place
from .validmap import ValidMapLookup


@dataclass(frozen=True)
class ObjectSnippets:
    """The object database as a strategy reads it: per object the (F, 5) BEV boxes of its frames — in
    its object frame (``recorded = False``) or where they were recorded, in its source sequence frame
    (``recorded = True``, then also the (F, 4, 4) poses of the scans that saw them and the (2,) origin
    of its object frame there)."""

    boxes: list[np.ndarray]
    poses: list[np.ndarray] | None = None
    origins: list[np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.boxes)


@dataclass(frozen=True)
class BaseScan:
    """What one base scan puts into its synthetic scan: ``points`` (N, 4) float32 and ``labels`` (N,)
    int32 in its sensor frame, its ``pose`` (4, 4), and ``obstacles`` (K, 2) the centres of the BEV
    cells its kept non-ground points occupy (sequence frame), which placed objects must keep clear of."""

    points: np.ndarray
    labels: np.ndarray
    pose: np.ndarray
    obstacles: np.ndarray


@dataclass(frozen=True)
class Placed:
    """A window's placements and how they came about: rejections by reason, notes for the user, the
    objects sampled, and (paper mode) per scan the (L,) objects tried for entry and entries accepted."""

    placements: list[Placement]
    reasons: dict[str, int]
    notes: list[str]
    n_sampled: int
    requested: np.ndarray | None = None
    accepted: np.ndarray | None = None


class PlacementStrategy(Protocol):
    @property
    def mode(self) -> str:
        """``synth.mode``'s value for this strategy."""
        ...

    @property
    def n_objects(self) -> int:
        """Objects asked for (per scan or per window, as the strategy counts them)."""
        ...

    @property
    def recorded(self) -> bool:
        """True: objects are read where they were recorded (boxes, points and poses in their source
        sequence frame); False: in their object frame (x, y from its origin, z above the local ground)."""
        ...

    def base_scan(self, points: np.ndarray, labels: np.ndarray, ground: np.ndarray, pose: np.ndarray) -> BaseScan:
        """The base scan's (N, 4) points, (N,) track labels, (N,) bool ground mask and pose → what it keeps."""
        ...

    def place(
        self,
        objects: ObjectSnippets,
        window: list[BaseScan],
        valid: list[ValidMapLookup],
        rng: np.random.Generator,
        first_instance: int,
    ) -> Placed:
        """Objects placed into the window (its base scans and their ValidMaps), ids from ``first_instance``."""
        ...


@dataclass(frozen=True)
class PaperPlacement:
    """PCSS as the paper describes it: at most ``n_objects`` per scan, boxes padded by ``box_padding``
    metres in the collision test; ``snippets = False``: each object one frame (its first) in one scan."""

    n_objects: int
    box_padding: float
    snippets: bool = True
    mode: ClassVar[str] = "paper"
    recorded: ClassVar[bool] = True

    def base_scan(self, points: np.ndarray, labels: np.ndarray, ground: np.ndarray, pose: np.ndarray) -> BaseScan:
        """The ground points only, all labelled 0 (ground); nothing for objects to keep clear of."""
        return BaseScan(points[ground], np.zeros(int(ground.sum()), np.int32), pose, np.zeros((0, 2)))

    def place(self, objects, window, valid, rng, first_instance) -> Placed:
        notes = []
        if self.n_objects > len(objects):  # each object is tried at most once per scan
            notes.append(
                f"N_s = {self.n_objects} objects per scan asked for, the database holds {len(objects)}: "
                f"every N_s ≥ {len(objects)} places the same objects"
            )
        assert objects.poses is not None and objects.origins is not None, "paper mode reads recorded objects"
        snippets = []
        for boxes, poses, origin in zip(objects.boxes, objects.poses, objects.origins):
            kept = list(range(len(boxes))) if self.snippets else [0]
            snippets.append(RecordedSnippet(boxes[kept], poses[kept], origin))
        base_poses = np.stack([b.pose for b in window])
        placements, reasons, per_scan = place_recorded(
            snippets, base_poses, valid, self.n_objects, self.box_padding, rng, first_instance
        )
        return Placed(placements, reasons, notes, int(per_scan.requested.sum()), per_scan.requested, per_scan.accepted)


@dataclass(frozen=True)
class ScenePlacement:
    """sft3d's extension: ``n_objects`` tried per window (with replacement beyond the database), each
    scaled by a factor drawn in ``scale_range``, at least ``ego_clearance`` metres from the sensor and
    clear of the base scene rasterised in ``obstacle_cell``-metre cells; ``snippets = False``: each
    object one frame (its first) in one scan."""

    n_objects: int
    scale_range: tuple[float, float]
    ego_clearance: float
    obstacle_cell: float
    snippets: bool = True
    mode: ClassVar[str] = "scene"
    recorded: ClassVar[bool] = False

    def base_scan(self, points: np.ndarray, labels: np.ndarray, ground: np.ndarray, pose: np.ndarray) -> BaseScan:
        """The whole scan with its pseudo-labels; its non-ground points (label ≠ 0) occupy BEV cells."""
        xy = to_frame(points, pose)[labels != 0, :2]
        occupied = unpack_cells(np.unique(pack_cells(np.floor(xy / self.obstacle_cell))))
        return BaseScan(points, labels, pose, (occupied + 0.5) * self.obstacle_cell)

    def place(self, objects, window, valid, rng, first_instance) -> Placed:
        notes = []
        replace = self.n_objects > len(objects)
        if replace:
            notes.append(
                f"{self.n_objects} objects asked for, the database holds {len(objects)}: sampled with replacement"
            )
        order = rng.choice(len(objects), size=self.n_objects, replace=replace)
        boxes = objects.boxes if self.snippets else [b[:1] for b in objects.boxes]
        frames = [SceneFrame(v, b.obstacles, self.obstacle_cell, b.pose[:2, 3].copy()) for b, v in zip(window, valid)]
        placements, reasons = place(boxes, order, frames, rng, self.scale_range, self.ego_clearance, first_instance)
        return Placed(placements, reasons, notes, self.n_objects)


def place_objects(
    strategy: PlacementStrategy,
    objects: ObjectSnippets,
    window: list[BaseScan],
    valid: list[ValidMapLookup],
    rng: np.random.Generator,
    first_instance: int,
) -> Placed:
    """``strategy.place``, unless there is nothing to place (an empty database) or nowhere to place it
    (no scan of the window has a valid cell): then no placements and a note saying why."""
    if len(objects) == 0:
        return Placed([], {}, ["the object database is empty: no objects placed"], 0)
    if all(len(v.keys) == 0 for v in valid):
        return Placed([], {}, ["no base scan of this window has valid ground: no objects placed"], strategy.n_objects)
    return strategy.place(objects, window, valid, rng, first_instance)
