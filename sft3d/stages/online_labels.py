"""A trained model run online for ``infer``: the online parameters, the writing of one unit's labels
in the schema of ``link`` (``labels.zarr``: ragged ``track`` (N,) int32, ground 0, instances ≥ 1, over
the scans in attrs ``scans``) and the reader of those labels.

A unit is a whole sequence, or (``chunk_scans``) a chunk of consecutive scans, ``00/c0003``. A chunk's
run starts ``warmup_scans`` scans before the chunk, so scan t still sees only scans ≤ t and its queries
and tracks are warm when the chunk begins; it writes its own scans (``labels.zarr``, its own ids 1, 2, …)
and its labels of the warm-up's last scans (``shared.zarr``: the scans the chunk before wrote too).
The reader composes a chunked sequence: each chunk's ids are mapped onto the chunk before's by point
overlap on the shared scans, the others get fresh ids (:mod:`sft3d.ops.chunk_ids`)."""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from ..errors import PipelineError
from ..io.ragged import RaggedGroup, RaggedParts, RaggedWriter, offsets_from_counts
from ..ops.chunk_ids import chunk_id_map
from ..ops.tracking import OnlineOptions
from ..params import StageParams
from ..pipeline.stage import Reader, StageContext
from .common import chunk_bounds, parse_unit, units_on_disk

LABELS = "labels.zarr"
SHARED = "shared.zarr"  # a chunk's labels of the warm-up's last scans (its own ids), for the reader


class OnlineParams(StageParams):
    """How a trained model is run over a sequence, scan t seeing only scans ≤ t.

    Bounds: distances within 1 km of the sensor (split distances within 100 m, cells from 1 cm),
    memories within a sequence's scans (≤ 100,000)."""

    # added after artifacts were made, at the value that changes nothing: earlier artifacts stay current
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {
        "merge": 0.0,
        "link_join": 0.0,
        "link_join_cell": 0.5,
        # at these values every sequence is one unit, as before. Never change them (a chunked artifact made
        # at warmup_scans = 20 has no warmup_scans in its fingerprint)
        "chunk_scans": 0,
        "warmup_scans": 20,
    }

    jump: float = Field(10.0, gt=0, le=1000)  # metres: a query whose centroid moves further between scans gets a new id
    # "chain": scan t's output queries feed scan t+1 over the whole sequence (the paper's rule);
    # "hop": scan t+1 gets scan t's queries decoded from the learned ones (what training shows)
    carry: Literal["chain", "hop"] = "chain"
    # FPS-seeded models: a query slot (not ground's) that owns no voxel of a scan starts over, for the next
    # scan, on its coarse voxels farthest from the other queries (objects entering get queries), new id
    reseed: bool = True
    # "link" (sft3d's): each scan's segments linked to earlier ones, first by BEV hull IoU with the previous
    # scan's (as "++" links windows), then by centroid distance, the query's own id as fallback; "query": a
    # query keeps its id while its centroid does not jump (the paper's rule; split and link_* then unused).
    # (the two rules' scores: docs/results/notes/train_tiny.md)
    ids: Literal["query", "link"] = "link"
    link_iou: float = Field(0.3, gt=0, lt=1)  # the least BEV hull IoU that links two segments
    link_radius: float = Field(1.0, ge=0, le=1000)  # metres: then centroids closer than this link (0: hulls only)
    link_memory: int = Field(5, ge=0, le=100_000)  # scans an id may be missing and still be linked by its centroid
    # metres, > 0: a query's voxels split into the parts connected within this distance; the heaviest
    # keeps the query, each other is a segment of its own (0: one segment per query)
    split: float = Field(1.0, ge=0, le=100)
    # > 0, ids "link" only (like split): two queries whose masks each claim (logit > 0) at least this share
    # of the other's segment are one segment, the lower-numbered query's (0: off; labels only, the queries
    # carried are unchanged). The default's record: docs/results/dev/merge/merge.md
    merge: float = Field(0.7, ge=0, le=1)
    # > 0, ids "link" only: segments with at least this share of their points on the BEV cells
    # (link_join_cell) of one id of the previous scan are one segment (a large object's parts, won by several queries,
    # lie on the one id it had); 0: off. The default's record: docs/results/dev/link_join/link_join.md
    link_join: float = Field(0.3, ge=0, le=1)
    link_join_cell: float = Field(0.5, ge=0.01, le=100)  # metres: the BEV cells of link_join
    device: str = "cpu"
    # Scans per unit: 0 runs each sequence in one unit. N > 0 splits a sequence of more than N scans
    # into ceil(S / N) units of consecutive scans (sizes within one of each other), which run in
    # parallel; a sequence of at most N scans stays one unit.
    chunk_scans: int = Field(0, ge=0, le=1_000_000)
    # scans before a chunk that its run labels first (causal still: scan t sees scans ≤ t), so that its
    # queries and tracks are warm when the chunk begins; the last link_memory + 1 of them are kept, and
    # the reader maps the chunk's ids onto the chunk before's by their points there (0: every id of a
    # chunk is new). The first chunk has none before it. docs/results/notes/infer_chunks.md: how near
    # the whole sequence's scores chunks come.
    warmup_scans: int = Field(20, ge=0, le=100_000)

    def options(self) -> OnlineOptions:
        """The online run's options (the model's hand-over and the tracker's), as the kernels take them."""
        return OnlineOptions(
            jump=self.jump,
            carry=self.carry,
            reseed=self.reseed,
            ids=self.ids,
            link_iou=self.link_iou,
            link_radius=self.link_radius,
            link_memory=self.link_memory,
            split=self.split,
            merge=self.merge,
            join=self.link_join,
            join_cell=self.link_join_cell,
        )


