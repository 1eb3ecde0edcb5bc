"""`sft3d slurm STAGE`: the batch path as a recipe. A bash script that submits, for every stage up to
STAGE that is not complete yet, an sbatch array job (task i of N runs ``sft3d run STAGE --shard i/N``)
and a commit job that depends on it (``sft3d commit STAGE`` once every task has succeeded); each
stage's array waits for the previous stage's commit, because a sharded run needs its upstream stages
complete.

Every job body is a plain bash script (its ``#SBATCH`` lines are comments to bash) handed to
``sbatch`` on its standard input, so the same text runs on a laptop with the array variables set.
"""

from __future__ import annotations

import os
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError, PipelineError
from .project import Options, open_pipeline, store_path

# SLURM sends SIGTERM at the time limit and SIGKILL KillWait (30 s by default) later. Asking for the
# signal this many seconds before the limit (``--signal=B:TERM@…``, to the batch shell, which ``exec``
# makes sft3d itself) gives sft3d the time to finish its training step, save its checkpoint and exit
# 143, so the next submission resumes instead of losing up to ``train.checkpoint_every`` steps.
SIGNAL_LEAD_S = 120
# slurmctld checks time limits every 30 s and sends that signal at the first check that finds the job
# within lead + 30 s of its end (measured with SLURM 22.05). A lead of 120 s on a 1-minute job sent it
# at the first check, 13 s after the start: any job under 2.5 minutes was stopped at once. So the lead
# is at most this share of the time limit (1 minute: SIGTERM 15–45 s before the end).
SIGNAL_LEAD_SHARE = 0.25

# The delimiter of the job bodies inside the submit script (quoted, so nothing in a body is
# expanded when the script is submitted, only when the job runs).
HEREDOC = "SBATCH"


@dataclass(frozen=True)
class Resources:
    """What every job asks SLURM for (None: the cluster's default)."""

    partition: str | None = None
    time: str | None = None  # e.g. 2:00:00
    cpus_per_task: int = 1  # also the -j of each array task
    mem: str | None = None  # e.g. 8G

    def signal_lead_s(self) -> int:
        """Seconds before the time limit that SLURM sends SIGTERM (``--signal=B:TERM@…``)."""
        limit = time_limit_s(self.time)
        return SIGNAL_LEAD_S if limit is None else min(SIGNAL_LEAD_S, int(limit * SIGNAL_LEAD_SHARE))

    def directives(self) -> list[str]:
        out = [f"--partition={self.partition}"] if self.partition else []
        out += [f"--time={self.time}"] if self.time else []
        out += [f"--cpus-per-task={self.cpus_per_task}"]
        out += [f"--mem={self.mem}"] if self.mem else []
        return out


SLURM_TIME = re.compile(r"(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?")


