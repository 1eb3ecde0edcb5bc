"""Synthetic sequences: seconds per synthetic scan at N_s = 600 on one core (occlusion included),
target ≤ 0.25 s, and how many of the 600 sampled objects are accepted.

    python benchmarks/synth.py [--scans 80] [--seeds 3] [--root DIR --store DIR]

Without --root it simulates an 80-scan sequence, runs the pseudo-label stages and builds the object
database first (not timed); then it times the synth stage's unit for several seeds.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=80)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("--root")
    ap.add_argument("--store")
    args = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    from sft3d.app.project import Options, open_pipeline
    from sft3d.sim.writer import simulate

    with tempfile.TemporaryDirectory() as tmp:
        root = args.root or str(Path(tmp) / "sim")
        store = args.store or str(Path(tmp) / "store")
        if not args.root:
            simulate(Path(root), 1, args.scans, seed=0)
        base = open_pipeline(Options(store=store, root=root))
        base.run("objects")
        n_db = base.artifact("objects").manifest()["summary"]["n_objects"]
        t = Table(title=f"sft3d synth: N_s = 600, {args.length}-scan sequences, one core (database: {n_db} objects)")
        for col in (
            "seed",
            "s / synthetic scan",
            "accepted / 600",
            "pasted points / scan",
            "hidden base points / scan",
        ):
            t.add_column(col, justify="right")
        per_scan = []
        for seed in range(args.seeds):
            pipe = open_pipeline(
                Options(store=store, root=root, sets=(f"synth.seed={seed}", f"synth.length={args.length}"))
            )
            ctx = pipe.context("synth")
            out = Path(tmp) / f"out{seed}"
            out.mkdir()
            t0 = time.perf_counter()
            stats = pipe.stages["synth"].run_unit(ctx, "s000", out)
            dt = (time.perf_counter() - t0) / stats["n_scans"]
            per_scan.append(dt)
            t.add_row(
                str(seed),
                f"{dt:.3f}",
                str(stats["n_accepted"]),
                f"{stats['pasted_points'] / stats['n_scans']:.0f}",
                f"{stats['hidden_base_points'] / stats['n_scans']:.0f}",
            )
    Console().print(t)
    print(f"mean {sum(per_scan) / len(per_scan):.3f} s per synthetic scan (target ≤ 0.25 s)")


if __name__ == "__main__":
    main()
