"""Training step time and peak memory (tiny: single scan and pair) on two workloads, and online
inference time per scan and FPS (tiny and paper), beside UNIT's published GPU numbers.

Workloads: ``real``, the six real SemanticKITTI scans with ground-truth-like targets (instances,
ground, the rest ignored), the preset's TrainConfig; ``sim``, what ``make train`` trains on — the
training split's pseudo-labels (``link``) and the ``synth`` stage's synthetic sequences (stage-2 pairs
drawn half from them), the default recipe's ``train_config(TrainParams())`` (min_voxels 20, lr 1e-3).
``--sim-root`` defaults to ``data/sim`` with the store ``artifacts`` when ``make sim`` wrote it, else to
one 40-scan sequence of the training split's seed simulated under ``artifacts/bench-train`` (its
pipeline run through ``synth`` first: ≈ 1 minute once).

Every step time is also given in bar-14 units: the step's median ÷ the fastest of 15 timings of 20
dense 512² float32 matmuls in the same process (before and after the steps), which follows the
machine's speed (it drifts up to 2× within an hour here).

Each measurement runs in a fresh process, so its peak resident memory is its own.

    python benchmarks/train.py [--root ../shared/data/semkitti-seq00-0to5] [--device cpu] [--steps 12]
    python benchmarks/train.py --against 414ea7b [--rounds 2] [--mask-points 2048]
    python benchmarks/train.py --profile [--steps 20] [--mask-points 2048]

``--against REV``: an A/B of this checkout's code against the ``sft3d`` package of commit REV (taken
with ``git archive``), interleaved (REV, here, REV, here, …, each measurement a fresh process with
that package first on its path) on the same scans: single-scan step and pair step of both workloads
(and tiny inference with the default ids unless ``--no-infer``), as medians over the rounds and as
the ratio REV / here (> 1: here is faster). With ``--mask-points K`` a third arm, here with the
point-sampled mask losses (``train.mask_points=K``), beside them. Only ratios from one interleaved
run count.

``--profile``: where a stage-2 step's time goes on each workload (scan preparation, encoder,
decoder, target tensors, losses, backward + optimizer), the voxels and instances of each pair, and
the slowest steps.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import resource
import time
from pathlib import Path

# OpenMP's wait policy as the user has it (torch's default spins: 2× faster on an idle machine, see
# sft3d/train/__init__.py); the table names it.
import numpy as np

PAPER_UNIT = {"s_per_scan": 0.49, "fps": 2.01, "memory_gb": 4.16}  # SFT3D paper, Table IX (GPU)


def _scans(root: Path):
    from sft3d.data.semantickitti import SemanticKitti

    ds = SemanticKitti(root, None)
    seq = ds.sequence(ds.sequence_ids[0])
    return [(seq.points(s), seq.pose(s)) for s in seq.scan_ids], seq


def _targets(seq):
    """Ground-truth-like targets for timing (ground 0, instances, rest ignored)."""
    from sft3d.ops.labels import GROUND_CLASSES, class_mask

    out = []
    for s in seq.scan_ids:
        lab = seq.labels(s)
        t = np.full(len(lab), -1, dtype=np.int64)
        t[class_mask(lab, GROUND_CLASSES)] = 0
        inst = (lab >> 16) != 0
        t[inst] = lab[inst].astype(np.int64)
        out.append(t)
    return out


def _threads() -> int:
    """Torch's threads in a measurement: 2 (this machine's cores), or SFT3D_BENCH_THREADS (e.g. 1 when
    another job holds a core: two spinning OpenMP threads on one free core cost several times more)."""
    return int(os.environ.get("SFT3D_BENCH_THREADS", min(2, os.cpu_count() or 1)))


def bar14_unit() -> float:
    """Seconds of 20 dense 512² float32 matmuls, the fastest of 15 timings (the bar-14 unit)."""
    import torch

    a, b = torch.randn(512, 512), torch.randn(512, 512)
    best = float("inf")
    for _ in range(15):
        t0 = time.perf_counter()
        for _ in range(20):
            a @ b
        best = min(best, time.perf_counter() - t0)
    return best


def default_sim(repo: Path) -> tuple[Path, Path]:
    """(root, store) of the sim workload: ``data/sim`` and ``artifacts`` when ``make sim`` wrote the
    training split, else a 1 × 40-scan simulation at the training split's seed under
    ``artifacts/bench-train``."""
    from sft3d.sim.splits import TRAINING

    root = repo / TRAINING.folder
    if (root / "sft3d-sim.json").exists():
        return root, repo / "artifacts"
    return repo / "artifacts/bench-train/sim40", repo / "artifacts/bench-train/store"


def prepare_sim(root: Path, store: Path) -> None:
    """Simulate ``root`` when missing (1 × 40 scans, the training split's seed) and run its pipeline
    through ``synth`` (cached in ``store``): the pseudo-labels and synthetic sequences train reads."""
    from sft3d.app.project import Options, open_pipeline
    from sft3d.sim.splits import TRAINING
    from sft3d.sim.writer import simulate

    if not (root / "sequences").exists():
        simulate(root, n_sequences=1, n_scans=40, seed=TRAINING.seed)
    open_pipeline(Options(store=str(store), dataset="sim", root=str(root))).run("synth")


def _sim_trainer_parts(root: str, store: str, sets: tuple[str, ...]):
    """(real sources, synthetic sources, TrainConfig) of ``sft3d train`` on ``root`` with ``sets``."""
    from sft3d.app.project import Options, open_pipeline
    from sft3d.stages.training import real_sources, synthetic_sources, train_config

    ctx = open_pipeline(Options(store=store, dataset="sim", root=root, sets=sets)).context("train")
    return real_sources(ctx), synthetic_sources(ctx), train_config(ctx.params)


def make_trainer(a, workload: str, pairs: bool, steps: int, mask_points: int):
    """A Trainer on ``workload`` ("real" or "sim") whose every step is stage 1 (single) or stage 2."""
    import dataclasses
    import tempfile

    from sft3d.train.data import CallableSource
    from sft3d.train.loop import TrainConfig, Trainer
    from sft3d.train.model import MODEL_PRESETS

    frac = 0.0 if pairs else 1.0
    if workload == "sim":
        sets = ("train.preset=tiny", f"train.device={a.device}")
        if mask_points:
            sets += (f"train.mask_points={mask_points}",)
        real, synth, cfg = _sim_trainer_parts(a.sim_root, a.sim_store, sets)
        cfg = dataclasses.replace(cfg, steps=steps, stage1_fraction=frac, checkpoint_every=10**9)
        return Trainer(cfg, real, synth, Path(tempfile.mkdtemp()))
    scans, seq = _scans(Path(a.root))
    tg = _targets(seq)
    src = CallableSource("bench", len(scans), lambda i: scans[i][0], lambda i: tg[i], lambda i: scans[i][1])
    extra = {}
    if mask_points:
        from sft3d.train.loss_sampling import PointSampling
        from sft3d.train.losses import LossSwitches

        extra["losses"] = LossSwitches(sampling=PointSampling(points=mask_points))
    cfg = TrainConfig(
        model=MODEL_PRESETS["tiny"],
        steps=steps,
        stage1_fraction=frac,
        checkpoint_every=10**9,
        device=a.device,
        **extra,
    )
    return Trainer(cfg, [src], [], Path(tempfile.mkdtemp()))


def measure_train(a, workload: str, pairs: bool, mask_points: int, queue) -> None:
    import torch

    torch.set_num_threads(_threads())
    unit = bar14_unit()
    tr = make_trainer(a, workload, pairs, a.steps + 2, mask_points)
    tr.train_step()
    tr.train_step()  # warm-up: the first steps on new sizes are slow
    t, inst = [], []
    for _ in range(a.steps):
        t0 = time.perf_counter()
        row = tr.train_step()
        t.append(time.perf_counter() - t0)
        inst.append(row["instances"])
    unit = min(unit, bar14_unit())
    med = float(np.median(t))
    queue.put(
        {
            "s_per_step": med,
            "bar14": med / unit,
            "unit_s": unit,
            "instances": float(np.mean(inst)),
            "peak_gb": _peak_gb(a.device),
        }
    )


def measure_infer(root: str, preset: str, device: str, ids: str, queue) -> None:
    import torch

    from sft3d.ops.tracking import OnlineOptions
    from sft3d.train.model import MODEL_PRESETS, build_model, n_parameters
    from sft3d.train.online import segment_sequence

    torch.set_num_threads(_threads())
    scans, _ = _scans(Path(root))
    torch.manual_seed(0)
    model = build_model(MODEL_PRESETS[preset]).to(device).eval()
    list(segment_sequence(model, scans[:2], OnlineOptions(ids=ids), device))  # warm-up
    t0 = time.perf_counter()
    n = 0
    for _ in segment_sequence(model, scans, OnlineOptions(ids=ids), device):
        n += 1
    dt = (time.perf_counter() - t0) / n
    queue.put({"s_per_scan": dt, "fps": 1.0 / dt, "peak_gb": _peak_gb(device), "parameters": n_parameters(model)})


def _peak_gb(device: str) -> float:
    if device.startswith("cuda"):
        import torch

        return torch.cuda.max_memory_allocated() / 1e9
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # KiB → GB


def _run(fn, *args):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=fn, args=(*args, q))
    p.start()
    out = q.get()
    p.join()
    return out


def _in_child(fn, *args) -> None:
    """``fn(*args)`` in a fresh (spawned) process; a failure stops the benchmark."""
    p = mp.get_context("spawn").Process(target=fn, args=args)
    p.start()
    p.join()
    if p.exitcode:
        raise SystemExit(f"{fn.__name__} failed (exit code {p.exitcode})")


MEASURES = {
    "real-single": lambda a, q: measure_train(a, "real", False, a.mask_points, q),
    "real-pair": lambda a, q: measure_train(a, "real", True, a.mask_points, q),
    "sim-single": lambda a, q: measure_train(a, "sim", False, a.mask_points, q),
    "sim-pair": lambda a, q: measure_train(a, "sim", True, a.mask_points, q),
    "infer": lambda a, q: measure_infer(a.root, "tiny", a.device, "link", q),
}
LABELS = {
    "real-single": "real scans, single-scan step",
    "real-pair": "real scans, pair step",
    "sim-single": "`make train`'s data, single-scan step",
    "sim-pair": "`make train`'s data, pair step",
    "infer": "inference, ids link (s/scan)",
}


class _Put:
    """A queue's ``put`` that prints the measurement as one JSON line (the A/B's child processes)."""

    def put(self, result: dict) -> None:
        import json

        print(json.dumps(result), flush=True)


def _measure_in(tree: Path, what: str, a, mask_points: int = 0) -> dict:
    """One measurement in a fresh process whose ``sft3d`` is the package under ``tree``."""
    import json
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), *filter(None, [os.environ.get("PYTHONPATH")])]))
    cmd = [sys.executable, __file__, "--measure", what, "--root", a.root, "--device", a.device, "--steps", str(a.steps)]
    cmd += ["--sim-root", a.sim_root, "--sim-store", a.sim_store, "--mask-points", str(mask_points)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def against(a) -> None:
    """The interleaved A/B of ``--against REV`` (see the module docstring)."""
    import subprocess
    import tempfile

    here = Path(__file__).resolve().parents[1]
    whats = [w for w in MEASURES if w.split("-")[0] in a.workloads or (w == "infer" and a.infer)]
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(
            ["git", "-C", str(here), "archive", a.against, "sft3d"], capture_output=True, check=True
        )
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        arms = [(a.against, Path(tmp), 0), ("here", here, 0)]
        if a.mask_points:
            arms.append((f"here, mask_points {a.mask_points}", here, a.mask_points))
        got: dict[tuple[str, str], list[dict]] = {}
        for r in range(a.rounds):
            for what in whats:
                for name, tree, k in arms:
                    if what == "infer" and k:
                        continue
                    res = _measure_in(tree, what, a, k)
                    got.setdefault((what, name), []).append(res)
                    v = res.get("s_per_step", res.get("s_per_scan"))
                    extra = f", {res['bar14']:.1f} bar-14, {res['peak_gb']:.2f} GB" if "bar14" in res else ""
                    print(f"# round {r + 1}/{a.rounds} {what} {name}: {v:.3f} s{extra}", flush=True)
    from sft3d.train import cpu_kernels

    print(
        f"\nhere: {cpu_kernels.describe()}; {time.strftime('%Y-%m-%d %H:%M')}, load {os.getloadavg()[0]:.1f}, {_threads()} threads"
    )
    names = [n for n, _, _ in arms]
    head = " | ".join(names)
    ratios = " | ".join(f"{a.against} / {n}" for n in names[1:])
    print(f"\n| tiny, {a.device}, {a.steps} steps per measurement, {a.rounds} rounds | {head} | {ratios} |")
    print("|---|" + "---|" * (2 * len(names) - 1))
    for what in whats:
        for key, fmt, label in (
            ("s_per_step", "{:.3f}", "s"),
            ("bar14", "{:.1f}", "bar-14 units"),
            ("peak_gb", "{:.2f}", "peak RSS GB"),
            ("s_per_scan", "{:.3f}", "s"),
        ):
            vals = [[g[key] for g in got.get((what, n), []) if key in g] for n in names]
            if not vals[0]:
                continue
            med = [float(np.median(v)) if v else float("nan") for v in vals]
            cells = " | ".join(fmt.format(m) if v else "–" for m, v in zip(med, vals))
            rat = " | ".join(f"{med[0] / m:.2f}×" if v and key != "peak_gb" else "–" for m, v in zip(med[1:], vals[1:]))
            print(f"| {LABELS[what]} ({label}) | {cells} | {rat} |")


def profile(a) -> None:
    """Where a stage-2 step's time goes on each workload (see the module docstring)."""
    import torch

    from sft3d.train import loop

    torch.set_num_threads(_threads())
    unit = bar14_unit()
    print(f"bar-14 unit {unit * 1e3:.1f} ms; mask_points {a.mask_points}; load {os.getloadavg()[0]:.1f}")
    print(
        "\n| workload | step s (median) | prepare | encode | decode | targets | losses | backward + AdamW | voxels / scan | instances / pair |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    slow = {}
    for workload in a.workloads:
        tr = make_trainer(a, workload, True, a.steps + 2, a.mask_points)
        spent: dict[str, float] = {}
        voxels: list[int] = []

        def timed(name, fn):
            def wrapper(*args, **kw):
                t0 = time.perf_counter()
                out = fn(*args, **kw)
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
                return out

            return wrapper

        tr._prepared_scan = timed("prepare", tr._prepared_scan)
        tr._prepare = timed("prepare", tr._prepare)
        tr.model.encode = timed("encode", tr.model.encode)
        tr.model.decode = timed("decode", tr.model.decode)
        plain_targets = loop.target_tensors

        def counted_targets(vt, device):
            voxels.append(len(vt.voxel_instance))
            return plain_targets(vt, device)

        loop.target_tensors = timed("targets", counted_targets)
        plain = (loop.scan_loss, loop.pair_consistency)
        loop.scan_loss, loop.pair_consistency = timed("losses", loop.scan_loss), timed("losses", loop.pair_consistency)
        rows = []
        try:
            for i in range(a.steps + 2):
                spent.clear()
                voxels.clear()
                row = tr.train_step()
                if i >= 2:  # warm-up
                    rest = row["seconds"] - sum(spent.values())
                    rows.append(
                        {
                            **spent,
                            "rest": rest,
                            "seconds": row["seconds"],
                            "instances": row["instances"],
                            "voxels": np.mean(voxels),
                        }
                    )
        finally:
            loop.target_tensors = plain_targets
            loop.scan_loss, loop.pair_consistency = plain
        med = {
            k: float(np.median([r.get(k, 0.0) for r in rows]))
            for k in ("prepare", "encode", "decode", "targets", "losses", "rest", "seconds", "instances", "voxels")
        }
        print(
            f"| {workload} | {med['seconds']:.3f} ({med['seconds'] / unit:.1f} bar-14) | {med['prepare']:.3f} | "
            f"{med['encode']:.3f} | {med['decode']:.3f} | {med['targets']:.3f} | {med['losses']:.3f} | "
            f"{med['rest']:.3f} | {med['voxels']:.0f} | {med['instances']:.0f} |"
        )
        slow[workload] = sorted(rows, key=lambda r: -r["seconds"])[:3]
    for workload, rows in slow.items():
        for r in rows:
            parts = ", ".join(
                f"{k} {r.get(k, 0.0):.2f}" for k in ("prepare", "encode", "decode", "targets", "losses", "rest")
            )
            print(
                f"# slowest {workload}: {r['seconds']:.2f} s ({parts}; {r['voxels']:.0f} voxels, {r['instances']} instances)"
            )


def main() -> None:
    repo = Path(__file__).resolve().parents[1]
    sim_root, sim_store = default_sim(repo)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(repo.parent / "shared/data/semkitti-seq00-0to5"))
    ap.add_argument("--sim-root", default=str(sim_root), help="The sim workload's dataset root.")
    ap.add_argument(
        "--sim-store", default=str(sim_store), help="The sim workload's store (its pipeline through synth)."
    )
    ap.add_argument("--workloads", default="real,sim", help="Comma-separated: real, sim.")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--mask-points", type=int, default=0, help="train.mask_points of the sampled-loss arm (0: none).")
    ap.add_argument("--against", default=None, metavar="REV", help="A/B against the sft3d package of commit REV.")
    ap.add_argument("--rounds", type=int, default=2, help="Interleaved rounds of the A/B.")
    ap.add_argument("--no-infer", dest="infer", action="store_false", help="The A/B without the inference arm.")
    ap.add_argument("--profile", action="store_true", help="Where a pair step's time goes, per workload.")
    ap.add_argument("--measure", choices=sorted(MEASURES), default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    a.workloads = [w.strip() for w in a.workloads.split(",") if w.strip()]
    if a.measure:
        MEASURES[a.measure](a, _Put())
        return
    if "sim" in a.workloads:
        # in a child: a process's peak RSS starts from its parent's at the fork, and the pipeline's
        # would otherwise be every later measurement's floor
        _in_child(prepare_sim, Path(a.sim_root), Path(a.sim_store))
    if a.profile:
        profile(a)
        return
    if a.against:
        against(a)
        return
    print(
        f"# sft3d training benchmark — {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"device {a.device}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'default')}, {time.strftime('%Y-%m-%d')}"
    )
    print(
        "\n| training (tiny, 0.3 m) | s / step | bar-14 units | peak memory GB | instances / step |\n|---|---|---|---|---|"
    )
    for what in MEASURES:
        if what == "infer" or what.split("-")[0] not in a.workloads:
            continue
        workload, kind = what.split("-")
        r = _run(measure_train, a, workload, kind == "pair", a.mask_points)
        print(
            f"| {LABELS[what]} | {r['s_per_step']:.2f} | {r['bar14']:.1f} | {r['peak_gb']:.2f} | {r['instances']:.0f} |"
        )
    print("\n| inference (online, per scan) | parameters | s / scan | FPS | peak memory GB |\n|---|---|---|---|---|")
    # ids "link" (the default: masks split into connected parts, ids linked scan to scan) and "query"
    # (the paper's rule: the model alone)
    for preset, ids in (("tiny", "link"), ("tiny", "query"), ("paper", "link"), ("paper", "query")):
        r = _run(measure_infer, a.root, preset, a.device, ids)
        print(
            f"| sft3d {preset} ({a.device}), ids {ids} | {r['parameters'] / 1e6:.1f} M | {r['s_per_scan']:.3f} | "
            f"{r['fps']:.2f} | {r['peak_gb']:.2f} |"
        )
    print(
        f"| UNIT / SFT3D, paper (GPU) | – | {PAPER_UNIT['s_per_scan']:.2f} | {PAPER_UNIT['fps']:.2f} | "
        f"{PAPER_UNIT['memory_gb']:.2f} |"
    )


if __name__ == "__main__":
    main()
