"""Regenerate the README's pictures (docs/img/*.png, each < 300 kB):

    python docs/pictures.py [--root data/sim] [--store artifacts]

Uses the pseudo-labels and synthetic sequences of that store (running the stages if needed).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


from sft3d.data.semantickitti import SemanticKitti
from sft3d.project import Options, open_pipeline
from sft3d.sim.writer import simulate
from sft3d.viz.bev import save_bev
from sft3d.viz.views import build_views, ground_truth_values, render_png

OUT = Path(__file__).resolve().parent / "img"


def simulated_scan() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        simulate(Path(tmp), n_sequences=1, n_scans=1, seed=0)
        seq = SemanticKitti(tmp).sequence("00")
        pts, lab = seq.points("000000"), seq.labels("000000")
        values = ground_truth_values(lab)
        save_bev(OUT / "sim_scan.png", pts, values, extent=45,
                 title="simulated scan (sft3d simulate --seed 0), ground truth instances", dpi=90)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default="data/sim")
    ap.add_argument("--store", default="artifacts")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    simulated_scan()
    pipe = open_pipeline(Options(store=args.store, root=args.root, sets=("synth.n_sequences=2",)))
    pipe.run("synth")
    render_png(build_views(pipe, "link", "00", "60", beside_gt=True), OUT / "pseudolabels_vs_gt.png", extent=40, dpi=80)
    render_png(build_views(pipe, "synth", "s000", "20", boxes=True), OUT / "synthetic_scan.png", extent=30, dpi=80)
    for p in sorted(OUT.glob("*.png")):
        print(p, p.stat().st_size // 1024, "kB")


if __name__ == "__main__":
    main()
