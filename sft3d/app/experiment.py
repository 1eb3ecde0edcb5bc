"""``sft3d experiment``: the paper's tables as chains of ``train`` → ``infer`` → ``eval`` in the store.

Each variant × seed of an experiment (``sft3d/experiments/<name>.toml``, see ``experiment_defs``) is
a ``train`` on the training data (with its pseudo-labels and synthetic sequences), then ``infer
--model`` on each held-out test set, then ``eval`` against that set's ground truth. Every step is a
stage of the store, so a killed experiment resumes (training from its checkpoint) and a finished
variant is never computed again: the same configuration anywhere (in another experiment, too) has
the same fingerprint. ``train`` and ``infer`` run in a process of their own (``sft3d run STAGE``),
so the peak memory their units record is theirs; pseudo-labels and synthetic sequences run here
first, with the ``-j`` workers.

A store that lacks a run (another machine, a cleaned store) can take its rows from an earlier record
instead (``--reuse-runs RECORD``: the same model fingerprint, test set and id rule; ``experiment_reuse``).

``--budget MINUTES`` sets the training steps of every trained run from the time it may take, with
the step and inference costs measured on this machine (``STEP_SECONDS``, ``INFER_SECONDS_PER_SCAN``,
``RUN_OVERHEAD_S``)::

    steps = floor((60 · budget − Σ_runs (overhead + test scans · infer s/scan))
                  / (stage 1s · stage1_fraction · single-scan step + runs · (1 − stage1_fraction) · pair step))

over the distinct training runs of all experiments asked for (a configuration shared by two
experiments counts once), of which variants that differ only in stage-2 parameters share one stage
1 (the ``pretrain`` stage's artifact, trained once). Runs whose variant fixes ``train.steps`` (the paper-sized model of
``efficiency``) and the baselines are not in the sum; neither are the pseudo-labels and synthetic
sequences, computed once for all variants.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ConfigError, PipelineError, Terminated
from ..eval.baselines import BASELINES, baseline_pipeline
from ..eval.rules import METRIC_KEYS
from ..pipeline import ExecutorSpec, Pipeline, Store
from ..pipeline.progress import NullProgress, Progress
from ..sim.splits import SPLITS, TEST, TRAINING, split_of
from . import experiment_defs as defs
from .evaluation import evaluate_stage
from .experiment_report import ExperimentTables, efficiency_row, shown_path, write_tables
from .experiment_reuse import ReusedRuns, Wanted, infer_digest, infer_overrides
from .project import Options, open_pipeline, store_path

DEFAULT_TRAIN_ROOT = TRAINING.folder
DEFAULT_TEST_ROOT = TEST.folder
DEFAULT_REAL_ROOT = "../shared/data/semkitti-seq00-0to5"
# the tables go under the store unless --out says where (docs/results only when asked: a plain run
# must never overwrite the committed tables)
DEFAULT_OUT_DIR = "experiments"
DEFAULT_SEEDS = 3

# Measured on this machine (2 cores, CPU, float32, the C++ kernels) in the default recipe's training runs
# on the 3 × 120-scan training split (the mean `seconds` of their metrics.parquet, 3 runs, dc86f96: stage 1
# 0.46–0.48 s, stage 2 0.72–0.80 s; docs/results/paper/recipe/recipe.md): one tiny training step on a single scan / on
# a scan pair; online inference per scan (paper: benchmarks/train.py; docs/results/notes/benchmarks.md).
STEP_SECONDS = {"tiny": (0.47, 0.76)}
INFER_SECONDS_PER_SCAN = {"tiny": 0.34, "paper": 4.12}
RUN_OVERHEAD_S = 10.0  # two processes started per run (train, infer), each importing torch
STAGE1_FRACTION = 0.3  # train.stage1_fraction's default


@dataclass(frozen=True)
class TestSet:
    name: str  # "sim" | "real"
    dataset: str  # dataset preset
    root: str


@dataclass
class Settings:
    """What the command line says, beside the global options."""

    budget: float | None = None  # minutes for all the experiments asked for
    steps: int | None = None  # training steps of every run (instead of a budget)
    seeds: int = DEFAULT_SEEDS
    train_root: str | None = None
    test_root: str | None = None
    real_root: str | None = DEFAULT_REAL_ROOT  # None: no real test set
    out: str | None = None  # None: <store>/experiments
    command: str = ""  # the command line, for the tables
    note: str = ""  # free text for the tables (e.g. the simulation seeds)
    reuse: tuple[str, ...] = ()  # earlier records (NAME.runs.parquet) whose trained rows may stand in


@dataclass
class Plan:
    experiments: list[defs.Experiment]
    steps: int | None  # None: train.steps of the configuration
    train_opts: Options
    test_sets: dict[str, TestSet]
    notes: list[str] = field(default_factory=list)
    n_runs: int = 0  # distinct training runs the budget is shared by
    n_stage1: int = 0  # distinct stage 1s among them (pretrain artifacts, each trained once)
    data: dict[str, dict] = field(default_factory=dict)  # "train" / test-set name → data_identity, read once
    reuse: ReusedRuns = field(default_factory=ReusedRuns)

    def seeds_of(self, exp: defs.Experiment, settings: Settings) -> list[int]:
        return list(range(exp.seeds or settings.seeds))


def list_experiments() -> list[dict]:
    """Every shipped experiment: name, title, kind, variants (``sft3d experiment --list``)."""
    out = []
    for name, path in defs.known_experiments().items():
        e = defs.load(path)
        out.append({"name": name, "title": e.title, "kind": e.kind, "variants": [v.name for v in e.variants]})
    return out


def mean_step_seconds(preset: str = "tiny", stage1_fraction: float = STAGE1_FRACTION) -> float:
    single, pair = STEP_SECONDS[preset]
    return stage1_fraction * single + (1 - stage1_fraction) * pair


def steps_for_budget(
    budget_min: float, run_test_scans: list[int], preset: str = "tiny", n_stage1: int | None = None
) -> int:
    """Training steps per run so that runs with these test scan counts fit ``budget_min`` minutes,
    ``n_stage1`` of them training their own stage 1 (the others share one: default, none do)."""
    if budget_min <= 0:
        raise ConfigError(f"--budget {budget_min}: give a number of minutes > 0")
    if not run_test_scans:
        raise ConfigError("--budget: the experiments asked for have no training runs to share it")
    fixed = sum(RUN_OVERHEAD_S + n * INFER_SECONDS_PER_SCAN[preset] for n in run_test_scans)
    n_runs = len(run_test_scans)
    n1 = n_runs if n_stage1 is None else n_stage1
    single, pair = STEP_SECONDS[preset]
    # seconds per unit of "steps": every run's stage 2, and each distinct stage 1 once
    step_s = n1 * STAGE1_FRACTION * single + n_runs * (1 - STAGE1_FRACTION) * pair
    steps = math.floor((60 * budget_min - fixed) / step_s)
    if steps < 1:
        need = (fixed + step_s) / 60
        raise ConfigError(
            f"--budget {budget_min:g} is too small for {len(run_test_scans)} training runs: "
            f"at least {math.ceil(need * 10) / 10:g} minutes for one step each"
        )
    return steps


# --- planning -------------------------------------------------------------------------------


def plan(opts: Options, names: list[str], settings: Settings) -> Plan:
    """Load the experiments, check the data, and decide the training steps (from the budget)."""
    if settings.budget is not None and settings.steps is not None:
        raise ConfigError("give either --budget MINUTES or --steps N, not both")
    if settings.seeds < 1:
        raise ConfigError(f"--seeds {settings.seeds}: at least 1")
    paths = [p for n in names for p in defs.resolve_names(n)]
    experiments = [defs.load(p) for p in dict.fromkeys(paths)]
    train_opts = dataclasses.replace(
        opts, dataset=opts.dataset or "sim", root=settings.train_root or opts.root or DEFAULT_TRAIN_ROOT
    )
    p = Plan(experiments, settings.steps, train_opts, {})
    splits = sorted({e.split for e in experiments})
    if len(splits) > 1:
        raise ConfigError("these experiments score different splits (test and development): run them apart")
    p.test_sets = _test_sets(train_opts, settings, p.notes, splits[0])
    p.data = data_identities(p)
    _check_held_out(p)
    if settings.reuse:
        p.reuse = ReusedRuns.load(settings.reuse)
        p.reuse.check(p.data, code_versions(train_opts))
    _apply_budget(p, settings)
    return p


def data_identities(p: Plan) -> dict[str, dict]:
    """The training data's and each test set's identity (``data_identity``), as the tables name them."""
    data = {"train": data_identity(p.train_opts)}
    data.update({name: data_identity(_test_opts(p.train_opts, ts, ())) for name, ts in p.test_sets.items()})
    return data


def code_versions(opts: Options) -> dict[str, int | str]:
    """Every stage's code version here (the tables' records carry them)."""
    return {name: st.code_version for name, st in open_pipeline(opts).stages.items()}


def _test_sets(train_opts: Options, settings: Settings, notes: list[str], split: str = "test") -> dict[str, TestSet]:
    declared = SPLITS[split]
    make = "make sim-test" if split == "test" else "make sim-dev"
    sim_root = settings.test_root or declared.folder
    if not (Path(sim_root) / "sequences").is_dir():
        raise ConfigError(
            f"{sim_root}: no {split} data (sequences/ missing): `{make}` writes it, "
            "or pass --test-root DIR (simulated sequences of other seeds than the training data's)"
        )
    held = split_of(Path(sim_root))
    if held is not None and held != split:
        raise ConfigError(
            f"{sim_root}: holds the {held} split, and this experiment scores the {split} split "
            f"({declared.folder}, seed {declared.seed}: `{make}` writes it)"
        )
    out = {"sim": TestSet("sim", train_opts.dataset or "sim", sim_root)}
    real = settings.real_root
    if split == "development":
        return out  # the real scans are a test set: a choice is never made on them
    if real and (Path(real) / "sequences").is_dir():
        out["real"] = TestSet("real", "semantickitti", real)
    elif real:
        notes.append(f"the real test set is skipped: no SemanticKITTI scans at {real}")
    return out


def data_identity(opts: Options) -> dict:
    """Root, sequences, scans, and a digest of each sequence's first scan (what the tables name)."""
    pipe = open_pipeline(opts)
    ds = pipe.dataset.open()
    h = hashlib.blake2b(digest_size=8)
    seqs = {}
    firsts = {}
    for seq_id in ds.sequence_ids:
        seq = ds.sequence(seq_id)
        scans = list(seq.scan_ids)
        seqs[seq_id] = len(scans)
        first = seq.points(scans[0]).tobytes()
        h.update(first)
        firsts[seq_id] = hashlib.blake2b(first, digest_size=8).hexdigest()
    return {
        "root": shown_path(opts.root),
        "preset": opts.dataset,
        "sequences": seqs,
        "digest": h.hexdigest(),
        "first_scans": firsts,
    }


