"""Pseudo-labels per 40-scan window: the reference configuration (UNIT's 4D-Seg script: hdbscan with
its default approximate tree, one process) against sft3d's default (aggregate + cluster stages, both
cores), in one run, on a simulated window and on a stand-in made by cycling the six real scans with
their own poses. Prints wall time, peak RSS, their ratio and S_assoc^temp against ground truth, and
for sft3d the seconds its units spent hashing the files they wrote (the digests, recorded by each
unit at commit) and their share of the wall time (budget: 2 %).

    python benchmarks/pseudolabels.py [--only sim|real] [--scans 40]

Each configuration runs in its own process (peak RSS is per process); the ground stage runs first and
is shared (not timed: both configurations need the same Patchwork++ masks).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _worker(kind: str, root: str, store: str, out: str) -> None:
    from sft3d.app.project import Options, open_pipeline

    pipe = open_pipeline(Options(store=store, root=root))
    t0 = time.perf_counter()
    digest_s = 0.0
    if kind == "sft3d":
        pipe.run("cluster")
        labels = pipe.reader("cluster").segments("00/w0000")["segment"]
        # what the digests of the units it wrote cost (hashed at commit, recorded in each unit)
        for stage in ("aggregate", "cluster"):
            units = pipe.artifact(stage).manifest()["units"].values()
            digest_s += sum(u["timing"].get("digest_s", 0.0) for u in units)
    else:
        from reference_4dseg import reference_window

        ds = pipe.dataset.open()
        seq = ds.sequence("00")
        gg = pipe.reader("ground").group("00")  # the masks composed from the stage's units (chunked or not)
        scans = gg.attrs["scans"]
        pts = [np.fromfile(seq.scan_file(s), dtype=np.float32).reshape(-1, 4) for s in scans]
        labels = reference_window(pts, [seq.pose(s) for s in scans], gg.split("ground"), approx=(kind == "reference"))
    wall = time.perf_counter() - t0
    np.save(out, labels.astype(np.int32))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"wall_s": wall, "peak_rss_mb": rss, "digest_s": digest_s}))


def _s_assoc_temp(root: Path, labels: np.ndarray) -> float:
    from sft3d.data.semantickitti import SemanticKitti
    from sft3d.eval.rules import add_scan, rules_for
    from sft3d.ops.association import AssociationEval

    seq = SemanticKitti(root).sequence("00")
    acc = AssociationEval(min_points=(0,))
    start = 0
    for s in seq.scan_ids:
        lab = seq.labels(s)
        add_scan(acc, rules_for("semantickitti"), "00", lab, labels[start : start + len(lab)])
        start += len(lab)
    return acc.scores()["s_assoc_temp"]


def _run(kind: str, root: Path, store: Path, tmp: Path, jobs_env: dict) -> dict:
    out = tmp / f"{kind}.npy"
    env = dict(os.environ, **jobs_env)
    r = subprocess.run(
        [sys.executable, __file__, "--worker", kind, str(root), str(store), str(out)],
        capture_output=True,
        text=True,
        env=env,
    )
    if r.returncode:
        raise SystemExit(r.stderr)
    res = json.loads(r.stdout.strip().splitlines()[-1])
    res["s_assoc_temp"] = _s_assoc_temp(root, np.load(out))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=["sim", "real"])
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--worker", nargs=4, metavar=("KIND", "ROOT", "STORE", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--exact-reference", action="store_true", help="also time hdbscan with the exact tree")
    args = ap.parse_args()
    if args.worker:
        _worker(*args.worker)
        return

    from _data import SHARED_KITTI, cycled_tree
    from rich.console import Console
    from rich.table import Table

    from sft3d.app.project import Options, open_pipeline
    from sft3d.sim.writer import simulate

    table = Table(title=f"pseudo-labels for one {args.scans}-scan window (2 cores; reference on one process)")
    for col in ("data", "configuration", "wall s", "peak RSS MB", "speed-up", "S_assoc^temp", "digests"):
        table.add_column(col, justify="left" if col in ("data", "configuration") else "right")
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        datasets = []
        if args.only in (None, "sim"):
            simulate(tmp / "sim", 1, args.scans, seed=0)
            datasets.append(("simulated", tmp / "sim"))
        if args.only in (None, "real"):
            if SHARED_KITTI.is_dir():
                datasets.append(("6 real scans cycled", cycled_tree(SHARED_KITTI, tmp / "real", args.scans)))
            else:
                print(f"skipping the real stand-in: {SHARED_KITTI} not found")
        kinds = ["reference"] + (["reference-exact"] if args.exact_reference else []) + ["sft3d"]
        for name, root in datasets:
            store = tmp / f"store-{root.name}"
            open_pipeline(Options(store=str(store), root=str(root))).run("ground")
            results = {}
            for kind in kinds:
                results[kind] = _run(kind, root, store, tmp, {})
            base = results["reference"]["wall_s"]
            for kind in kinds:
                r = results[kind]
                label = {
                    "reference": "reference (hdbscan, approximate tree)",
                    "reference-exact": "reference, exact tree",
                    "sft3d": "sft3d default",
                }[kind]
                table.add_row(
                    name,
                    label,
                    f"{r['wall_s']:.1f}",
                    f"{r['peak_rss_mb']:.0f}",
                    f"{base / r['wall_s']:.1f}×",
                    f"{r['s_assoc_temp']:.4f}",
                    f"{r['digest_s']:.3f} s ({100 * r['digest_s'] / r['wall_s']:.2f} %)" if kind == "sft3d" else "",
                )
    Console().print(table)


if __name__ == "__main__":
    main()
