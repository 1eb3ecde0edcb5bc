"""Ground stage overhead: sft3d's `ground` stage end to end (reading, validation, Patchwork++, scoring
against the labels, Zarr and Parquet writes, digests, manifest) against bare pypatchworkpp on the same
scans, in one run.

    python benchmarks/ground.py --root ../shared/data/semkitti-seq00-0to5 [--scans 240] [--repeats 7]

The real scans are cycled into a longer sequence (symlinks in a temporary folder, nothing copied) so
that per-run costs weigh as little as in a real sequence of thousands of scans. Each repeat runs bare
Patchwork++ and the stage back to back (alternating which goes first); the ratio is the median of
the per-repeat ratios, so that a slow moment of a shared machine slows both sides of one pair. The
stage is split into Patchwork++'s own calls inside it (from its unit record) and everything else;
CPU time is the process's; page faults (minor, per scan) are counted because memory handed back to
the system and faulted in again slows Patchwork++ and shows in that count whatever else the machine
runs (the stage's run includes its one-off costs: store, first unit). Target: the stage within 1.2× of bare Patchwork++. A third row runs the
same Patchwork++ loop reading each scan's files from disk first (what a plain script pays), so the
price of the store itself (validation, scoring, Zarr/Parquet, digests, manifest) shows apart from
reading the data.

The stage runs in this process with its imports warm: starting `sft3d` costs a fixed time per
command on top (the last line measures it on a complete store), which a real sequence of thousands
of scans does not notice.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from _data import cycled_tree
from rich.console import Console
from rich.table import Table

from sft3d.app.project import Options, open_pipeline
from sft3d.ops.ground import make_patchwork
from sft3d.stages.ground import GroundParams

TARGET = 1.2


def minor_faults() -> int:
    """This process's minor page faults so far: memory handed back and faulted in again shows here,
    whatever else runs on the machine (timings do not)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def bare_patchwork(scans: Iterable[np.ndarray]) -> tuple[float, float, int]:
    """(wall s, CPU s, minor page faults) of one Patchwork++ object over the scans in order, including
    whatever producing them costs (a list: data already in memory; ``read_scans``: reading the files)."""
    pp = make_patchwork(GroundParams())
    t0, c0, f0 = time.perf_counter(), time.process_time(), minor_faults()
    for pts in scans:
        pp.estimateGround(pts)
        pp.getGroundIndices()
    return time.perf_counter() - t0, time.process_time() - c0, minor_faults() - f0


def read_scans(bins: list[Path], labels: list[Path]) -> Iterator[np.ndarray]:
    """Each scan's points read from its .bin, its .label read too: what a plain script pays before any
    store, validation or digest."""
    for b, lab in zip(bins, labels):
        np.fromfile(lab, dtype=np.uint32)
        yield np.fromfile(b, dtype=np.float32).reshape(-1, 4)


def sft3d_stage(root: Path, store: Path) -> dict[str, float]:
    """`sft3d run ground` on a fresh store, in process (imports already warm): wall and CPU seconds,
    and from the unit records the seconds spent in Patchwork++ and in hashing the files."""
    t0, c0, f0 = time.perf_counter(), time.process_time(), minor_faults()
    pipe = open_pipeline(Options(store=str(store), root=str(root)))
    pipe.run("ground")
    wall, cpu, faults = time.perf_counter() - t0, time.process_time() - c0, minor_faults() - f0
    units = pipe.artifact("ground").manifest()["units"].values()
    return {
        "wall": wall,
        "cpu": cpu,
        "faults": faults,
        "patchwork": sum(u["timing"]["patchwork_s"] for u in units),
        "digest": sum(u["timing"].get("digest_s", 0.0) for u in units),
    }