def _check_held_out(p: Plan) -> None:
    """No test sequence is one of the training sequences (by the digest of each one's first scan)."""
    trained_on = {d: s for s, d in p.data["train"]["first_scans"].items()}
    for name, ts in p.test_sets.items():
        shared = [(s, trained_on[d]) for s, d in p.data[name]["first_scans"].items() if d in trained_on]
        if shared:
            pairs = ", ".join(f"{s} = training {t}" for s, t in shared)
            raise ConfigError(
                f"{ts.root}: test sequence(s) {pairs} of {p.train_opts.root}: held-out sequences must come "
                "from other seeds (make sim-test)"
            )


def _apply_budget(p: Plan, settings: Settings) -> None:
    if settings.budget is None:
        return
    scans = {name: sum(p.data[name]["sequences"].values()) for name in p.test_sets}
    runs: dict[tuple[str, int], int] = {}  # distinct (training run, seed) → scans inferred for it
    stage1: set[str] = set()  # distinct stage 1s (pretrain artifacts): shared between their runs
    for exp in p.experiments:
        used = _used_test_sets(exp, p)
        n_rules = max(len(exp.id_rules), 1)  # one inference per id rule
        for v in exp.variants:
            fixed = any(s.startswith("train.steps=") for s in v.sets)
            if not (v.trained and v.runnable) or fixed:
                continue
            for seed in p.seeds_of(exp, settings):
                train_fp, pretrain_fp = _train_key(p, exp, v, seed)
                key = (train_fp, seed)
                tested = n_rules * sum(scans[t.name] for t in used)
                runs[key] = max(runs.get(key, 0), tested)
                stage1.add(pretrain_fp)
    p.n_runs = len(runs)
    p.n_stage1 = len(stage1)
    p.steps = steps_for_budget(settings.budget, list(runs.values()), n_stage1=p.n_stage1)


