"""Stage ``train``: the online segmenter trained on the pipeline's pseudo-labels (``link``) and, with
PCSS, the ``synth`` stage's synthetic sequences. One unit, ``model``; torch is imported inside it.

Writes ``model/weights.safetensors`` + ``model/config.json`` (the exported model), ``metrics.parquet``
(one row per step: stage, loss terms, lr, seconds) and ``loss.png``. Checkpoints go to the artifact's
working folder ``.work/model/`` every ``train.checkpoint_every`` steps, so a killed run resumes from
the last one; ``gc`` keeps the working folder of the current configuration.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from ..config import TrainParams
from ..data.synthetic import SyntheticDataset
from ..io.ragged import RaggedGroup
from ..io.tables import TRAIN_METRICS_SCHEMA, read_table, write_table
from ..pipeline.stage import Stage, StageContext
from .link import LABELS

UNIT = "model"
METRICS_TABLE = "metrics.parquet"
LOSS_PLOT = "loss.png"
PRESET_BATCHES = {"tiny": (1, 1), "paper": (3, 4)}
PRESET_LR = {"tiny": 1e-3, "paper": 1e-4}


def train_config(p: TrainParams):
    """The library's TrainConfig from the stage's parameters."""
    from ..train.loop import TrainConfig
    from ..train.losses import LossSwitches
    from ..train.model import MODEL_PRESETS
    from ..train.sampler import FtsConfig

    b1, b2 = PRESET_BATCHES[p.preset]
    return TrainConfig(
        model=MODEL_PRESETS[p.preset], steps=p.steps, stage1_fraction=p.stage1_fraction,
        batch_single=p.batch_single or b1, batch_pair=p.batch_pair or b2, lr=p.lr or PRESET_LR[p.preset], weight_decay=p.weight_decay,
        synthetic_ratio=p.synthetic_ratio if p.pcss else 0.0,
        fts=FtsConfig(max_gap=p.fts_max_gap, reverse_p=0.5 if p.fts_reverse else 0.0, fixed_gap=p.fts_fixed_gap),
        losses=LossSwitches(cls=p.cls, mwdo=p.mwdo, consistency=p.consistency, alpha=p.alpha, eps=p.eps, beta=p.beta),
        seed=p.seed, checkpoint_every=p.checkpoint_every, device=p.device)


def real_sources(ctx: StageContext) -> list:
    """One source per sequence: the dataset's scans, the link stage's sequence-long ids as targets."""
    from ..train.data import CallableSource

    link = ctx.upstream_artifact("link")
    out = []
    for seq_id in ctx.dataset.sequence_ids:
        seq = ctx.dataset.sequence(seq_id)
        g = RaggedGroup(link.unit_dir(seq_id) / LABELS)
        scans = list(g.attrs["scans"])
        out.append(CallableSource(
            name=seq_id, n_scans=len(scans),
            points_fn=lambda i, seq=seq, scans=scans: seq.points(scans[i]),
            targets_fn=lambda i, g=g: g.scan("track", i).astype(np.int64),
            pose_fn=lambda i, seq=seq, scans=scans: seq.pose(scans[i])))
    return out


def synthetic_sources(ctx: StageContext) -> list:
    """One source per synthetic sequence of the synth stage (pasted objects + base pseudo-labels)."""
    from ..train.data import CallableSource

    ds = SyntheticDataset(ctx.upstream_artifact("synth").path)
    out = []
    for seq_id in ds.sequence_ids:
        seq = ds.sequence(seq_id)
        scans = seq.scan_ids
        out.append(CallableSource(
            name=f"synth/{seq_id}", n_scans=len(scans),
            points_fn=lambda i, seq=seq, scans=scans: seq.points(scans[i]),
            targets_fn=lambda i, seq=seq, scans=scans: seq.pseudo_labels(scans[i]).astype(np.int64),
            pose_fn=lambda i, seq=seq, scans=scans: seq.pose(scans[i])))
    return out


class StepBar:
    """A rich bar (step, loss, steps/s, ETA) on a terminal; otherwise a line after the first step and
    every 50 steps."""

    def __init__(self, total: int):
        self.total = total
        self.bar = None
        self.t0 = time.perf_counter()
        if sys.stderr.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
            self.bar = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("loss {task.fields[loss]:.3f} · {task.fields[rate]:.2f} steps/s"),
                                TimeRemainingColumn(), transient=True)
            self.task = self.bar.add_task("train", total=total, loss=float("nan"), rate=0.0)
            self.bar.start()
        self.first_step: int | None = None

    def __call__(self, step: int, total: int, row: dict) -> None:
        if self.first_step is None:
            self.first_step = step - 1
        rate = (step - self.first_step) / max(time.perf_counter() - self.t0, 1e-9)
        if self.bar is not None:
            self.bar.update(self.task, completed=step, loss=row["loss"], rate=rate)
        elif step == self.first_step + 1 or step % 50 == 0 or step == total:
            print(f"[{time.strftime('%H:%M:%S')}] train: step {step}/{total} loss {row['loss']:.4f} "
                  f"({rate:.2f} steps/s)", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


class TrainStage(Stage):
    name = "train"
    # synth is an input even when PCSS is off (then unused): the graph is static, and synth is cheap
    upstream = ("link", "synth")
    code_version = 1
    Params = TrainParams
    description = "the online segmenter, trained on pseudo-labels and synthetic sequences"
    in_process = True

    def units(self, ctx: StageContext) -> list[str]:
        return [UNIT]

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        from ..train.loop import Trainer
        from ..train.model import n_parameters
        from ..train.modelfile import save_model

        p: TrainParams = ctx.params
        cfg = train_config(p)
        real = real_sources(ctx)
        synth = synthetic_sources(ctx) if p.pcss and p.synthetic_ratio > 0 else []
        bar = StepBar(p.steps)
        t0 = time.perf_counter()
        try:
            trainer = Trainer(cfg, real, synth, ctx.artifact.work_dir(unit), on_step=bar)
            rows = trainer.run()
        finally:
            bar.close()
        save_model(trainer.model, out_dir / "model", dataclasses.asdict(p))
        write_table(out_dir / METRICS_TABLE, rows, TRAIN_METRICS_SCHEMA)
        plot_losses(rows, out_dir / LOSS_PLOT)
        loss = np.asarray(rows["loss"], dtype=np.float64)
        tail = max(1, len(loss) // 10)
        return {
            "steps": len(loss),
            "parameters": n_parameters(trainer.model),
            "first_loss": float(loss[:tail].mean()) if len(loss) else None,
            "final_loss": float(loss[-tail:].mean()) if len(loss) else None,
            "real_sequences": len(real),
            "synthetic_sequences": len(synth),
            "timing": {"train_s": round(time.perf_counter() - t0, 2),
                       "step_s_mean": float(np.mean(rows["seconds"])) if rows["seconds"] else None},
        }

    def summarize(self, ctx, unit_stats):
        return dict(unit_stats.get(UNIT, {}))

    def inspect_extra(self, artifact, units):
        """The loss curve, in tenths of the run."""
        if UNIT not in units:
            return {}
        t = read_table(artifact.unit_dir(UNIT) / METRICS_TABLE).to_pydict()
        n = len(t["step"])
        if not n:
            return {}
        edges = np.linspace(0, n, min(n, 10) + 1).astype(int)
        curve = {"steps": [], "stage": [], "loss": [], "dice": [], "bce": [], "consistency": []}
        for a, b in zip(edges[:-1], edges[1:]):
            curve["steps"].append(f"{t['step'][a]}–{t['step'][b - 1]}")
            curve["stage"].append(int(t["stage"][b - 1]))
            for k in ("loss", "dice", "bce", "consistency"):
                curve[k].append(round(float(np.mean(t[k][a:b])), 4))
        return {"loss_curve": curve}


def plot_losses(rows: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=100)
    steps = np.asarray(rows["step"])
    for key in ("loss", "dice", "bce", "consistency"):
        v = np.asarray(rows[key], dtype=np.float64)
        if len(v) and np.any(v):
            k = max(1, len(v) // 50)
            smooth = np.convolve(v, np.ones(k) / k, mode="valid")
            ax.plot(steps[k - 1:], smooth, label=key)
    ax.set_xlabel("step")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("training losses (moving average)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