def time_limit_s(text: str | None) -> int | None:
    """A ``--time`` in seconds, rounded up to whole minutes as SLURM does; None when not given or
    unlimited. SLURM's formats: M, M:S, H:M:S, D-H, D-H:M, D-H:M:S."""
    if text is None or text.strip().lower() in ("", "infinite", "unlimited"):
        return None
    m = SLURM_TIME.fullmatch(text.strip())
    if m is None:
        raise ConfigError(f"--time {text!r} is not a SLURM time limit (M, M:S, H:M:S, D-H, D-H:M or D-H:M:S)")
    days, a, b, c = (int(g) if g is not None else None for g in m.groups())
    if days is not None:  # D-H[:M[:S]]
        seconds = days * 86400 + (a or 0) * 3600 + (b or 0) * 60 + (c or 0)
    elif c is not None:  # H:M:S
        seconds = (a or 0) * 3600 + (b or 0) * 60 + c
    elif b is not None:  # M:S
        seconds = (a or 0) * 60 + b
    else:  # M
        seconds = (a or 0) * 60
    return -(-seconds // 60) * 60


@dataclass(frozen=True)
class StageJobs:
    """One stage of the recipe: ``tasks`` array tasks, then its commit. ``note``: how ``tasks`` was
    chosen."""

    stage: str
    tasks: int
    note: str


def global_args(opts: Options) -> list[str]:
    """The global options as ``sft3d`` arguments, with paths made absolute (a job may start in
    another folder than the one the script was rendered in)."""
    args = ["--store", str(store_path(opts).absolute())]
    for flag, value, is_path in (
        ("--dataset", opts.dataset, False),
        ("--root", opts.root, True),
        ("--sequences", opts.sequences, False),
        ("--config", opts.config, True),
    ):
        if value:
            args += [flag, str(Path(value).absolute()) if is_path else str(value)]
    for s in opts.sets:
        args += ["--set", s]
    return args


def plan(opts: Options, stage: str, array_size: int | None) -> list[StageJobs]:
    """The stages up to ``stage`` that are not complete, each with its number of array tasks:
    ``array_size`` (at most the stage's units), else one task per unit. A stage whose units are known
    only once an upstream stage has run (e.g. aggregate's windows) gets the largest count before it."""
    if array_size is not None and array_size < 1:
        raise ConfigError(f"--array-size must be at least 1, got {array_size}")
    pipe = open_pipeline(opts)
    todo = [n for n in pipe.closure(stage) if not pipe.artifact(n).is_complete()]
    if not todo:
        raise PipelineError(
            f"{stage} and its upstream stages are complete ({pipe.artifact(stage).path}): nothing to submit"
        )
    out: list[StageJobs] = []
    for name in todo:
        try:
            n_units: int | None = len(pipe.units(name))
        except Exception:  # units that need an upstream stage's output, which does not exist yet
            n_units = None
        if n_units is not None:
            tasks = min(array_size, n_units) if array_size else n_units
            note = f"{n_units} unit{'s' if n_units != 1 else ''}" + (
                f", {tasks} tasks" if tasks != n_units else ", one task each"
            )
        else:
            tasks = array_size or max([j.tasks for j in out] or [1])
            note = f"its units are known once {', '.join(pipe.stages[name].upstream)} is complete; {tasks} tasks"
        out.append(StageJobs(name, max(1, tasks), note))
    return out


def _job(directives: list[str], commands: list[str]) -> list[str]:
    return ["#!/bin/bash", *(f"#SBATCH {d}" for d in directives), "set -euo pipefail", *commands]


def _submit(var: str, body: list[str], after: bool) -> list[str]:
    """``var=$(sbatch --parsable [--dependency=afterok:$after] <<'SBATCH' … SBATCH)``, then the bare
    job id (sbatch --parsable prints ``id`` or ``id;cluster``)."""
    dep = ' --dependency="afterok:$after"' if after else ""
    return [f"{var}=$(sbatch --parsable{dep} <<'{HEREDOC}'", *body, HEREDOC, ")", f'{var}="${{{var}%%;*}}"']


def render(
    opts: Options,
    stage: str,
    array_size: int | None = None,
    resources: Resources = Resources(),
    sft3d: tuple[str, ...] = ("sft3d",),
    workdir: Path | None = None,
) -> str:
    """The submit script for ``stage`` (see the module's docstring). ``sft3d``: the command that
    starts sft3d on the cluster's nodes (e.g. the absolute path of this one); ``workdir``: the folder
    the jobs run in (default: here), against which relative ``--set`` values resolve."""
    jobs = plan(opts, stage, array_size)
    exe = shlex.join(sft3d)
    workdir = (workdir or Path(os.getcwd())).absolute()
    args = global_args(opts)
    run_extra = ["--on-bad-scan", opts.on_bad_scan] if opts.on_bad_scan != "fail" else []
    logs = workdir / "slurm-logs"
    lines = [
        "#!/bin/bash",
        f"# sft3d slurm {stage}: for each stage below, an array job (task i of N runs `sft3d run STAGE",
        "# --shard i/N`) and a commit job that completes the stage once every task has succeeded; each",
        "# stage waits for the commit of the one before it. Submit with:  bash THIS_FILE",
        "# (every job body below is a plain bash script: with SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT",
        "# set it also runs without SLURM). Logs: " + str(logs),
        *(f"#   {j.stage}: {j.tasks} array task(s) ({j.note})" for j in jobs),
        "set -euo pipefail",
        f"mkdir -p {shlex.quote(str(logs))}",
        'after=""',
    ]
    common = [f"--chdir={workdir}", f"--signal=B:TERM@{resources.signal_lead_s()}"] + resources.directives()
    for k, j in enumerate(jobs):
        run = shlex.join(["run", j.stage, *args, *run_extra, "-j", str(resources.cpus_per_task), "-q"])
        commit = shlex.join(["commit", j.stage, *args])
        array_body = _job(
            [f"--job-name=sft3d-{j.stage}", f"--array=0-{j.tasks - 1}", f"--output={logs}/{j.stage}-%A_%a.out"]
            + common,
            [f'exec {exe} {run} --shard "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"'],
        )
        commit_body = _job(
            [f"--job-name=sft3d-{j.stage}-commit", f"--output={logs}/{j.stage}-commit-%j.out"] + common,
            [f"exec {exe} {commit}"],
        )
        lines += ["", f"# --- {j.stage}: {j.tasks} array task(s), then its commit"]
        lines += _submit("array", array_body, after=k > 0)
        lines += ['after="$array"']
        lines += _submit("commit", commit_body, after=True)
        lines += [f'echo "{j.stage}: array job $array ({j.tasks} tasks), commit job $commit"', 'after="$commit"']
    return "\n".join(lines) + "\n"