def _train_key(p: Plan, exp: defs.Experiment, v: defs.Variant, seed: int) -> tuple[str, str]:
    """The fingerprints of the variant's model and of its stage 1, with the steps fixed (they are
    what is decided; any one value tells the same configurations apart)."""
    sets = _train_sets(p.train_opts.sets, exp, v, seed, None) + ("train.steps=1000",)
    pipe = open_pipeline(dataclasses.replace(p.train_opts, sets=sets))
    return pipe.fingerprint("train"), pipe.fingerprint("pretrain")


def _used_test_sets(exp: defs.Experiment, p: Plan) -> list[TestSet]:
    """The experiment's test sets that exist here; the held-out simulated set when none does."""
    used = [p.test_sets[t] for t in exp.test_sets if t in p.test_sets]
    return used or [p.test_sets["sim"]]


def _train_sets(user: tuple[str, ...], exp: defs.Experiment, v: defs.Variant, seed: int, steps: int | None):
    """``--set`` order: the user's, the experiment's [base], the variant's, then seed and steps."""
    sets = tuple(user) + exp.base_sets + v.sets + (f"train.seed={seed}", f"synth.seed={seed}")
    if steps is not None and not any(s.startswith("train.steps=") for s in v.sets):
        sets += (f"train.steps={steps}",)
    return sets