class LabelsReader(Reader):
    """Per unit: ``labels.zarr`` (``track`` (N,) int32 over the scans in attrs ``scans``), as ``link``;
    a chunk's also ``shared.zarr``. ``labels`` reads a whole sequence, whether one unit or chunks."""

    def units_of(self, seq_id: str) -> list[str]:
        """The units that hold a sequence's labels, in scan order (read from disk: the first chunk says
        how many there are)."""
        return units_on_disk(self.unit_dir, seq_id, LABELS)

    def labels(self, seq_id: str) -> RaggedGroup | ChunkedLabels:
        """A sequence's labels over its kept scans (a chunked sequence's units composed, sequence-long ids)."""
        units = self.units_of(seq_id)
        if len(units) == 1:
            return RaggedGroup(self.unit_dir(units[0]) / LABELS)
        return ChunkedLabels([self.unit_dir(u) for u in units])


class ChunkedLabels:
    """A chunked sequence's labels read as one group (``attrs``, ``offsets``, ``n_scans``, ``scan``,
    ``[name]``, ``split`` as :class:`RaggedGroup`'s), each chunk's ids mapped onto sequence-long ones.

    The maps are made on opening from the shared scans only (a few scans per chunk); ``n_ids``: how
    many sequence-long ids there are (they are 1..n_ids)."""

    def __init__(self, unit_dirs: list[Path]):
        self.parts = RaggedParts([d / LABELS for d in unit_dirs], concat_attrs=("scans", "skipped"))
        self.path = self.parts.path
        self.attrs = {k: v for k, v in self.parts.attrs.items() if k != "chunk"}
        self.offsets = self.parts.offsets
        self._first = offsets_from_counts([g.n_scans for g in self.parts.parts])
        shared = [RaggedGroup(d / SHARED) if (d / SHARED).exists() else None for d in unit_dirs]
        self.luts, self.n_ids = _compose(self.parts.parts, shared)

    @property
    def n_scans(self) -> int:
        return self.parts.n_scans

    def names(self) -> list[str]:
        return self.parts.names()

    def scan(self, name: str, i: int) -> np.ndarray:
        values = self.parts.scan(name, i)
        if name != "track":
            return values
        k = int(np.searchsorted(self._first, i, side="right")) - 1
        return self.luts[k][values]

    def split(self, name: str) -> list[np.ndarray]:
        return [self.scan(name, i) for i in range(self.n_scans)]

    def __getitem__(self, name: str) -> np.ndarray:
        if name != "track":
            return self.parts[name]
        return np.concatenate([lut[g[name]] for lut, g in zip(self.luts, self.parts.parts)])


