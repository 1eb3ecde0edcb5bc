"""Simulator speed: seconds per scan on one core (scene building reported apart), target ≤ 0.5 s.

python benchmarks/simulate.py [--scans 40] [--seeds 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from sft3d.sim.sensor import SensorModel  # noqa: E402
from sft3d.sim.street import street_scene  # noqa: E402
from sft3d.sim.writer import DT, render_sequence, write_sequence  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    t = Table(title=f"sft3d simulate: {args.scans} scans per sequence, one core")
    for col in ("seed", "scene build s", "render s / scan", "write s / scan (files)", "points / scan", "ground share"):
        t.add_column(col, justify="right")
    per_scan = []
    for seed in range(args.seeds):
        t0 = time.perf_counter()
        scene = street_scene(np.random.default_rng([seed, 0, 0]), args.scans, DT)
        build = time.perf_counter() - t0
        stats = []
        t0 = time.perf_counter()
        render_sequence(
            scene,
            SensorModel(),
            seed,
            0,
            lambda i, s: stats.append((len(s.points), np.isin(s.labels & 0xFFFF, [40, 44, 48, 72]).mean())),
        )
        render = (time.perf_counter() - t0) / args.scans
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            write_sequence(Path(tmp), "00", 0, args.scans, seed)
            total = (time.perf_counter() - t0) / args.scans
        per_scan.append(total)
        a = np.array(stats)
        t.add_row(
            str(seed), f"{build:.2f}", f"{render:.3f}", f"{total:.3f}", f"{a[:, 0].mean():.0f}", f"{a[:, 1].mean():.2f}"
        )
    Console().print(t)
    print(f"mean {np.mean(per_scan):.3f} s per written scan (scene build included), target ≤ 0.5 s")


if __name__ == "__main__":
    main()
