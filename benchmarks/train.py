"""Training step time and peak memory (tiny: single scan and pair) and online inference time per scan
and FPS (tiny and paper), on real SemanticKITTI scans, beside UNIT's published GPU numbers.

Each measurement runs in a fresh process, so its peak resident memory is its own.

    python benchmarks/train.py [--root ../shared/data/semkitti-seq00-0to5] [--device cpu] [--steps 12]
    python benchmarks/train.py --against deb0b55 [--rounds 2]

``--against REV``: an A/B of this checkout's code against the ``sft3d`` package of commit REV (taken
with ``git archive``), interleaved (REV, here, REV, here, …, each measurement a fresh process with
that package first on its path) on the same scans: single-scan step, pair step and tiny inference
with the default ids, as medians over the rounds and as the ratio REV / here (> 1: here is faster).
This machine's speed drifts up to 2× within an hour, so only ratios from one interleaved run count.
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


def measure_train(root: str, pairs: bool, steps: int, device: str, queue) -> None:
    import tempfile

    import torch

    from sft3d.train.data import CallableSource
    from sft3d.train.loop import TrainConfig, Trainer
    from sft3d.train.model import MODEL_PRESETS

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    scans, seq = _scans(Path(root))
    tg = _targets(seq)
    src = CallableSource("bench", len(scans), lambda i: scans[i][0], lambda i: tg[i], lambda i: scans[i][1])
    cfg = TrainConfig(
        model=MODEL_PRESETS["tiny"],
        steps=steps + 2,
        stage1_fraction=0.0 if pairs else 1.0,
        checkpoint_every=10**9,
        device=device,
    )
    tr = Trainer(cfg, [src], [], Path(tempfile.mkdtemp()))
    tr.train_step()
    tr.train_step()  # warm-up: the first steps on new sizes are slow
    t = []
    for _ in range(steps):
        t0 = time.perf_counter()
        tr.train_step()
        t.append(time.perf_counter() - t0)
    queue.put({"s_per_step": float(np.median(t)), "peak_gb": _peak_gb(device)})


def measure_infer(root: str, preset: str, device: str, ids: str, queue) -> None:
    import torch

    from sft3d.train.model import MODEL_PRESETS, build_model, n_parameters
    from sft3d.train.online import segment_sequence

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    scans, _ = _scans(Path(root))
    torch.manual_seed(0)
    model = build_model(MODEL_PRESETS[preset]).to(device).eval()
    list(segment_sequence(model, scans[:2], 10.0, device, ids=ids))  # warm-up
    t0 = time.perf_counter()
    n = 0
    for _ in segment_sequence(model, scans, 10.0, device, ids=ids):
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


MEASURES = {
    "single": lambda a, q: measure_train(a.root, False, a.steps, a.device, q),
    "pair": lambda a, q: measure_train(a.root, True, a.steps, a.device, q),
    "infer": lambda a, q: measure_infer(a.root, "tiny", a.device, "link", q),
}


class _Put:
    """A queue's ``put`` that prints the measurement as one JSON line (the A/B's child processes)."""

    def put(self, result: dict) -> None:
        import json

        print(json.dumps(result), flush=True)


def _measure_in(tree: Path, what: str, a) -> dict:
    """One measurement in a fresh process whose ``sft3d`` is the package under ``tree``."""
    import json
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), *filter(None, [os.environ.get("PYTHONPATH")])]))
    cmd = [sys.executable, __file__, "--measure", what, "--root", a.root, "--device", a.device, "--steps", str(a.steps)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def against(a) -> None:
    """The interleaved A/B of ``--against REV`` (see the module docstring)."""
    import subprocess
    import tempfile

    here = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(
            ["git", "-C", str(here), "archive", a.against, "sft3d"], capture_output=True, check=True
        )
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        trees = {a.against: Path(tmp), "here": here}
        key = {"single": "s_per_step", "pair": "s_per_step", "infer": "s_per_scan"}
        got: dict[tuple[str, str], list[float]] = {}
        for r in range(a.rounds):
            for what in MEASURES:
                for name, tree in trees.items():
                    got.setdefault((what, name), []).append(_measure_in(tree, what, a)[key[what]])
                    print(f"# round {r + 1}/{a.rounds} {what} {name}: {got[(what, name)][-1]:.3f} s", flush=True)
    from sft3d.train import cpu_kernels

    print(f"\nhere: {cpu_kernels.describe()}")
    print(f"\n| tiny, {a.device}, {a.steps} steps per measurement, {a.rounds} rounds | {a.against} | here | ratio |")
    print("|---|---|---|---|")
    for what, label in (
        ("single", "single-scan step (s)"),
        ("pair", "pair step (s)"),
        ("infer", "inference, ids link (s/scan)"),
    ):
        old, new = float(np.median(got[(what, a.against)])), float(np.median(got[(what, "here")]))
        print(f"| {label} | {old:.3f} | {new:.3f} | {old / new:.2f}× |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(Path(__file__).resolve().parents[2] / "shared/data/semkitti-seq00-0to5"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--against", default=None, metavar="REV", help="A/B against the sft3d package of commit REV.")
    ap.add_argument("--rounds", type=int, default=2, help="Interleaved rounds of the A/B.")
    ap.add_argument("--measure", choices=sorted(MEASURES), default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.measure:
        MEASURES[a.measure](a, _Put())
        return
    if a.against:
        against(a)
        return
    print(
        f"# sft3d training benchmark — {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"device {a.device}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'default')}, {time.strftime('%Y-%m-%d')}"
    )
    single = _run(measure_train, a.root, False, a.steps, a.device)
    pair = _run(measure_train, a.root, True, a.steps, a.device)
    print("\n| training (tiny, 0.3 m) | s / step | peak memory GB |\n|---|---|---|")
    print(f"| single scan (stage 1) | {single['s_per_step']:.2f} | {single['peak_gb']:.2f} |")
    print(f"| scan pair (stage 2, queries of t feed t+k) | {pair['s_per_step']:.2f} | {pair['peak_gb']:.2f} |")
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