def _chunk_ids(g: RaggedGroup) -> tuple[int, int, np.ndarray, int]:
    """(born, n_local, kept, first scan of the chunk's run) from a chunk's attrs; one line naming the
    file when they are not there."""
    try:
        c = g.attrs["chunk"]
        ids = c["ids"]
        return (
            int(ids["born"]),
            int(ids["n_local"]),
            np.asarray(ids["kept"], dtype=np.int64),
            c["start"] - c["warmup_scans"],
        )
    except (KeyError, TypeError) as err:
        raise PipelineError(f"{g.path}: a chunk of infer's labels without its ids in attrs ({err})") from err


def _compose(groups: list[RaggedGroup], shared: list[RaggedGroup | None]) -> tuple[list[np.ndarray], int]:
    """Each chunk's map local id → sequence-long id (``chunk_id_map``), and the number of ids.

    A chunk whose run began at the sequence's first scan, after chunks that all did, ran exactly as
    the whole sequence's run up to its end: its ids are the whole run's and stay as they are."""
    where: dict[str, tuple[int, int]] = {}  # scan → (chunk, its index there)
    luts: list[np.ndarray] = []
    fresh, prefix = 1, True
    for k, g in enumerate(groups):
        born, n_local, kept, run_start = _chunk_ids(g)
        prefix = prefix and run_start == 0
        if prefix:
            lut = np.arange(n_local + 1, dtype=np.int32)
            fresh = max(fresh, n_local + 1)
        else:
            sh = shared[k]
            scans = [(i, where[s]) for i, s in enumerate(sh.attrs["scans"]) if s in where] if sh is not None else []
            local = [sh.scan("track", i) for i, _ in scans] if sh is not None else []
            prev = [luts[j][groups[j].scan("track", r)] for _, (j, r) in scans]
            lut, fresh = chunk_id_map(prev, local, born, n_local, kept, fresh)
        luts.append(lut)
        where.update((s, (k, r)) for r, s in enumerate(g.attrs["scans"]))
    return luts, fresh - 1


def _plan(p: OnlineParams, scan_ids: list[str], k: int | None) -> tuple[list[str], list[str], dict]:
    """(warm-up scans, own scans, chunk attrs) of unit k of a sequence (None: the whole sequence)."""
    if k is None:
        return [], list(scan_ids), {}
    bounds = chunk_bounds(len(scan_ids), p.chunk_scans)
    start, end = bounds[k]
    warmup = list(scan_ids[max(0, start - p.warmup_scans) : start])
    return (
        warmup,
        list(scan_ids[start:end]),
        {"index": k, "of": len(bounds), "start": start, "warmup_scans": len(warmup)},
    )


