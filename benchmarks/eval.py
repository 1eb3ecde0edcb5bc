"""Evaluation speed: S_assoc^temp, IoU*, S_assoc (unfiltered and filtered) over 4071 scans of ~125k
points (SemanticKITTI validation size), streaming from .label / .seg files, one core. Target ≤ 2 min.

    python benchmarks/eval.py [--scans 4071]

The scans are 8 simulated scans repeated through symlinks (so the files come from the page cache, as
they do after the first pass over a dataset); predictions are the ground truth with a share of every
object relabelled, so the scores are far from trivial.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=4071)
    args = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    from sft3d.data.semantickitti import SemanticKitti
    from sft3d.eval.rules import evaluate, predictions_from_dir, rules_for
    from sft3d.sim.writer import simulate

    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        simulate(tmp / "src", 1, 8, seed=0)
        src = tmp / "src" / "sequences" / "00"
        dst = tmp / "data" / "sequences" / "00"
        pred = tmp / "pred" / "00"
        for d in (dst / "velodyne", dst / "labels", pred, tmp / "pred_src"):
            d.mkdir(parents=True)
        rng = np.random.default_rng(0)
        for i in range(8):  # predictions: instance ids, every object with a tenth of its points moved away
            lab = np.fromfile(src / "labels" / f"{i:06d}.label", dtype=np.uint32)
            inst = (lab >> 16).astype(np.int32)
            p = np.where(inst > 0, inst, -1)
            flip = (inst > 0) & (rng.random(len(p)) < 0.1)
            p[flip] = 10_000 + inst[flip] % 7
            p.tofile(tmp / "pred_src" / f"{i:06d}.seg")
        for i in range(args.scans):
            k = i % 8
            (dst / "velodyne" / f"{i:06d}.bin").symlink_to(src / "velodyne" / f"{k:06d}.bin")
            (dst / "labels" / f"{i:06d}.label").symlink_to(src / "labels" / f"{k:06d}.label")
            (pred / f"{i:06d}.seg").symlink_to(tmp / "pred_src" / f"{k:06d}.seg")
        poses = (src / "poses.txt").read_text().splitlines()
        (dst / "poses.txt").write_text("".join(poses[i % 8] + "\n" for i in range(args.scans)))
        (dst / "calib.txt").symlink_to(src / "calib.txt")

        ds = SemanticKitti(tmp / "data")
        n_points = sum(ds.sequence("00").n_points(s) for s in ds.sequence("00").scan_ids[:8]) / 8
        list(predictions_from_dir(tmp / "pred", ds))[:0]  # warm the page cache of the listing
        t0 = time.perf_counter()
        acc = evaluate(ds, predictions_from_dir(tmp / "pred", ds), rules_for("semantickitti"))
        scores = acc.scores()
        wall = time.perf_counter() - t0
    t = Table(title=f"sft3d eval: {args.scans} scans × {n_points:.0f} points, one core")
    for col in ("wall s", "ms / scan", "S_assoc^temp", "IoU*", "S_assoc", "S_assoc^temp filt.", "S_assoc filt."):
        t.add_column(col, justify="right")
    t.add_row(
        f"{wall:.1f}",
        f"{1e3 * wall / args.scans:.1f}",
        *(
            f"{scores[k]:.4f}"
            for k in ("s_assoc_temp", "iou_star", "s_assoc", "s_assoc_temp_filtered", "s_assoc_filtered")
        ),
    )
    Console().print(t)
    print(f"target: 4071 scans in ≤ 120 s → {'met' if wall * 4071 / args.scans <= 120 else 'missed'}")


if __name__ == "__main__":
    main()