def _test_opts(train_opts: Options, ts: TestSet, sets: tuple[str, ...]) -> Options:
    return Options(
        store=train_opts.store,
        dataset=ts.dataset,
        root=ts.root,
        config=train_opts.config,
        sets=sets,
        on_bad_scan=train_opts.on_bad_scan,
    )


# --- running --------------------------------------------------------------------------------


class Eta:
    """The progress line's count and finishing time of the training runs still to do: the mean
    wall time of the runs finished in this command (training and their inferences), else the
    steps at the machine's measured step cost (``mean_step_seconds``)."""

    def __init__(self, todo: int, clock: Callable[[], float] = time.time):
        self.todo = todo  # training runs to do when the command started
        self.started_runs = 0
        self.durations: list[float] = []
        self.clock = clock

    def started(self) -> None:
        self.started_runs += 1

    def finished(self, seconds: float) -> None:
        if self.started_runs > len(self.durations):  # only runs this command trained count
            self.durations.append(seconds)

    def line(self, steps: int, stage1_stored: int = 0) -> str:
        """``steps``: the run's ``train.steps``; ``stage1_stored``: how many of them are stage-1 steps
        already in the store (its shared pretrain artifact), which the run does not train again."""
        k = self.started_runs + 1
        left = max(self.todo - self.started_runs, 1)  # this run and the ones after it
        if self.durations:
            per_run = sum(self.durations) / len(self.durations)
            how = "the mean of the runs finished"
        elif stage1_stored:
            per_run = (steps - stage1_stored) * STEP_SECONDS["tiny"][1] + RUN_OVERHEAD_S  # pair steps only
            how = "estimated from the step cost, stage 1 stored"
        else:
            per_run = steps * mean_step_seconds() + RUN_OVERHEAD_S
            how = "estimated from the step cost"
        end = time.strftime("%H:%M", time.localtime(self.clock() + left * per_run))
        return f"training run {k} of {max(self.todo, k)}, ETA {end} ({left} × {per_run / 60:.1f} min, {how})"


