"""Scale-out, measured: the pseudo-label stages (ground → aggregate → cluster → link) on one fixed
simulated multi-sequence dataset with every executor, in one run: wall time, speed-up and efficiency.

    python benchmarks/scaling.py [--sequences 4] [--scans 40] [--window 20] [--root DIR] [--only dask,ray]

Each configuration runs in its own process on a fresh store (imports, cluster start-up and every
stage included: what `sft3d run link` costs). Every worker runs one thread (NUMBA_NUM_THREADS=1, as
the executors set), so the baseline is the serial run with one thread too; the plain serial run,
whose clustering uses numba's threads on every core, is shown beside it. Speed-up = baseline wall /
wall; efficiency = speed-up / workers. Every configuration must write the same link artifact
(byte-identical data files), checked here. On a 2-core machine 2 workers are the honest ceiling.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ONE_THREAD = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
STAGES = ("ground", "aggregate", "cluster", "link")
RECORDS = ("unit.json", "manifest.json", "fingerprint.json")

# (label, executor, workers, environment of the main process)
CONFIGS = [
    ("serial, 1 thread (baseline)", "serial", 1, ONE_THREAD),
    ("serial, numba threads", "serial", 1, {}),
    ("local processes -j 2", "local", 2, {}),
    ("Dask LocalCluster, 1 worker", "dask", 1, {}),
    ("Dask LocalCluster, 2 workers", "dask", 2, {}),
    ("Ray, 1 CPU", "ray", 1, {}),
    ("Ray, 2 CPUs", "ray", 2, {}),
]


class StageClock:
    """A Progress that keeps each stage's wall time."""

    def __init__(self) -> None:
        self.t0: dict[str, float] = {}
        self.wall: dict[str, float] = {}

    def stage_start(self, stage, total, done, where):
        self.t0[stage] = time.perf_counter()

    def unit_done(self, stage, unit, record, computed):
        pass

    def stage_end(self, stage, message):
        self.wall[stage] = time.perf_counter() - self.t0[stage]

    def message(self, text):
        pass


def _digest(artifact_dir: Path) -> str:
    """One hash over the artifact's data files (not its records, which hold timings and pids)."""
    h = hashlib.sha256()
    for p in sorted(artifact_dir.rglob("*")):
        rel = p.relative_to(artifact_dir)
        if p.is_file() and rel.parts[0] not in (".tmp", ".locks") and p.name not in RECORDS:
            h.update(str(rel).encode() + p.read_bytes())
    return h.hexdigest()[:16]


def _worker(kind: str, jobs: int, root: str, store: str, window: int) -> None:
    from sft3d.app.project import Options, open_pipeline
    from sft3d.pipeline import ExecutorSpec

    t0 = time.perf_counter()
    pipe = open_pipeline(
        Options(store=store, root=root, sets=(f"aggregate.window={window}", f"aggregate.stride={window}"))
    )
    clock = StageClock()
    pipe.run("link", ExecutorSpec(kind=kind, jobs=jobs), progress=clock)
    wall = time.perf_counter() - t0
    units = {s: pipe.artifact(s).manifest()["n_units"] for s in STAGES}
    print(
        json.dumps(
            {"wall_s": wall, "stages": clock.wall, "units": units, "digest": _digest(pipe.artifact("link").path)}
        )
    )


def _run(kind: str, jobs: int, env: dict, root: Path, store: Path, window: int) -> dict:
    r = subprocess.run(
        [sys.executable, __file__, "--worker", kind, str(jobs), str(root), str(store), str(window)],
        capture_output=True,
        text=True,
        env=dict(os.environ, **env),
    )
    if r.returncode:
        raise SystemExit(f"{kind} -j {jobs} failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--scans", type=int, default=40, help="scans per sequence")
    ap.add_argument("--window", type=int, default=20, help="aggregate.window = aggregate.stride (scans)")
    ap.add_argument("--root", type=Path, help="a simulated dataset to use instead of simulating one")
    ap.add_argument(
        "--only", help="executor kinds to run, e.g. 'dask,ray' (the one-thread serial baseline always runs)"
    )
    ap.add_argument("--worker", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        kind, jobs, root, store, window = args.worker
        _worker(kind, int(jobs), root, store, int(window))
        return

    from rich.console import Console
    from rich.table import Table

    from sft3d.sim.writer import simulate

    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        root = args.root
        if root is None:
            root = tmp / "sim"
            t0 = time.perf_counter()
            simulate(root, args.sequences, args.scans, seed=0)
            print(
                f"simulated {args.sequences} × {args.scans} scans in {time.perf_counter() - t0:.0f} s", file=sys.stderr
            )
        results = []
        kinds = set(args.only.split(",")) if args.only else {c[1] for c in CONFIGS}
        configs = [c for i, c in enumerate(CONFIGS) if i == 0 or c[1] in kinds]
        for k, (label, kind, jobs, env) in enumerate(configs):
            res = _run(kind, jobs, env, root, tmp / f"store{k}", args.window)
            print(f"{label}: {res['wall_s']:.1f} s", file=sys.stderr)
            results.append((label, jobs, res))

    base = results[0][2]
    units = base["units"]
    title = (
        f"pseudo-labels (ground → link) on {args.sequences} simulated sequences × {args.scans} scans, "
        f"{args.window}-scan windows ({', '.join(f'{s} {units[s]}' for s in STAGES)} units), {os.cpu_count()} cores"
    )
    t = Table(title=title)
    for col in ("executor", "workers", "wall s", *(f"{s} s" for s in STAGES), "speed-up", "efficiency", "same bytes"):
        t.add_column(col, justify="left" if col == "executor" else "right")
    for label, jobs, res in results:
        speed = base["wall_s"] / res["wall_s"]
        t.add_row(
            label,
            str(jobs),
            f"{res['wall_s']:.1f}",
            *(f"{res['stages'].get(s, 0.0):.1f}" for s in STAGES),
            f"{speed:.2f}×",
            f"{speed / jobs:.0%}",
            "yes" if res["digest"] == base["digest"] else "NO",
        )
    Console(width=160).print(t)


if __name__ == "__main__":
    main()
