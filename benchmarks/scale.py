"""SemanticKITTI size: the whole tool at 120, 1,000 and 4,541 scans in one run, cost per scan and
memory against length.

Each length is one simulated sequence along SemanticKITTI 00's own trajectory (4,541 scans: the
``kitti00`` split; 120 and 1,000: its first poses, with the same seed, so that length is all that
differs between the rows) taken through every command a user runs, each a fresh process
timed by GNU time: simulate → ground → aggregate → cluster → link (``-j 2``) → validmap → objects →
synth (600 objects) → status, verify, eval, export. Per step: wall seconds, seconds per scan, the
peak resident memory of the largest process of the command (GNU time's maximum, which covers the
worker processes it waited for), and the store's bytes per scan of that stage.

A finished step is written to ``WORK/scale.json`` at once (with the commit and date) and not run
again, so a killed run goes on where it stopped (``--redo`` measures again). Then it prints the table,
the targets against 120 scans (issue 43: ≤ 1.15× per scan, ≤ 2 GB a process, status ≤ 2 s) and a
projection for SemanticKITTI 00–10 from the measured unit times, and writes the plot.

python benchmarks/scale.py [--sizes 120,1000,4541] [--work /work/dev/scale] [--plot docs/results/notes/scale.png]
                           [--like-preset semantickitti] [--lock /tmp/heavy.lock] [--steps a,b] [--redo]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from sft3d.sim.splits import KITTI00

REPO = Path(__file__).resolve().parents[1]
SFT3D = [sys.executable, "-m", "sft3d.cli"]
# SemanticKITTI 00–10: scans per sequence (the odometry benchmark's training sequences)
KITTI_00_10 = {
    "00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761,
    "06": 1101, "07": 1101, "08": 4071, "09": 1591, "10": 1201,
}  # fmt: skip
JOBS = "2"
PIPELINE_STAGES = ("ground", "aggregate", "cluster", "link", "validmap", "objects")


def preset_sets(name: str | None) -> list[str]:
    """``--set stage.key=value`` for every parameter the dataset preset ``name`` sets (none for None):
    simulated data read with, say, the ``semantickitti`` preset's units (its chunked stages) while the
    data itself stays the simulator's."""
    if not name:
        return []
    from sft3d.data.registry import preset

    out = []
    for stage, values in sorted(preset(name).params.items()):
        for key, value in sorted(values.items()):
            out += ["--set", f"{stage}.{key}={json.dumps(value)}"]
    return out


def steps(n: int, work: Path, like: str | None = None) -> list[tuple[str, list[str]]]:
    """The commands measured at length ``n``, in order: (step name, sft3d arguments); the pipeline's
    with the parameters of preset ``like`` (see :func:`preset_sets`)."""
    data, store = work / f"data_{n}", work / f"store_{n}"
    if n == KITTI00.n_scans:
        simulate = ["simulate", "--split", "kitti00", "--out", str(data), "-q"]
    else:
        along = ["--trajectory", str(KITTI00.trajectory), "--calib", str(KITTI00.calib)]
        simulate = ["simulate", "--out", str(data), "--scans", str(n), "--seed", str(KITTI00.seed), *along, "-q"]
    opts = ["--root", str(data), "--dataset", "sim", "--store", str(store), *preset_sets(like)]
    out = [("simulate", simulate)]
    out += [(stage, ["run", stage, *opts, "-j", JOBS, "-q"]) for stage in PIPELINE_STAGES]
    out += [
        ("synth", ["synth", "--n-objects", "600", *opts, "-j", JOBS]),
        ("status", ["status", *opts]),
        ("verify", ["verify", "link", *opts]),
        ("eval", ["eval", "--pred-stage", "link", *opts]),
        ("export", ["export", "link", "--out", str(work / f"exports_{n}"), *opts]),
    ]
    return out


def timed(args: list[str], log: Path, lock: Path | None = None) -> dict:
    """Run ``sft3d ARGS`` under GNU time; wall seconds and the peak RSS (MB) of its largest process.
    With ``lock``: inside ``flock LOCK`` (timed once it holds it), so that other heavy jobs sharing
    that lock never run beside a measured step."""
    tfile = log.with_suffix(".time")
    command = ["/usr/bin/time", "-v", "-o", str(tfile), *SFT3D, *args]
    if lock is not None:
        command = ["flock", str(lock), *command]
    with open(log, "w") as fh:
        rc = subprocess.call(command, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)
    text = tfile.read_text()
    if rc != 0:
        raise SystemExit(f"scale: `sft3d {' '.join(args)}` failed (exit {rc}); see {log}")
    wall = re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", text)
    assert wall, text
    hours, minutes, seconds = (float(g) if g else 0.0 for g in wall.groups())
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", text)
    assert rss, text
    return {"wall_s": 3600 * hours + 60 * minutes + seconds, "peak_rss_mb": int(rss.group(1)) / 1024}