@dataclass
class Runner:
    plan: Plan
    settings: Settings
    spec: ExecutorSpec = ExecutorSpec()
    progress: Progress = field(default_factory=NullProgress)
    say: Callable[[str], None] = lambda text: None
    eta: Eta = field(default_factory=lambda: Eta(0))

    def pipeline(self, exp: defs.Experiment, v: defs.Variant, seed: int) -> tuple[Options, Pipeline]:
        """The options and pipeline of the variant's training run (nothing is run)."""
        opts = dataclasses.replace(
            self.plan.train_opts, sets=_train_sets(self.plan.train_opts.sets, exp, v, seed, self.plan.steps)
        )
        return opts, open_pipeline(opts)

    def note_synth(self, pipe: Pipeline) -> None:
        """The run's synthetic sequences' notes (e.g. more objects asked for than the database holds) into
        the tables' header, whenever the store holds them: a run found finished keeps its note too."""
        if not pipe.artifact("synth").is_complete():
            return  # a run taken from a record, its synthetic sequences not made here
        for note in pipe.artifact("synth").manifest()["summary"].get("notes", []):
            note = f"synth: {note}"
            if note not in self.plan.notes:
                self.plan.notes.append(note)
                self.say(f"warning: {note}")

    def train(self, exp: defs.Experiment, v: defs.Variant, seed: int) -> tuple[Options, Pipeline]:
        opts, pipe = self.pipeline(exp, v, seed)
        if pipe.artifact("train").is_complete():
            self.note_synth(pipe)  # a run found finished in the store: its notes are the table's too
            return opts, pipe
        pipe.run("synth", self.spec, None, self.progress)  # pseudo-labels, synthetic sequences: here
        self.note_synth(pipe)  # before the training starts
        params = pipe.params["train"]
        stored = pipe.params["pretrain"].steps if pipe.artifact("pretrain").is_complete() else 0
        self.say(
            f"{exp.name} / {v.name} / seed {seed}: train ({params.steps} steps); {self.eta.line(params.steps, stored)}"
        )
        self.eta.started()
        run_in_child("train", opts)  # its upstream stages first
        return opts, pipe

    def infer(self, train_pipe: Pipeline, ts: TestSet, sets: tuple[str, ...]) -> tuple[Options, Pipeline]:
        model = _relative(train_pipe.reader("train").model_dir())
        opts = _test_opts(self.plan.train_opts, ts, sets + (f"infer.model={model}",))
        pipe = open_pipeline(opts)
        if not pipe.artifact("infer").is_complete():
            self.say(f"  infer on {ts.name} ({ts.root})")
            run_in_child("infer", opts)
        return opts, pipe