def label_sequence(ctx: StageContext, p: OnlineParams, model: Any, unit: str, out_dir: Path) -> dict:
    """Run ``model`` (an ``OnlineSegmenter``) online over unit ``unit`` (a sequence, or a chunk of one
    after its warm-up) of the context's dataset and write its labels to ``out_dir/labels.zarr`` (a
    chunk's of the shared scans to ``out_dir/shared.zarr``); the unit's stats (scans, ids, skipped,
    timing)."""
    from ..train import cpu_kernels
    from ..train.online import segment_sequence

    seq_id, k = parse_unit(unit)
    seq = ctx.dataset.sequence(seq_id)
    opened_skipped = len(seq.skipped)  # bad scans found on opening: the first unit lists them
    warmup, own, chunk = _plan(p, seq.scan_ids, k)
    attrs = {"stage": ctx.stage, "sequence": seq_id, "fingerprint": ctx.artifact.fp}
    writer = RaggedWriter(
        out_dir / LABELS, None, {"track": (np.int32, ())}, attrs | ({"chunk": chunk} if chunk else {})
    )
    names: list[str] = []
    warm_skipped = [0]

    def stream():  # readable scans in order (bad ones skipped by the dataset's policy)
        for scan, points, _ in seq.iter_scans(warmup):
            names.append(scan)
            yield points, seq.pose(scan)
        warm_skipped[0] = len(seq.skipped)  # bad warm-up scans belong to the unit before (listed there)
        for scan, points, _ in seq.iter_scans(own):
            names.append(scan)
            yield points, seq.pose(scan)

    shared: deque[tuple[str, np.ndarray]] = deque(maxlen=min(len(warmup), p.link_memory + 1))
    scans: list[str] = []
    ids: set[int] = set()
    born, seconds = 0, {"warmup": 0.0, "own": 0.0}
    own_set = set(own)
    t0 = time.perf_counter()
    for i, labels in enumerate(segment_sequence(model, stream(), p.options(), p.device)):
        if names[i] in own_set:
            ids.update(np.unique(labels[labels > 0]).tolist())
            writer.add(track=labels)
            scans.append(names[i])
            phase = "own"
        else:  # warm-up: ids 1..born are given out here
            born = max(born, int(labels.max(initial=0)))
            if shared.maxlen:
                shared.append((names[i], labels))
            phase = "warmup"
        t1 = time.perf_counter()
        seconds[phase] += t1 - t0
        t0 = t1
    skipped = (seq.skipped[:opened_skipped] if not k else []) + seq.skipped[warm_skipped[0] :]
    done = {"scans": scans, "skipped": skipped}  # known only now
    if chunk:
        kept = sorted(i for i in ids if i <= born)
        done["chunk"] = chunk | {"ids": {"born": born, "n_local": max([born, *ids]), "kept": kept}}
        if shared:
            _write_shared(out_dir / SHARED, list(shared), attrs)
    writer.group.attrs.update(done)
    writer.close()
    stats: dict[str, Any] = {
        "n_scans": len(scans),
        "n_ids": len(ids),
        "skipped": skipped,
        "timing": {
            "infer_s": round(seconds["own"], 3),
            "s_per_scan": round(seconds["own"] / max(len(scans), 1), 4),
            "cpu_kernels": cpu_kernels.active(p.device),
        },
    }
    if chunk:
        stats["chunk"] = chunk
        stats["timing"]["warmup_s"] = round(seconds["warmup"], 3)
    return stats


def _write_shared(path: Path, shared: list[tuple[str, np.ndarray]], attrs: dict) -> None:
    w = RaggedWriter(
        path, [len(v) for _, v in shared], {"track": (np.int32, ())}, attrs | {"scans": [s for s, _ in shared]}
    )
    for _, v in shared:
        w.add(track=v)
    w.close()


def summarize_labels(artifact, unit_stats: dict[str, dict]) -> dict:
    """Scans and ids over the artifact (a chunked sequence's ids counted once, as the reader composes them)."""
    n_ids = 0
    for seq_id in dict.fromkeys(parse_unit(u)[0] for u in unit_stats):
        units = [u for u in unit_stats if parse_unit(u)[0] == seq_id]
        n_ids += unit_stats[units[0]]["n_ids"] if len(units) == 1 else LabelsReader(artifact).labels(seq_id).n_ids
    return {"n_scans": int(sum(s["n_scans"] for s in unit_stats.values())), "n_ids": int(n_ids)}


def labels_scan_values(artifact, units):
    """(sequence, scan, (N,) int32 track) of every scan of the units' sequences, for ``eval``,
    ``export`` and ``view``."""
    for seq_id in dict.fromkeys(parse_unit(u)[0] for u in units):
        g = LabelsReader(artifact).labels(seq_id)
        for i, scan in enumerate(g.attrs["scans"]):
            yield seq_id, scan, g.scan("track", i)