def stage_record(store: Path, stage: str) -> dict | None:
    """The latest committed manifest of ``stage`` in ``store`` (its units' timing among them)."""
    best = None
    for m in (store / stage).glob("*/manifest.json"):
        record = json.loads(m.read_text())
        if best is None or record.get("committed", 0) > best.get("committed", 0):
            best = record
    return best


def tree_bytes(path: Path) -> int:
    return sum(p.lstat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def measure(
    n: int,
    work: Path,
    results: dict,
    redo: bool,
    save,
    only: set[str] | None = None,
    lock: Path | None = None,
    like: str | None = None,
) -> None:
    """Every step at length ``n`` not measured yet (all with ``redo``), of ``only`` if given."""
    done = results.setdefault(str(n), {})
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for name, args in steps(n, work, like):
        if (name in done and not redo) or (only is not None and name not in only):
            continue
        if name == "simulate" and redo:
            shutil.rmtree(work / f"data_{n}", ignore_errors=True)
        print(f"scale: {n} scans: {name} …", file=sys.stderr, flush=True)
        row = timed(args, logs / f"{n}_{name}.log", lock)
        row["commit"] = commit.strip()
        row["like_preset"] = like or ""
        row["load_1min_after"] = os.getloadavg()[0]  # > 2 on this 2-core machine: other work ran beside it
        row["date"] = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        store = work / f"store_{n}"
        record = stage_record(store, name) if name in (*PIPELINE_STAGES, "synth") else None
        if record is not None:
            units = [u.get("timing", {}) for u in record["units"].values()]
            row["units"] = len(units)
            # a unit named by its sequence alone covers the whole sequence (else a window or a chunk of it)
            row["per_sequence"] = all("/" not in name for name in record["units"])
            row["unit_wall_s"] = [float(t.get("wall_s", 0.0)) for t in units]
            row["unit_peak_rss_mb"] = max((float(t.get("worker_peak_rss_mb", 0.0)) for t in units), default=0.0)
            row["store_bytes"] = tree_bytes(store / name)
        if name == "simulate":
            row["store_bytes"] = tree_bytes(work / f"data_{n}")
        done[name] = row
        save()


def table(results: dict) -> str:
    sizes = sorted(int(n) for n in results)
    base = results.get(str(sizes[0]), {})
    head = (
        "| scans | step | wall s | s / scan | × (per scan) | peak RSS GB | × | units | MB / scan |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for n in sizes:
        for name, row in results[str(n)].items():
            per = row["wall_s"] / n
            ref = base.get(name)
            ratio = f"{per / (ref['wall_s'] / sizes[0]):.2f}" if ref and n != sizes[0] else ""
            rss = row["peak_rss_mb"] / 1024
            rss_ratio = f"{row['peak_rss_mb'] / ref['peak_rss_mb']:.2f}" if ref and n != sizes[0] else ""
            mb = f"{row['store_bytes'] / n / 1e6:.3f}" if "store_bytes" in row else ""
            rows.append(
                f"| {n} | {name} | {row['wall_s']:.1f} | {per:.4f} | {ratio} | {rss:.2f} | {rss_ratio} | "
                f"{row.get('units', '')} | {mb} |"
            )
    return head + "\n".join(rows)


def projection(results: dict) -> str:
    """SemanticKITTI 00–10 from the longest run's unit times: units' seconds per scan × 23,201 scans
    over N workers, never below the longest unit (a per-sequence unit scaled to sequence 02's 4,661
    scans; a window or chunk as measured). Overheads of starting commands and tasks are not in it."""
    n = max(int(k) for k in results)
    run = results[str(n)]
    total_scans = sum(KITTI_00_10.values())
    longest_seq = max(KITTI_00_10.values())
    lines = [
        f"SemanticKITTI 00–10 ({total_scans:,} scans) from the {n:,}-scan run's unit times "
        f"(ground → objects; this machine's cores):",
        "",
        "| workers | hours | critical path |",
        "|---|---|---|",
    ]
    per_stage = {}
    for stage in PIPELINE_STAGES:
        row = run.get(stage)
        if not row or not row.get("unit_wall_s"):
            continue
        walls = row["unit_wall_s"]
        per_scan = sum(walls) / n
        longest = max(walls) * (longest_seq / n if row.get("per_sequence") else 1.0)
        per_stage[stage] = (per_scan * total_scans, longest, len(walls))
    for workers in (1, 2, 16, 64, 256, 1024):
        hours, bound = 0.0, []
        for stage, (work_s, longest, _) in per_stage.items():
            t = max(work_s / workers, longest)
            if longest >= work_s / workers:
                bound.append(f"{stage} ({longest:.0f} s unit)")
            hours += t / 3600
        lines.append(f"| {workers} | {hours:.2f} | {', '.join(bound) or 'none: the work divides'} |")
    measured = sum(run[s]["wall_s"] for s in PIPELINE_STAGES if s in run) / n * total_scans / 3600
    lines += ["", f"Measured here with -j {JOBS} (commands' wall, scaled per scan): {measured:.2f} hours."]
    return "\n".join(lines)


def targets(results: dict) -> str:
    sizes = sorted(int(k) for k in results)
    small, large = str(sizes[0]), str(sizes[-1])
    out = []
    for name, row in results[large].items():
        ref = results[small].get(name)
        if ref is None:
            continue
        ratio = (row["wall_s"] / int(large)) / (ref["wall_s"] / int(small))
        gb = row["peak_rss_mb"] / 1024
        verdicts = []
        if name not in ("status", "synth"):
            verdicts.append(f"per scan {ratio:.2f}× {'≤' if ratio <= 1.15 else '>'} 1.15×")
        verdicts.append(f"{gb:.2f} GB {'≤' if gb <= 2 else '>'} 2 GB")
        if name == "status":
            verdicts.append(f"{row['wall_s']:.1f} s {'≤' if row['wall_s'] <= 2 else '>'} 2 s")
        met = all("≤" in v for v in verdicts)
        out.append(f"- {name}: {'met' if met else 'NOT met'}: {'; '.join(verdicts)}")
    return "\n".join(out)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted(int(k) for k in results)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    names = [s for s, _ in steps(sizes[0], Path("."))]
    for name in names:
        xs = [n for n in sizes if name in results[str(n)]]
        if len(xs) < 2:
            continue
        a.plot(xs, [results[str(n)][name]["wall_s"] / n for n in xs], marker="o", label=name)
        b.plot(xs, [results[str(n)][name]["peak_rss_mb"] / 1024 for n in xs], marker="o", label=name)
    a.set(xscale="log", yscale="log", xlabel="scans in the sequence", ylabel="seconds per scan", title="cost per scan")
    b.set(xscale="log", xlabel="scans in the sequence", ylabel="GB", title="peak RSS of the largest process")
    b.axhline(2.0, color="grey", ls="--", lw=0.8)
    a.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="120,1000,4541", help="sequence lengths; 4541 runs along KITTI 00")
    ap.add_argument("--work", type=Path, default=Path(os.environ.get("SFT3D_SCALE_WORK", "scale-work")))
    ap.add_argument("--plot", type=Path, default=REPO / "docs" / "results" / "notes" / "scale.png")
    ap.add_argument("--redo", action="store_true", help="measure the steps again")
    ap.add_argument("--steps", default=None, help="only these steps (comma-separated, e.g. objects,synth)")
    ap.add_argument("--report-only", action="store_true", help="print what scale.json holds, run nothing")
    ap.add_argument("--lock", type=Path, default=None, help="run each step under `flock LOCK` (a shared machine)")
    ap.add_argument(
        "--like-preset",
        default=None,
        help="run the pipeline with this dataset preset's parameters, e.g. semantickitti (its chunked units)",
    )
    args = ap.parse_args()
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    path = work / "scale.json"
    results = json.loads(path.read_text()) if path.is_file() else {}

    def save() -> None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=1))
        tmp.replace(path)

    if not args.report_only:
        for n in (int(s) for s in args.sizes.split(",")):
            only = set(args.steps.split(",")) if args.steps else None
            measure(n, work, results, args.redo, save, only, args.lock, args.like_preset)
    print(table(results))
    print()
    print(targets(results))
    print()
    print(projection(results))
    plot(results, args.plot)
    print(f"\nplot: {args.plot}")


if __name__ == "__main__":
    main()