def run_in_child(stage: str, opts: Options) -> None:
    """``sft3d run STAGE`` with these options in a process of its own (its peak memory is its own);
    its progress lines go to stderr; a failure is one line."""
    cmd = [sys.executable, "-m", "sft3d.cli", "run", stage, "-q", *cli_args(opts)]
    env = dict(os.environ)
    pkg_parent = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([pkg_parent, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, preexec_fn=_die_with_parent
    )
    last = ""
    assert proc.stderr is not None
    try:
        for line in proc.stderr:
            sys.stderr.write(line)
            last = line.strip() or last
        code = proc.wait()
    except KeyboardInterrupt as stop:  # Ctrl-C or SIGTERM here: the child finishes its step and saves
        proc.send_signal(signal.SIGTERM if isinstance(stop, Terminated) else signal.SIGINT)
        proc.wait()
        raise
    if code == 130:
        raise KeyboardInterrupt
    if code == 143:
        raise Terminated
    if proc.returncode != 0:
        raise PipelineError(f"`sft3d run {stage}` failed (exit {proc.returncode}): {last.removeprefix('error: ')}")


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Linux: the child gets SIGTERM when the experiment's process dies (kill -9 included)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def cli_args(opts: Options) -> list[str]:
    """The global options as ``sft3d`` arguments."""
    args = []
    for flag, value in (
        ("--store", opts.store),
        ("--dataset", opts.dataset),
        ("--root", opts.root),
        ("--sequences", opts.sequences),
        ("--config", opts.config),
    ):
        if value:
            args += [flag, str(value)]
    for s in opts.sets:
        args += ["--set", s]
    return args


def command_line(opts: Options, name: str, s: Settings) -> str:
    """The ``sft3d experiment`` command that (re)makes these tables, from the parsed options."""
    args = ["sft3d", "experiment", name, *cli_args(opts)]
    for flag, value in (
        ("--budget", s.budget),
        ("--steps", s.steps),
        ("--train-root", s.train_root),
        ("--test-root", s.test_root),
        ("--out", s.out),
    ):
        if value is not None:
            args += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    args += ["--seeds", str(s.seeds)]
    args += ["--real-root", s.real_root] if s.real_root else ["--no-real"]
    for record in s.reuse:
        args += ["--reuse-runs", shown_path(record)]
    return shlex.join(args)


def _relative(path: Path) -> Path:
    """``path`` relative to the working directory when it lies under it: the tables' commands then run
    from a fresh checkout with the same store (a model's path is not in the infer fingerprint)."""
    try:
        return path.resolve().relative_to(Path.cwd().resolve())
    except ValueError:
        return path


def eval_command(opts: Options, stage: str) -> str:
    """The ``sft3d eval`` command line that gives a row's numbers."""
    return shlex.join(["sft3d", "eval", *cli_args(opts), "--pred-stage", stage, "--json"])


def run_accuracy(runner: Runner, exp: defs.Experiment) -> list[dict]:
    rows = []
    for v in exp.variants:
        for ts in _used_test_sets(exp, runner.plan):
            if not v.runnable:
                rows.append(_row(exp, v, None, ts, {}, note=v.not_run_reason()))
            elif not v.trained:
                rows.append(_baseline_row(runner, exp, v, ts))
        if v.trained and v.runnable:
            for seed in runner.plan.seeds_of(exp, runner.settings):
                rows += _trained_rows(runner, exp, v, seed)
    return rows


def _infer_sets(train_opts: Options, rule: str | None) -> tuple[str, ...]:
    """The ``--set`` of a trained run's inference with id rule ``rule`` (None: the configuration's),
    its model left out."""
    return train_opts.sets + ((f"infer.ids={rule}",) if rule else ())


def _wanted_rows(p: Plan, exp: defs.Experiment, train_opts: Options) -> list[Wanted]:
    """Each row a trained run gives (test set × id rule, in their order), as a record must match it."""
    out = []
    for ts in _used_test_sets(exp, p):
        for rule in exp.id_rules or (None,):
            sets = _infer_sets(train_opts, rule)
            params = open_pipeline(_test_opts(train_opts, ts, sets)).params["infer"]
            out.append(Wanted(ts.name, shown_path(ts.root), params.ids, infer_overrides(sets), infer_digest(params)))
    return out


def _reused_rows(
    p: Plan, exp: defs.Experiment, v: defs.Variant, seed: int, opts: Options, pipe: Pipeline
) -> list[dict] | None:
    """The run's rows from a record given with ``--reuse-runs``, when the store does not hold its model:
    on this command's columns (a record's older or newer columns left out), named as this variant."""
    if not p.reuse.records or exp.kind == "efficiency" or pipe.artifact("train").is_complete():
        return None
    steps = int(pipe.params["train"].steps)
    rows = p.reuse.rows_for(exp.name, pipe.artifact("train").short, _wanted_rows(p, exp, opts), steps)
    if rows is None:
        return None
    out = []
    for r in rows:
        row = _row(exp, v, seed, p.test_sets[r["test_set"]], {})
        row.update({k: r[k] for k in row if k in r and k not in ("experiment", "variant", "label")})
        out.append(row)
    return out


def _trained_rows(runner: Runner, exp: defs.Experiment, v: defs.Variant, seed: int) -> list[dict]:
    t0 = time.perf_counter()
    opts, pipe = runner.pipeline(exp, v, seed)
    reused = _reused_rows(runner.plan, exp, v, seed, opts, pipe)
    if reused is not None:
        runner.say(f"{exp.name} / {v.name} / seed {seed}: rows from {reused[0]['reused_from']} (not trained here)")
        runner.note_synth(pipe)
        return reused
    train_opts, train_pipe = runner.train(exp, v, seed)
    out = []
    for ts in _used_test_sets(exp, runner.plan):
        for rule in exp.id_rules or (None,):
            test_opts, pipe = runner.infer(train_pipe, ts, _infer_sets(train_opts, rule))
            scores = evaluate_stage(pipe, "infer").summary()
            row = _row(exp, v, seed, ts, scores)
            row.update(
                ids=pipe.params["infer"].ids,
                steps=int(train_pipe.params["train"].steps),
                train_fp=train_pipe.artifact("train").short,
                pred_stage="infer",
                pred_fp=pipe.artifact("infer").short,
                infer_params=infer_digest(pipe.params["infer"]),
                eval_command=eval_command(test_opts, "infer"),
                seconds=round(time.perf_counter() - t0, 1),
            )
            out.append(row)
    runner.eta.finished(time.perf_counter() - t0)
    return out


def _baseline_row(runner: Runner, exp: defs.Experiment, v: defs.Variant, ts: TestSet) -> dict:
    t0 = time.perf_counter()
    sets = tuple(runner.plan.train_opts.sets) + exp.base_sets
    test_opts = _test_opts(runner.plan.train_opts, ts, sets)
    b = BASELINES[v.baseline]
    bp = baseline_pipeline(open_pipeline(test_opts), b, sets)
    runner.say(f"{exp.name} / {v.name}: the baseline on {ts.name} ({ts.root})")
    bp.run(b.stage, runner.spec, None, runner.progress)
    row = _row(exp, v, None, ts, evaluate_stage(bp, b.stage).summary())
    row.update(
        pred_stage=b.stage,
        pred_fp=bp.artifact(b.stage).short,
        eval_command="sft3d compare " + shlex.join([*cli_args(test_opts), "--methods", b.name]),
        seconds=round(time.perf_counter() - t0, 1),
    )
    return row


def _row(exp: defs.Experiment, v: defs.Variant, seed: int | None, ts: TestSet, scores: dict, note: str = "") -> dict:
    row = {
        "experiment": exp.name,
        "variant": v.name,
        "label": v.label,
        "kind": "baseline" if v.baseline else "trained",
        "seed": -1 if seed is None else seed,
        "test_set": ts.name,
        "test_root": ts.root,
        "ids": "",  # the trained rows': the infer.ids rule their predictions were made with
        **{k: scores.get(k) for k in METRIC_KEYS},
        "n_gt": scores.get("n_gt"),
        "steps": 0,
        "train_fp": "",
        "pred_stage": "",
        "pred_fp": "",
        "infer_params": "",  # the trained rows': a digest of the inference's parameters, its model left out
        "eval_command": "",
        "seconds": 0.0,
        "note": note,
        "reused_from": "",  # "RECORD @ commit" when the row comes from an earlier record (--reuse-runs)
    }
    return row


def run_efficiency(runner: Runner, exp: defs.Experiment) -> list[dict]:
    rows = []
    for v in exp.variants:
        if not v.runnable:
            rows.append({"variant": v.name, "note": v.not_run_reason()})
            continue
        for seed in runner.plan.seeds_of(exp, runner.settings):
            t0 = time.perf_counter()
            train_opts, train_pipe = runner.train(exp, v, seed)
            for ts in _used_test_sets(exp, runner.plan):
                _, pipe = runner.infer(train_pipe, ts, train_opts.sets)
                rows.append(efficiency_row(exp.name, v.name, seed, ts.name, train_pipe, pipe))
            runner.eta.finished(time.perf_counter() - t0)
    return rows


@dataclass
class ExperimentOutcome:
    experiment: defs.Experiment
    tables: ExperimentTables


def run_experiments(
    opts: Options,
    names: list[str],
    settings: Settings,
    spec: ExecutorSpec = ExecutorSpec(),
    progress: Progress | None = None,
    say: Callable[[str], None] = lambda text: None,
) -> tuple[Plan, list[ExperimentOutcome]]:
    """Plan and run the experiments; each one's tables are written as soon as it is done."""
    p = plan(opts, names, settings)
    for n in p.notes:
        say(f"note: {n}")
    say(_plan_line(p, settings))
    runner = Runner(p, settings, spec, progress or NullProgress(), say, Eta(runs_to_do(p, settings)))
    outcomes = []
    for exp in p.experiments:
        rows = run_efficiency(runner, exp) if exp.kind == "efficiency" else run_accuracy(runner, exp)
        notes = p.notes + p.reuse.notes(exp.name)
        tables = write_tables(exp, rows, tables_dir(opts, settings), _header(p, settings, p.data), notes)
        say(f"{exp.name}: {tables.markdown}")
        outcomes.append(ExperimentOutcome(exp, tables))
    return p, outcomes


def tables_dir(opts: Options, settings: Settings) -> Path:
    """``--out``, else the store's results folder ``experiments/`` (which gc leaves alone)."""
    if settings.out:
        return Path(settings.out)
    return Store(store_path(opts)).results_dir(DEFAULT_OUT_DIR)


def dry_run(opts: Options, names: list[str], settings: Settings) -> list[str]:
    """What ``run_experiments`` would do: the plan line, the notes, and per experiment how many of its
    training runs are already complete in the store (nothing is computed)."""
    p = plan(opts, names, settings)
    lines = [f"note: {n}" for n in p.notes] + [_plan_line(p, settings)]
    runs = _training_runs(p, settings)
    for exp in p.experiments:
        mine = runs[exp.name]
        skipped = [v.name for v in exp.variants if not v.runnable]
        extra = f"; not runnable: {', '.join(skipped)}" if skipped else ""
        done = sum(mine.values())
        where = " (in the store or a record given)" if p.reuse.records else ""
        lines.append(f"{exp.name}: {done} training runs complete{where}, {len(mine) - done} to run{extra}")
    return lines


def _training_runs(p: Plan, settings: Settings) -> dict[str, dict[str, bool]]:
    """Per experiment, its distinct training runs (by the train artifact's fingerprint: variants that
    differ only in inference are one run) and whether each is done: complete in the store, or its rows
    in a record given with ``--reuse-runs``."""
    out: dict[str, dict[str, bool]] = {}
    for exp in p.experiments:
        runs = out.setdefault(exp.name, {})
        for v in exp.variants:
            if not (v.trained and v.runnable):
                continue
            for seed in p.seeds_of(exp, settings):
                sets = _train_sets(p.train_opts.sets, exp, v, seed, p.steps)
                opts = dataclasses.replace(p.train_opts, sets=sets)
                pipe = open_pipeline(opts)
                art = pipe.artifact("train")
                steps = int(pipe.params["train"].steps)
                reusable = bool(p.reuse.records) and exp.kind != "efficiency"
                reused = reusable and p.reuse.has(art.short, _wanted_rows(p, exp, opts), steps)
                # a run shared by several variants is done when every one of them finds it
                runs[art.fp] = art.is_complete() or (runs.get(art.fp, True) and reused)
    return out


def runs_to_do(p: Plan, settings: Settings) -> int:
    """The training runs the plan still has to do, each counted once however many experiments share it."""
    return len({fp for runs in _training_runs(p, settings).values() for fp, done in runs.items() if not done})


def _plan_line(p: Plan, settings: Settings) -> str:
    names = ", ".join(e.name for e in p.experiments)
    if settings.budget is None:
        steps = f"{p.steps} steps per run" if p.steps else "train.steps of the configuration"
        return f"experiments {names}: {steps}"
    return (
        f"experiments {names}: budget {settings.budget:g} min → {p.steps} steps for each of {p.n_runs} "
        f"distinct training runs, which share {p.n_stage1} stage 1s (≈{mean_step_seconds():.2f} s per step "
        "here, with the test inferences; baselines, pseudo-labels and synthetic sequences "
        "not counted)"
    )


def _header(p: Plan, settings: Settings, data: dict) -> dict:
    return {
        "command": settings.command,
        "commit": git_commit(),
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
        "data": data,
        "steps": p.steps,
        "budget": settings.budget,
        "note": settings.note,
        "code_versions": code_versions(p.train_opts),
    }


def git_commit() -> str:
    """The package checkout's commit (short), marked ``+changes`` when the work tree differs."""
    here = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return head + (" +changes" if dirty else "")
