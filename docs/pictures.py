"""Regenerate the README's pictures: python docs/pictures.py (writes docs/img/*.png)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from sft3d.data.semantickitti import SemanticKitti
from sft3d.sim.writer import simulate
from sft3d.viz.bev import save_bev

OUT = Path(__file__).resolve().parent / "img"


def simulated_scan() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        simulate(Path(tmp), n_sequences=1, n_scans=1, seed=0)
        seq = SemanticKitti(tmp).sequence("00")
        pts, lab = seq.points("000000"), seq.labels("000000")
        sem = lab & 0xFFFF
        inst = (lab >> 16).astype(np.int64)
        ground = np.isin(sem, [40, 44, 48, 49, 60, 72])
        values = np.where(inst > 0, inst, np.where(ground, 0, -1))
        save_bev(OUT / "sim_scan.png", pts, values, extent=45,
                 title="simulated scan (sft3d simulate --seed 0), ground truth instances", dpi=90)


if __name__ == "__main__":
    simulated_scan()
    for p in sorted(OUT.glob("*.png")):
        print(p, p.stat().st_size // 1024, "kB")
