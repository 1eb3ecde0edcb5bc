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
