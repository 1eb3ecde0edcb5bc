"""`sft3d slurm`: the rendered submit script, run here with the array variables set, builds the same
artifacts as a serial run.

SLURM itself is not here, so `sbatch` is a stand-in on PATH that only records what it is given (its
options and the job body on stdin) and answers a job id, as `sbatch --parsable` does; the recorded
bodies are then run with bash exactly as a node would run them: every array task with its
SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT, then the commit job."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import output_files

from sft3d.app.project import Options, open_pipeline
from sft3d.cli import main

pytestmark = pytest.mark.slow  # runs sft3d in subprocesses

FAKE_SBATCH = """#!/bin/bash
# records one submission: its options (one per line) and the job body from stdin
n=$(find "$SBATCH_JOBS" -name '*.sh' | wc -l)
printf '%s\\n' "$@" > "$SBATCH_JOBS/$n.args"
cat > "$SBATCH_JOBS/$n.sh"
echo "$((1000 + n));testcluster"
"""


def _submit(script: Path, tmp: Path) -> list[tuple[list[str], str]]:
    """Run the submit script with the stand-in sbatch; the jobs it submitted, in order."""
    bin_dir, jobs = tmp / "bin", tmp / "jobs"
    bin_dir.mkdir()
    jobs.mkdir()
    (bin_dir / "sbatch").write_text(FAKE_SBATCH)
    (bin_dir / "sbatch").chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}", SBATCH_JOBS=str(jobs))
    r = subprocess.run(["bash", str(script)], capture_output=True, text=True, env=env, cwd=tmp)
    assert r.returncode == 0, r.stderr
    n = len(list(jobs.glob("*.sh")))
    return [((jobs / f"{k}.args").read_text().split(), (jobs / f"{k}.sh").read_text()) for k in range(n)]


def _run_job(body: str, cwd: Path, task: tuple[int, int] | None = None) -> None:
    env = dict(os.environ)
    if task is not None:
        env.update(SLURM_ARRAY_TASK_ID=str(task[0]), SLURM_ARRAY_TASK_COUNT=str(task[1]))
    r = subprocess.run(["bash"], input=body, capture_output=True, text=True, env=env, cwd=cwd, timeout=300)
    assert r.returncode == 0, r.stderr


def test_slurm_script_run_task_by_task_equals_a_serial_run(small_tree, tmp_path, monkeypatch):
    store = tmp_path / "store"
    monkeypatch.chdir(tmp_path)
    script = tmp_path / "aggregate.sh"
    r = CliRunner().invoke(
        main,
        ["slurm", "aggregate", "--root", str(small_tree), "--store", str(store), "--array-size", "2"]
        + ["--partition", "cpu", "--time", "0:30:00", "--set", "aggregate.window=2", "--out", str(script)],
    )
    assert r.exit_code == 0, r.output
    jobs = _submit(script, tmp_path)

    # ground's array, its commit after it, aggregate's array after that commit, its commit after it
    assert [re.search(r"--job-name=(\S+)", body).group(1) for _, body in jobs] == [
        "sft3d-ground",
        "sft3d-ground-commit",
        "sft3d-aggregate",
        "sft3d-aggregate-commit",
    ]
    assert "--parsable" in jobs[0][0] and not any(a.startswith("--dependency") for a in jobs[0][0])
    for k in (1, 2, 3):
        assert f"--dependency=afterok:{1000 + k - 1}" in jobs[k][0], jobs[k][0]
    for _, body in jobs:
        assert "#SBATCH --partition=cpu" in body and "#SBATCH --time=0:30:00" in body
        assert "#SBATCH --signal=B:TERM@120" in body and "\nexec " in body  # SIGTERM reaches sft3d itself
        assert f"--store {store}" in body and f"--root {small_tree}" in body and "--set aggregate.window=2" in body

    pipe = open_pipeline(Options(store=str(store), root=str(small_tree), sets=("aggregate.window=2",)))
    for _, body in jobs:
        m = re.search(r"#SBATCH --array=0-(\d+)", body)
        if m is None:  # a commit job
            assert re.search(r"sft3d\.cli commit (ground|aggregate) ", body)
            _run_job(body, tmp_path)
            continue
        n = int(m.group(1)) + 1
        assert n == 2 and '--shard "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"' in body
        for i in range(n):
            stage = re.search(r"sft3d\.cli run (\w+) ", body).group(1)
            assert not pipe.artifact(stage).is_complete()
            _run_job(body, tmp_path, (i, n))

    serial = open_pipeline(Options(store=str(tmp_path / "serial"), root=str(small_tree), sets=("aggregate.window=2",)))
    serial.run("aggregate")
    for stage in ("ground", "aggregate"):
        ours, theirs = pipe.artifact(stage), serial.artifact(stage)
        assert ours.is_complete() and ours.short == theirs.short
        assert output_files(ours.path) == output_files(theirs.path)  # byte-identical data files
        mine, ref = ours.manifest()["units"], theirs.manifest()["units"]
        assert {u: r["files"] for u, r in mine.items()} == {u: r["files"] for u, r in ref.items()}
        # the shards really were separate processes: units computed by more than one
        if stage == "ground":
            assert len({r["timing"]["pid"] for r in mine.values()}) == 2


def test_slurm_bad_options_are_one_line(small_tree, tmp_path):
    runner = CliRunner()
    base = ["--root", str(small_tree), "--store", str(tmp_path / "store")]
    r = runner.invoke(main, ["slurm", "ground", "--array-size", "0", *base])
    assert r.exit_code == 2 and r.output.strip() == "error: --array-size must be at least 1, got 0"
    r = runner.invoke(main, ["slurm", "nope", *base])
    assert r.exit_code == 1 and r.output.count("\n") == 1 and "unknown stage 'nope'" in r.output
    open_pipeline(Options(store=str(tmp_path / "store"), root=str(small_tree))).run("ground")
    r = runner.invoke(main, ["slurm", "ground", *base])
    assert r.exit_code == 1 and "nothing to submit" in r.output and r.output.count("\n") == 1