def startup_s(root: Path, store: Path) -> float:
    """Seconds of `sft3d run ground` as a command on a store where the stage is complete: starting
    the interpreter, imports, configuration, fingerprints, the freshness check."""
    t0 = time.perf_counter()
    subprocess.run(
        [
            str(Path(sys.executable).with_name("sft3d")),
            "run",
            "ground",
            "--root",
            str(root),
            "--store",
            str(store),
            "-q",
        ],
        check=True,
        capture_output=True,
    )
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--root", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/semkitti-seq00-0to5"
    )
    ap.add_argument("--scans", type=int, default=240, help="length of the cycled sequence")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = cycled_tree(args.root, Path(tmp) / "data", args.scans)
        pipe = open_pipeline(Options(store=str(Path(tmp) / "probe"), root=str(root)))
        ds = pipe.dataset.open()
        scans = [seq.points(s) for seq in map(ds.sequence, ds.sequence_ids) for s in seq.scan_ids]
        n = len(scans)
        seq_dir = root / "sequences" / "00"
        bins = sorted((seq_dir / "velodyne").glob("*.bin"))
        labels = [seq_dir / "labels" / f"{b.stem}.label" for b in bins]
        sft3d_stage(root, Path(tmp) / "warmup")  # imports, page cache
        bare, reading, ours = [], [], []
        for r in range(args.repeats):
            if r % 2:
                ours.append(sft3d_stage(root, Path(tmp) / f"run{r}"))
                reading.append(bare_patchwork(read_scans(bins, labels)))
                bare.append(bare_patchwork(scans))
            else:
                bare.append(bare_patchwork(scans))
                reading.append(bare_patchwork(read_scans(bins, labels)))
                ours.append(sft3d_stage(root, Path(tmp) / f"run{r}"))
        start = statistics.median(startup_s(root, Path(tmp) / "warmup") for _ in range(3))

    def ms(values) -> float:
        return 1e3 * statistics.median(values) / n

    ratios = [o["wall"] / b[0] for o, b in zip(ours, bare)]
    cpu_ratios = [o["cpu"] / b[1] for o, b in zip(ours, bare)]
    ratio = statistics.median(ratios)
    t = Table(title=f"ground: {n} scans (the scans of {args.root.name} cycled), median of {args.repeats} runs")

    def faults(values) -> str:
        return f"{statistics.median(values) / n:.0f}"

    cols = ("configuration", "wall ms / scan", "CPU ms / scan", "vs bare (wall)", "vs bare (CPU)", "page faults / scan")
    for col in cols:
        t.add_column(col, justify="right" if col != "configuration" else "left")
    t.add_row(
        "bare pypatchworkpp (in memory)",
        f"{ms(b[0] for b in bare):.2f}",
        f"{ms(b[1] for b in bare):.2f}",
        "1",
        "1",
        faults(b[2] for b in bare),
    )
    read_ratios = [o["wall"] / b[0] for o, b in zip(ours, reading)]
    t.add_row(
        "bare pypatchworkpp reading .bin + .label",
        f"{ms(b[0] for b in reading):.2f}",
        f"{ms(b[1] for b in reading):.2f}",
        f"{statistics.median(b[0] / a[0] for a, b in zip(bare, reading)):.3f}",
        f"{statistics.median(b[1] / a[1] for a, b in zip(bare, reading)):.3f}",
        faults(b[2] for b in reading),
    )
    t.add_row(
        "sft3d run ground (I/O + store)",
        f"{ms(o['wall'] for o in ours):.2f}",
        f"{ms(o['cpu'] for o in ours):.2f}",
        f"{ratio:.3f}",
        f"{statistics.median(cpu_ratios):.3f}",
        faults(o["faults"] for o in ours),
    )
    t.add_row("  of which Patchwork++ calls", f"{ms(o['patchwork'] for o in ours):.2f}", "", "", "")
    t.add_row("  of which the rest", f"{ms(o['wall'] - o['patchwork'] for o in ours):.2f}", "", "", "")
    t.add_row("  of which digests", f"{ms(o['digest'] for o in ours):.3f}", "", "", "")
    Console().print(t)
    print(
        f"overhead: {100 * (ratio - 1):+.1f} % (per-repeat ratios {min(ratios):.3f}–{max(ratios):.3f}; "
        f"target ≤ {TARGET}×: {'met' if ratio <= TARGET else 'NOT met'})"
    )
    print(
        f"against the reading script: {100 * (statistics.median(read_ratios) - 1):+.1f} % "
        "(the store, validation, scoring and digests alone)"
    )
    print(f"starting the command (`sft3d run ground` on a complete store): {start:.2f} s, once per command")


if __name__ == "__main__":
    main()
