"""Parquet tables with schemas defined as code (explicit arrow types), readable by pandas, polars, duckdb."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

# One row per scan of a sequence, written by the ground stage.
SCANS_SCHEMA = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("scan", pa.string(), nullable=False),
        pa.field("n_points", pa.int64(), nullable=False),
        pa.field("n_ground", pa.int64(), nullable=False),
        # Confusion counts against the dataset's ground classes; null when the scan has no labels.
        pa.field("tp", pa.int64()),
        pa.field("fp", pa.int64()),
        pa.field("fn", pa.int64()),
    ],
    metadata={"table": "scans"},
)


# One row per segment of a window, written by the cluster stage.
SEGMENTS_SCHEMA = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("window", pa.int32(), nullable=False),
        pa.field("segment", pa.int32(), nullable=False),  # window-local id, 1..K by size
        pa.field("n_points", pa.int64(), nullable=False),
        pa.field("n_scans", pa.int32(), nullable=False),  # scans of the window it has points in
        pa.field("first_scan", pa.string(), nullable=False),
        pa.field("last_scan", pa.string(), nullable=False),
    ],
    metadata={"table": "segments"},
)

# One row per window-local segment, written by the link stage: which sequence-long track it became.
LINKS_SCHEMA = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("window", pa.int32(), nullable=False),
        pa.field("segment", pa.int32(), nullable=False),
        pa.field("track", pa.int32(), nullable=False),
        pa.field("linked", pa.bool_(), nullable=False),  # continues a track of the previous window
        pa.field("iou", pa.float64()),  # of the link that continued it (null for new tracks)
    ],
    metadata={"table": "links"},
)

# One row per evaluated sequence plus one "all" row, written by `sft3d eval`.
METRICS_SCHEMA = pa.schema(
    [
        pa.field("scope", pa.string(), nullable=False),  # a sequence id, or "all"
        pa.field("s_assoc_temp", pa.float64()),
        pa.field("iou_star", pa.float64()),
        pa.field("s_assoc", pa.float64()),
        pa.field("s_assoc_temp_filtered", pa.float64()),
        pa.field("iou_star_filtered", pa.float64()),
        pa.field("s_assoc_filtered", pa.float64()),
        pa.field("n_gt", pa.int64(), nullable=False),
        pa.field("n_gt_filtered", pa.int64(), nullable=False),
        pa.field("n_scans", pa.int64(), nullable=False),
        pa.field("source", pa.string(), nullable=False),  # e.g. "stage cluster 1a2b3c4d5e6f" or "dir /path"
        pa.field("dataset_root", pa.string(), nullable=False),
        pa.field("evaluated_at", pa.float64(), nullable=False, metadata={"unit": "unix seconds"}),
    ],
    metadata={"table": "metrics"},
)


def write_table(path: Path, rows: dict[str, list], schema: pa.Schema) -> None:
    """Write column lists as Parquet with ``schema``; no dictionary encoding for float columns."""
    table = pa.Table.from_pydict(rows, schema=schema)
    no_dict = [f.name for f in schema if pa.types.is_floating(f.type)]
    pq.write_table(
        table, str(path), compression="zstd",
        use_dictionary=[f.name for f in schema if f.name not in no_dict],
    )


def read_table(path: Path) -> pa.Table:
    return pq.read_table(str(path))
