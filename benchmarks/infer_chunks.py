"""infer in chunks against the whole sequence: the scores (``sft3d eval --pred-stage infer``) of one model
run over whole sequences and in chunks of ``--chunks`` scans after warm-ups of ``--warmups`` scans.

    python benchmarks/infer_chunks.py --root data/sim_dev --model models/tiny \\
        --chunks 40 80 --warmups 0 5 20 40 --store /tmp/infer_chunks [-j 2] [--json out.json]

Each configuration is one ``sft3d infer`` into the same store (its own artifact) and one ``sft3d eval``;
prints a table with each score's difference from the whole run, and the seconds infer took (own scans
and warm-ups, from the units' records)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

SCORES = ("s_assoc", "s_assoc_temp", "iou_star", "s_assoc_filtered", "s_assoc_temp_filtered")


def sft3d(*args: str) -> str:
    res = subprocess.run([sys.executable, "-m", "sft3d.cli", *args], capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"sft3d {' '.join(args)} failed:\n{res.stderr}")
    return res.stdout


def run(base: list[str], chunk: int, warmup: int, jobs: int) -> dict:
    """Infer and eval of one configuration (chunk 0: the whole sequences)."""
    sets = [] if not chunk else ["--set", f"infer.chunk_scans={chunk}", "--set", f"infer.warmup_scans={warmup}"]
    summary = json.loads(sft3d(*base, *sets, "infer", "-j", str(jobs), "--json"))
    scores = json.loads(sft3d(*base, *sets, "eval", "--pred-stage", "infer", "--json"))
    manifest = json.loads((Path(summary["artifact"]) / "manifest.json").read_text())
    timing = [u["timing"] for u in manifest["units"].values()]
    return {
        "chunk_scans": chunk,
        "warmup_scans": warmup if chunk else None,
        "units": manifest["n_units"],
        "n_ids": summary["n_ids"],
        "infer_s": round(sum(t["infer_s"] for t in timing), 1),
        "warmup_s": round(sum(t.get("warmup_s", 0.0) for t in timing), 1),
        **{k: scores[k] for k in SCORES},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, help="a simulated dataset root (--dataset sim)")
    ap.add_argument("--model", required=True, help="a folder from sft3d export train")
    ap.add_argument("--store", required=True)
    ap.add_argument("--chunks", type=int, nargs="+", default=[40, 80])
    ap.add_argument("--warmups", type=int, nargs="+", default=[0, 5, 20, 40])
    ap.add_argument("-j", "--jobs", type=int, default=1)
    ap.add_argument("--json", type=Path, help="also write the rows here")
    a = ap.parse_args()
    base = ["--dataset", "sim", "--root", a.root, "--store", a.store, "--set", f"infer.model={a.model}"]
    rows = [run(base, 0, 0, a.jobs)] + [run(base, c, w, a.jobs) for c in a.chunks for w in a.warmups]
    whole = rows[0]
    head = f"{'chunk':>6} {'warm-up':>7} {'units':>5} {'ids':>6} " + " ".join(f"{k:>22}" for k in SCORES[:3])
    print(head + f" {'infer s':>8} {'warm-up s':>9}")
    for r in rows:
        cells = " ".join(f"{r[k]:>13.4f} ({r[k] - whole[k]:+.4f})" for k in SCORES[:3])
        warm = "–" if r["warmup_scans"] is None else r["warmup_scans"]
        print(
            f"{r['chunk_scans'] or 'whole':>6} {warm:>7} {r['units']:>5} {r['n_ids']:>6} {cells}"
            f" {r['infer_s']:>8} {r['warmup_s']:>9}"
        )
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
