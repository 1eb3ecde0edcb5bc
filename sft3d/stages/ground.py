"""Stage ``ground``: Patchwork++ on every scan in its own sensor frame → a per-point ground mask.

Patchwork++ adapts its thresholds from call to call, so a sequence's scans run in order inside one
unit (``stateful = true``, the reference's behaviour) and a resumed run redoes the whole unit, giving
the same masks. By default that unit is the whole sequence. With ``chunk_scans = N`` a sequence of
more than N scans is split into units of at most N consecutive scans (``00/c0000``, ``00/c0001``, …),
each of which first runs the ``warmup_scans`` scans before it through Patchwork++ without writing them,
so that its thresholds start near where the whole-sequence run has them (docs/results/notes/ground_chunks.md:
how near).

Writes per unit ``<unit>/ground.zarr`` (``ground``: (N,) bool over the concatenated scans,
``offsets``: (S+1,) int64; attrs list the scans and skipped files, a chunk's also ``chunk``) and
``<unit>/scans.parquet``. Downstream stages read a sequence through ``GroundReader.group``, which
composes a chunked sequence's units into one sequence.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from ..io.ragged import RaggedGroup, RaggedParts, RaggedWriter
from ..io.tables import SCANS_SCHEMA, read_table, write_table
from ..ops.ground import UNSCORED_CLASSES, ground_confusion, make_segmenter, prf
from ..ops.labels import GROUND_CLASSES
from ..params import StageParams
from ..pipeline.stage import Stage, StageContext
from .common import (
    ChunkedReader,  # sequence_units re-exported (tests import it from here)
    chunk_bounds,
    dataset_chunk_units,
    parse_unit,
    sequence_units,  # noqa: F401
)

Sectors = Annotated[int, Field(ge=1, le=1000)]
Rings = Annotated[int, Field(ge=1, le=100)]
Elevation = Annotated[float, Field(ge=-10, le=10)]
Flatness = Annotated[float, Field(ge=0, le=10)]
ClassId = Annotated[int, Field(ge=0, le=65_535)]


class GroundParams(StageParams):
    """The ground method and its parameters: Patchwork++'s names as in ``pypatchworkpp.Parameters``
    (defaults = the library's).

    Distances in metres, angles in degrees; the zone model is centred on the sensor.

    Bounds: what a LiDAR on a vehicle or a mast can be (heights and thresholds within 10 m, ranges
    within 1 km, angles within ±90°, 16-bit intensities and class ids) and what keeps a call short (the
    plane fit costs ≈ 1.1 ms per iteration on a 124k-point scan: 0.13 s at the bound of 100). The C++
    code sizes its zone model for exactly 4 zones and 4 rings of interest (fixed arrays, read and
    written out of bounds for other counts): hence the fixed counts and the lists of 4 values.
    """

    # the segmenter (ops.ground.GROUND_METHODS); the paper ran Patchwork (v1) on SemanticKITTI, which
    # has no Python package: sft3d runs Patchwork++ everywhere (docs/guide/stages.md: how they differ)
    method: Literal["patchworkpp"] = "patchworkpp"
    sensor_height: float = Field(1.723, gt=0, le=10)
    # plane-fit iterations per patch (converged after the library's 3)
    num_iter: int = Field(3, ge=1, le=100)
    num_lpr: int = Field(20, ge=1, le=10_000)  # lowest points per patch averaged for the seed height
    num_min_pts: int = Field(10, ge=1, le=10_000)  # patches with fewer points are not ground
    th_seeds: float = Field(0.125, ge=0, le=10)  # metres
    th_dist: float = Field(0.125, gt=0, le=10)  # metres
    th_seeds_v: float = Field(0.25, ge=0, le=10)  # metres
    th_dist_v: float = Field(0.1, gt=0, le=10)  # metres
    max_range: float = Field(80.0, gt=0, le=1000)  # metres (automotive LiDARs reach 200–300 m)
    min_range: float = Field(2.7, ge=0, le=1000)  # metres, < max_range
    uprightness_thr: float = Field(0.707, ge=0, le=1)
    adaptive_seed_selection_margin: float = Field(-1.2, ge=-10, le=10)  # × sensor_height
    RNR_ver_angle_thr: float = Field(-15.0, ge=-90, le=90)  # degrees
    RNR_intensity_thr: float = Field(0.2, ge=0, le=65_535)
    # Not initialised by the Python binding (reads garbage if left unset), so set explicitly.
    intensity_thr: float = Field(0.0, ge=0, le=65_535)
    # patches remembered for the adaptive thresholds (8 bytes each)
    max_flatness_storage: int = Field(1000, ge=1, le=1_000_000)
    max_elevation_storage: int = Field(1000, ge=1, le=1_000_000)  # as max_flatness_storage
    enable_RNR: bool = True
    enable_RVPF: bool = True
    enable_TGR: bool = True
    num_zones: int = Field(4, ge=4, le=4)  # the C++ code's zone model has exactly 4 zones
    num_rings_of_interest: int = Field(4, ge=1, le=4)  # the C++ code keeps 4 rings' thresholds
    # per zone (4 values); a patch is one ring × one sector of a zone
    num_sectors_each_zone: tuple[Sectors, ...] = Field((16, 32, 54, 32), min_length=4, max_length=4)
    num_rings_each_zone: tuple[Rings, ...] = Field((2, 4, 4, 4), min_length=4, max_length=4)  # per zone (4 values)
    # per ring of interest (4 values), metres relative to the sensor; adapted from scan to scan
    elevation_thr: tuple[Elevation, ...] = Field((0.0, 0.0, 0.0, 0.0), min_length=4, max_length=4)
    # per ring of interest (4 values), a patch's smallest covariance eigenvalue (m²); adapted from scan to scan
    flatness_thr: tuple[Flatness, ...] = Field((0.0, 0.0, 0.0, 0.0), min_length=4, max_length=4)
    # True: one Patchwork++ object per sequence, scans in order, so its thresholds adapt from scan to
    # scan as in the reference. False: a fresh object per scan (every scan independent of the others).
    stateful: bool = True
    # Scans per unit: 0 runs each sequence in one unit. N > 0 splits a sequence of more than N scans
    # into ceil(S / N) units of consecutive scans (sizes within one of each other), which run in
    # parallel; a sequence of at most N scans stays one unit.
    chunk_scans: int = Field(0, ge=0, le=1_000_000)
    # scans before a chunk that Patchwork++ sees first, unwritten, so that its adaptive thresholds
    # approach the whole-sequence run's (stateful only; the first chunk has none before it)
    warmup_scans: int = Field(100, ge=0, le=100_000)
    # Classes counted as ground when scoring against labels (the dataset's own class ids: the presets
    # of nuScenes and PandaSet name theirs), and classes left out of that score (no ground truth).
    # Class ids are 16-bit (the semantic half of a SemanticKITTI label).
    ground_classes: tuple[ClassId, ...] = GROUND_CLASSES
    unscored_classes: tuple[ClassId, ...] = UNSCORED_CLASSES

    # added after artifacts were made: at these values every sequence is one unit, as before. Never
    # change them (a chunked artifact made at warmup_scans = 100 has no warmup_scans in its fingerprint)
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {"chunk_scans": 0, "warmup_scans": 100}

    @model_validator(mode="after")
    def _ranges(self) -> GroundParams:
        if self.min_range >= self.max_range:
            raise ValueError(f"ground.min_range ({self.min_range}) must be < ground.max_range ({self.max_range})")
        return self


GROUP = "ground.zarr"
SCANS_TABLE = "scans.parquet"


class GroundReader(ChunkedReader):
    """Per unit: ``ground.zarr`` (``ground`` (N,) bool, ragged over the kept scans; attrs ``scans``,
    ``skipped``, a chunk's ``chunk``) and ``scans.parquet`` (one row per scan: points, ground points,
    confusion counts). ``group``, ``scans`` and ``scans_table`` read a whole sequence, whether it is
    one unit or several chunks."""

    UNIT_FILE = GROUP

    def group(self, seq_id: str) -> RaggedGroup | RaggedParts:
        """A sequence's masks over its kept scans (a chunked sequence's units composed in order)."""
        units = self.units_of(seq_id)
        if len(units) == 1:
            return RaggedGroup(self.unit_dir(units[0]) / GROUP)
        return RaggedParts([self.unit_dir(u) / GROUP for u in units], concat_attrs=("scans", "skipped"))

    def scans(self, seq_id: str) -> list[str]:
        """The scans the stage kept (bad ones skipped), in order."""
        return list(self.group(seq_id).attrs["scans"])

    def scans_table(self, seq_id: str):
        """The per-scan table of a sequence (its chunks' rows in order)."""
        import pyarrow as pa

        tables = [self.unit_table(u) for u in self.units_of(seq_id)]
        return tables[0] if len(tables) == 1 else pa.concat_tables(tables)

    def unit_table(self, unit: str):
        """The per-scan table of one unit (a sequence or a chunk)."""
        return read_table(self.unit_dir(unit) / SCANS_TABLE)


class GroundStage(Stage):
    name = "ground"
    upstream = ()
    code_version = 1
    Params = GroundParams
    Reader = GroundReader
    description = "Patchwork++ ground segmentation per scan, in the sensor frame"

    def units(self, ctx: StageContext) -> list[str]:
        return dataset_chunk_units(ctx, ctx.params.chunk_scans)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:  # noqa: C901
        params: GroundParams = ctx.params
        seq_id, k = parse_unit(unit)
        seq = ctx.dataset.sequence(seq_id)
        opened_skipped = len(seq.skipped)  # bad scans found on opening: the first unit lists them
        own, warmup, chunk_attrs = seq.scan_ids, [], {}
        if k is not None:
            bounds = chunk_bounds(len(seq.scan_ids), params.chunk_scans)
            start, end = bounds[k]
            own = seq.scan_ids[start:end]
            if params.stateful:
                warmup = seq.scan_ids[max(0, start - params.warmup_scans) : start]
            chunk_attrs = {"chunk": {"index": k, "of": len(bounds), "start": start, "warmup_scans": len(warmup)}}
        segment = make_segmenter(params) if params.stateful else None
        t0 = time.perf_counter()
        for _scan, points, _labels in seq.iter_scans(warmup):  # thresholds adapt; nothing is written
            segment(points)
        warmup_s = time.perf_counter() - t0
        warm_skipped = len(seq.skipped)  # bad warm-up scans belong to the unit before (listed there)
        # masks go to disk as they come: a 4,541-scan sequence is 560 M points
        writer = RaggedWriter(
            out_dir / GROUP,
            None,
            {"ground": (np.bool_, ())},
            {"stage": self.name, "sequence": seq_id, "fingerprint": ctx.artifact.fp, **chunk_attrs},
            capacity=sum(seq.n_points(s) for s in own),
        )
        n_points = n_ground = 0
        rows: dict[str, list] = {f.name: [] for f in SCANS_SCHEMA}
        scans: list[str] = []
        tp_all = fp_all = fn_all = 0
        patchwork_s = 0.0
        for scan, points, labels in seq.iter_scans(own, with_labels=True):
            if segment is None or not params.stateful:
                segment = make_segmenter(params)
            t0 = time.perf_counter()
            mask = segment(points)
            patchwork_s += time.perf_counter() - t0
            writer.add(ground=mask)
            scan_ground = int(np.count_nonzero(mask))
            n_points += len(mask)
            n_ground += scan_ground
            scans.append(scan)
            conf = (
                ground_confusion(mask, labels, params.ground_classes, params.unscored_classes)
                if labels is not None
                else (None,) * 3  # an unlabelled scan (no labels, or a sweep between key frames)
            )
            if labels is not None:
                tp_all, fp_all, fn_all = tp_all + conf[0], fp_all + conf[1], fn_all + conf[2]
            for key, value in zip(
                ("sequence", "scan", "n_points", "n_ground", "tp", "fp", "fn"),
                (seq_id, scan, len(mask), scan_ground, *conf),
            ):
                rows[key].append(value)
        skipped = (seq.skipped[:opened_skipped] if not k else []) + seq.skipped[warm_skipped:]
        writer.group.attrs.update({"scans": scans, "skipped": skipped})  # known only now
        writer.close()
        write_table(out_dir / SCANS_TABLE, rows, SCANS_SCHEMA)
        stats: dict[str, Any] = {
            "n_scans": len(scans),
            "n_points": n_points,
            "n_ground": n_ground,
            "ground_share": round(n_ground / n_points if n_points else 0.0, 6),
            "skipped": skipped,
            "timing": {"patchwork_s": round(patchwork_s, 4)},
        }
        if chunk_attrs:
            stats.update(chunk_attrs)
            stats["timing"]["warmup_s"] = round(warmup_s, 4)
        if seq.has_labels and scans:
            stats["confusion"] = {"tp": tp_all, "fp": fp_all, "fn": fn_all}
            stats.update(prf(tp_all, fp_all, fn_all))
        return stats

    def summarize(self, ctx: StageContext, unit_stats: dict[str, dict]) -> dict:
        n_points = sum(s["n_points"] for s in unit_stats.values())
        n_ground = sum(s["n_ground"] for s in unit_stats.values())
        out = {
            "n_scans": sum(s["n_scans"] for s in unit_stats.values()),
            "n_points": n_points,
            "ground_share": round(n_ground / n_points, 6) if n_points else 0.0,
            "n_skipped": sum(len(s.get("skipped", [])) for s in unit_stats.values()),
        }
        conf = [s["confusion"] for s in unit_stats.values() if "confusion" in s]
        if conf:
            tp, fp, fn = (sum(c[k] for c in conf) for k in ("tp", "fp", "fn"))
            out["ground_vs_labels"] = {"tp": tp, "fp": fp, "fn": fn, **prf(tp, fp, fn)}
        return out

    def inspect_extra(self, artifact, units):
        """Per-scan ground share and, with labels, precision / recall / F1."""
        import pyarrow as pa

        reader = GroundReader(artifact)
        tables = [reader.unit_table(u) for u in units]
        if not tables:
            return {}
        t = pa.concat_tables(tables).to_pydict()
        per_scan = {
            "sequence": t["sequence"],
            "scan": t["scan"],
            "n_points": t["n_points"],
            "ground_share": [round(g / n, 4) for g, n in zip(t["n_ground"], t["n_points"])],
        }
        if any(v is not None for v in t["tp"]):
            scores = [prf(tp, fp, fn) if tp is not None else {} for tp, fp, fn in zip(t["tp"], t["fp"], t["fn"])]
            for k in ("precision", "recall", "f1"):
                per_scan[k] = [round(s[k], 4) if s else None for s in scores]
        return {"per_scan": per_scan}

    def scan_values(self, artifact, units):
        reader = GroundReader(artifact)
        for unit in units:
            g = RaggedGroup(reader.unit_dir(unit) / GROUP)
            for i, scan in enumerate(g.attrs["scans"]):
                yield parse_unit(unit)[0], scan, g.scan("ground", i).astype(np.int32)
