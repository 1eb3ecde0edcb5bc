"""Ground stage overhead: sft3d's `ground` stage end to end (reading, validation, Patchwork++, Zarr and
Parquet writes, manifest) against bare pypatchworkpp on the same scans, in one run.

    python benchmarks/ground.py --root ../shared/data/semkitti-seq00-0to5 [--scans 60] [--repeats 5]

The real scans are cycled into a longer sequence (symlinks in a temporary folder, nothing copied) so
that per-run costs weigh as little as in a real sequence of thousands of scans. Prints per-scan times
(median over repeats) and the overhead; target ≤ 20 %.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from _data import cycled_tree
from rich.console import Console
from rich.table import Table

from sft3d.app.project import Options, open_pipeline
from sft3d.ops.ground import make_patchwork
from sft3d.stages.ground import GroundParams


def bare_patchwork(scans: list[np.ndarray]) -> float:
    """Seconds for one Patchwork++ object over the scans in order (data already in memory)."""
    pp = make_patchwork(GroundParams())
    t0 = time.perf_counter()
    for pts in scans:
        pp.estimateGround(pts)
        pp.getGroundIndices()
    return time.perf_counter() - t0


def sft3d_stage(root: Path, store: Path) -> float:
    """Seconds for `sft3d run ground` on a fresh store, in process (imports already warm)."""
    t0 = time.perf_counter()
    pipe = open_pipeline(Options(store=str(store), root=str(root)))
    pipe.run("ground")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--root", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/semkitti-seq00-0to5"
    )
    ap.add_argument("--scans", type=int, default=60, help="length of the cycled sequence")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = cycled_tree(args.root, Path(tmp) / "data", args.scans)
        pipe = open_pipeline(Options(store=str(Path(tmp) / "probe"), root=str(root)))
        ds = pipe.dataset.open()
        scans = [seq.points(s) for seq in map(ds.sequence, ds.sequence_ids) for s in seq.scan_ids]
        n = len(scans)
        sft3d_stage(root, Path(tmp) / "warmup")  # imports, page cache
        bare, ours = [], []
        for r in range(args.repeats):
            bare.append(bare_patchwork(scans) / n)
            ours.append(sft3d_stage(root, Path(tmp) / f"run{r}") / n)

    b, o = statistics.median(bare), statistics.median(ours)
    t = Table(title=f"ground: {n} scans (the scans of {args.root.name} cycled), median of {args.repeats} runs")
    for col in ("configuration", "ms / scan", "scans / s", "vs bare"):
        t.add_column(col, justify="right" if col != "configuration" else "left")
    t.add_row("bare pypatchworkpp (in memory)", f"{1e3 * b:.2f}", f"{1 / b:.1f}", "1.00")
    t.add_row("sft3d run ground (I/O + store)", f"{1e3 * o:.2f}", f"{1 / o:.1f}", f"{o / b:.2f}")
    Console().print(t)
    print(f"overhead: {100 * (o / b - 1):+.1f} % (target ≤ 20 %)")


if __name__ == "__main__":
    main()
