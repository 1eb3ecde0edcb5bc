"""`sft3d slurm`: the rendered submit script, submitted to a real SLURM, builds the same artifacts as a
serial run; a cancelled array and a job at its time limit keep their finished units, and the same
script submitted again completes the stage without redoing them.

The real SLURM is the session's ``slurm`` fixture (tests/slurm_cluster.py: munged, slurmctld and
slurmd on this host, a 2-CPU node in partition ``cpu``); those tests skip where SLURM is not installed
or this is not root. There, and only there, a stand-in ``sbatch`` on PATH records each submission (its
options and the job body on stdin) and the recorded bodies are run with bash as a node would run
them: what can be checked without SLURM.

Slow units come from ``slowkitti``, a dataset adapter added through ``$SFT3D_ADAPTERS`` as a user's
plugin would be: SemanticKITTI read with a pause of ``$SLOW_KITTI_DELAY_S`` seconds before every scan
(same data, same outputs; the jobs inherit the variables from the submitting shell)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import output_files
from kitti_tree import write_kitti_tree
from slurm_cluster import PARTITION, wait_for, why_unavailable

from sft3d.app.project import Options, open_pipeline
from sft3d.app.slurm import Resources, time_limit_s
from sft3d.cli import main
from sft3d.data import registry
from sft3d.errors import ConfigError

pytestmark = pytest.mark.slow  # runs sft3d in subprocesses, SLURM jobs

# ---------------------------------------------------------------------------------------------------
# helpers


def _render(stage: str, *args: str, out: Path) -> str:
    r = CliRunner().invoke(main, ["slurm", stage, *args, "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out.read_text()


SUBMITTED = re.compile(r"^(\w+): array job (\d+) \((\d+) tasks\), commit job (\d+)$", re.M)


def _submit(script: Path, env: dict[str, str] | None = None) -> dict[str, tuple[int, int, int]]:
    """``bash script`` against the real SLURM; per stage, (array job id, tasks, commit job id) as the
    script reports them."""
    r = subprocess.run(["bash", str(script)], capture_output=True, text=True, env=env, cwd=script.parent, timeout=60)
    assert r.returncode == 0, r.stderr
    found = {m[1]: (int(m[2]), int(m[3]), int(m[4])) for m in SUBMITTED.finditer(r.stdout)}
    assert found, r.stdout
    return found


def _ids(submitted) -> list[int]:
    return [i for array, _, commit in submitted.values() for i in (array, commit)]


def _units(store: Path, stage: str) -> dict[str, bytes]:
    """The committed units of ``stage`` (one artifact in the store): unit id → its unit.json."""
    return {p.parent.name: p.read_bytes() for p in store.glob(f"{stage}/*/*/unit.json")}


def _status(*args: str) -> dict[str, dict]:
    r = CliRunner().invoke(main, ["status", "--json", *args])
    assert r.exit_code == 0, r.output
    return {s["stage"]: s for s in json.loads(r.output)}


def _assert_as_serial(opts: Options, stage: str, serial_store: Path) -> None:
    """The artifacts of ``stage`` and those upstream of it in ``opts.store`` hold the same data files,
    byte for byte, and the same units as a serial run of ``stage`` in ``serial_store``."""
    serial = open_pipeline(dataclasses.replace(opts, store=str(serial_store)))
    serial.run(stage)
    ours = open_pipeline(opts)
    for name in serial.closure(stage):
        mine, ref = ours.artifact(name), serial.artifact(name)
        assert mine.is_complete() and mine.short == ref.short
        assert output_files(mine.path) == output_files(ref.path)
        files = {u: r["files"] for u, r in mine.manifest()["units"].items()}
        assert files == {u: r["files"] for u, r in ref.manifest()["units"].items()}


SLOW_ADAPTER = '''
"""SemanticKITTI, each scan read after a pause of $SLOW_KITTI_DELAY_S seconds."""
import os
import time

from sft3d.data import semantickitti
from sft3d.data.registry import Adapter, register


class SlowKitti(semantickitti.SemanticKitti):
    name = "slowkitti"

    def sequence(self, seq_id):
        seq = super().sequence(seq_id)
        read = seq.points

        def points(scan):
            time.sleep(float(os.environ.get("SLOW_KITTI_DELAY_S", "0")))
            return read(scan)

        seq.points = points
        return seq


ADAPTER = register(Adapter(name="slowkitti", dataset=SlowKitti, presets={"slowkitti": {}},
                           rules=dict(semantickitti.ADAPTER.rules)), __name__)
'''


@pytest.fixture
def slowkitti(tmp_path, monkeypatch):
    """The ``slowkitti`` adapter, here and in every process started with this environment."""
    plugin = tmp_path / "plugins"
    plugin.mkdir()
    (plugin / "sft3d_slow_kitti.py").write_text(textwrap.dedent(SLOW_ADAPTER))
    monkeypatch.syspath_prepend(str(plugin))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(plugin), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv(registry.ENV_MODULES, "sft3d_slow_kitti")
    monkeypatch.setenv("SLOW_KITTI_DELAY_S", "0")
    yield "slowkitti"
    registry._ADAPTERS.pop("slowkitti", None)
    registry._MODULES.pop("slowkitti", None)
    registry._scanned = False
    sys.modules.pop("sft3d_slow_kitti", None)


# ---------------------------------------------------------------------------------------------------
# the recipe itself (no SLURM needed)


def test_time_limits_and_the_signal_lead():
    assert [time_limit_s(t) for t in ("1", "0:30", "1:30", "2:00:00", "1-0", "1-2:30", "1-0:0:1")] == [
        60,
        60,  # SLURM rounds up to whole minutes
        120,
        7200,
        86400,
        86400 + 2 * 3600 + 30 * 60,
        86400 + 60,
    ]
    assert time_limit_s(None) is None and time_limit_s("UNLIMITED") is None
    with pytest.raises(ConfigError, match=r"--time '2h' is not a SLURM time limit"):
        time_limit_s("2h")
    # 120 s before the limit, at most a quarter of it (slurmctld sends it up to 30 s earlier still)
    assert [Resources(time=t).signal_lead_s() for t in (None, "2:00:00", "8", "0:01:00", "4")] == [
        120,
        120,
        120,
        15,
        60,
    ]


def test_slurm_bad_options_are_one_line(small_tree, tmp_path):
    runner = CliRunner()
    base = ["--root", str(small_tree), "--store", str(tmp_path / "store")]
    r = runner.invoke(main, ["slurm", "ground", "--array-size", "0", *base])
    assert r.exit_code == 2 and r.output.strip() == "error: --array-size must be at least 1, got 0"
    r = runner.invoke(main, ["slurm", "ground", "--time", "2h", *base])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and "--time '2h' is not a SLURM time limit" in r.output
    r = runner.invoke(main, ["slurm", "nope", *base])
    assert r.exit_code == 1 and r.output.count("\n") == 1 and "unknown stage 'nope'" in r.output
    open_pipeline(Options(store=str(tmp_path / "store"), root=str(small_tree))).run("ground")
    r = runner.invoke(main, ["slurm", "ground", *base])
    assert r.exit_code == 1 and "nothing to submit" in r.output and r.output.count("\n") == 1


# ---------------------------------------------------------------------------------------------------
# a real SLURM


def test_real_slurm_runs_the_recipe_to_the_outputs_of_a_serial_run(slurm, small_tree, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    store, sets = tmp_path / "store", ("aggregate.window=2",)
    args = ["--root", str(small_tree), "--store", str(store), "--set", sets[0]]
    _render(
        "aggregate", *args, "--array-size", "2", "--partition", PARTITION, "--time", "0:30:00", out=tmp_path / "x.sh"
    )
    submitted = _submit(tmp_path / "x.sh")
    assert {s: t for s, (_, t, _) in submitted.items()} == {"ground": 2, "aggregate": 2}

    jobs = slurm.wait_settled(_ids(submitted), timeout=300)
    assert {j.state for j in jobs.values()} == {"COMPLETED"}, jobs
    assert len(jobs) == 6  # 2 + 1 + 2 + 1: every array task and commit ran as a job of its own
    for j in jobs.values():
        assert j.fields["Partition"] == PARTITION and j.fields["TimeLimit"] == "00:30:00" and j.exit_code == "0:0"
    # each stage's array started after the commit before it ended, each commit after its array
    (g, _, gc), (a, _, ac) = submitted["ground"], submitted["aggregate"]
    order = [
        [k for k in jobs if k.startswith(f"{g}_")],
        [str(gc)],
        [k for k in jobs if k.startswith(f"{a}_")],
        [str(ac)],
    ]
    for before, after in zip(order, order[1:], strict=False):
        assert max(jobs[k].fields["EndTime"] for k in before) <= min(jobs[k].fields["StartTime"] for k in after)

    _assert_as_serial(Options(store=str(store), root=str(small_tree), sets=sets), "aggregate", tmp_path / "serial")
    pids = {json.loads(r)["timing"]["pid"] for r in _units(store, "ground").values()}
    assert len(pids) == 2  # the two array tasks computed the three units
    st = _status(*args)
    assert st["ground"]["state"] == st["aggregate"]["state"] == "FRESH"


def test_real_slurm_runs_a_chunked_ground_to_the_outputs_of_a_serial_run(slurm, tmp_path, monkeypatch):
    """Ground split inside its sequences (``ground.chunk_scans``): one array task per chunk, and
    aggregate's tasks reading the masks composed from the chunks, as a serial run."""
    monkeypatch.chdir(tmp_path)
    root = write_kitti_tree(tmp_path / "data", n_sequences=2, n_scans=5, seed=4)
    store, sets = tmp_path / "store", ("ground.chunk_scans=2", "aggregate.window=3", "aggregate.stride=3")
    args = ["--root", str(root), "--store", str(store), *[a for s in sets for a in ("--set", s)]]
    _render("aggregate", *args, "--partition", PARTITION, "--time", "0:30:00", out=tmp_path / "x.sh")
    submitted = _submit(tmp_path / "x.sh")
    # 3 chunks of each 5-scan sequence, 2 windows of each
    assert {s: t for s, (_, t, _) in submitted.items()} == {"ground": 6, "aggregate": 4}
    jobs = slurm.wait_settled(_ids(submitted), timeout=300)
    assert {j.state for j in jobs.values()} == {"COMPLETED"}, jobs
    _assert_as_serial(Options(store=str(store), root=str(root), sets=sets), "aggregate", tmp_path / "serial")
    units = json.loads(CliRunner().invoke(main, ["inspect", "ground", "--json", *args]).output)["units"]
    assert sorted(units) == [f"{s}/c000{k}" for s in ("00", "01") for k in range(3)]
    st = _status(*args)
    assert st["ground"]["state"] == st["aggregate"]["state"] == "FRESH"


def _slow_tree(tmp_path: Path, n_sequences: int) -> Path:
    return write_kitti_tree(tmp_path / "data", n_sequences=n_sequences, n_scans=2, seed=7)


def test_real_slurm_scancel_then_the_same_script_finishes_without_redoing_units(
    slurm, slowkitti, tmp_path, monkeypatch
):
    root, store = _slow_tree(tmp_path, 8), tmp_path / "store"
    monkeypatch.chdir(tmp_path)
    args = ["--dataset", slowkitti, "--root", str(root), "--store", str(store)]
    _render("ground", *args, "--array-size", "2", out=tmp_path / "x.sh")
    monkeypatch.setenv("SLOW_KITTI_DELAY_S", "0.5")  # 1 s a unit, 4 units a task
    first = _submit(tmp_path / "x.sh")
    array, tasks, commit = first["ground"]
    assert tasks == 2

    # cancelled while both tasks run, once a unit is committed
    wait_for(
        lambda: _units(store, "ground") and sum(j.state == "RUNNING" for j in slurm.jobs(array)) == 2,
        120,
        "a unit committed while both array tasks run",
        interval=0.05,
    )
    slurm.client("scancel", str(array), str(commit))
    jobs = slurm.wait_settled([array, commit], timeout=120)
    assert {j.state for j in jobs.values()} == {"CANCELLED"}, jobs
    for i in range(2):  # scancel's SIGTERM reached sft3d (the batch shell, by exec), which ended as on Ctrl-C
        log = (tmp_path / "slurm-logs" / f"ground-{array}_{i}.out").read_text()
        assert "terminated (SIGTERM): finished work is kept" in log, log
    before = _units(store, "ground")
    assert 1 <= len(before) < 8
    assert not list(store.glob("ground/*/manifest.json"))
    assert not [p for p in store.glob("ground/*/.tmp/*")]  # the running units were discarded
    st = _status(*args)["ground"]
    assert st["state"] == "PARTIAL" and st["done"] == len(before) and st["total"] == 8

    second = _submit(tmp_path / "x.sh")  # the same script, the same jobs
    jobs = slurm.wait_settled(_ids(second), timeout=180)
    assert {j.state for j in jobs.values()} == {"COMPLETED"}, jobs
    after = _units(store, "ground")
    assert len(after) == 8 and {u: after[u] for u in before} == before  # kept as they were: not redone
    second_pids = {json.loads(after[u])["timing"]["pid"] for u in after if u not in before}
    first_pids = {json.loads(r)["timing"]["pid"] for r in before.values()}
    assert second_pids and not second_pids & first_pids  # the rest came from the second submission
    assert _status(*args)["ground"]["state"] == "FRESH"
    monkeypatch.setenv("SLOW_KITTI_DELAY_S", "0")
    _assert_as_serial(Options(store=str(store), dataset=slowkitti, root=str(root)), "ground", tmp_path / "serial")


def test_real_slurm_time_limit_sigterm_keeps_the_finished_units(slurm, slowkitti, tmp_path, monkeypatch):
    root, store = _slow_tree(tmp_path, 16), tmp_path / "store"
    monkeypatch.chdir(tmp_path)
    args = ["--dataset", slowkitti, "--root", str(root), "--store", str(store)]
    body = _render("ground", *args, "--array-size", "1", "--time", "0:01:00", out=tmp_path / "x.sh")
    # SIGTERM 15 s before the limit (slurmctld's 30 s checks: 15–45 s after the start)
    assert "#SBATCH --signal=B:TERM@15" in body and "#SBATCH --time=0:01:00" in body
    monkeypatch.setenv("SLOW_KITTI_DELAY_S", "2")  # 4 s a unit: 64 s of work in a 1-minute job
    array, _, commit = _submit(tmp_path / "x.sh")["ground"]

    jobs = slurm.wait_settled([array, commit], timeout=150)
    task, after = jobs[f"{array}_0"], jobs[str(commit)]
    # sft3d got SLURM's SIGTERM and exited 143 itself (not killed: that would be TIMEOUT); no commit
    assert task.state == "FAILED" and task.exit_code == "143:0", task
    assert after.state == "PENDING" and after.reason == "DependencyNeverSatisfied", after
    log = (tmp_path / "slurm-logs" / f"ground-{array}_0.out").read_text()
    assert "terminated (SIGTERM): finished work is kept" in log, log
    kept = _units(store, "ground")
    assert 1 <= len(kept) < 16 and not list(store.glob("ground/*/manifest.json"))
    assert not list(store.glob("ground/*/.tmp/*"))  # the unit it was computing was discarded
    st = _status(*args)["ground"]
    assert st["state"] == "PARTIAL" and st["done"] == len(kept)
    slurm.client("scancel", str(commit))

    monkeypatch.setenv("SLOW_KITTI_DELAY_S", "0")
    jobs = slurm.wait_settled(_ids(_submit(tmp_path / "x.sh")), timeout=120)
    assert {j.state for j in jobs.values()} == {"COMPLETED"}, jobs
    done = _units(store, "ground")
    assert len(done) == 16 and {u: done[u] for u in kept} == kept  # the kept units were not redone
    assert _status(*args)["ground"]["state"] == "FRESH"
    _assert_as_serial(Options(store=str(store), dataset=slowkitti, root=str(root)), "ground", tmp_path / "serial")


# ---------------------------------------------------------------------------------------------------
# where SLURM cannot run: a stand-in sbatch

FAKE_SBATCH = """#!/bin/bash
# records one submission: its options (one per line) and the job body from stdin
n=$(find "$SBATCH_JOBS" -name '*.sh' | wc -l)
printf '%s\\n' "$@" > "$SBATCH_JOBS/$n.args"
cat > "$SBATCH_JOBS/$n.sh"
echo "$((1000 + n));testcluster"
"""


def _submit_to_stand_in(script: Path, tmp: Path) -> list[tuple[list[str], str]]:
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


@pytest.mark.skipif(why_unavailable() is None, reason="a real SLURM runs here: the test_real_slurm_* tests submit")
def test_slurm_script_run_task_by_task_equals_a_serial_run(small_tree, tmp_path, monkeypatch):
    store = tmp_path / "store"
    monkeypatch.chdir(tmp_path)
    script = tmp_path / "aggregate.sh"
    _render(
        "aggregate",
        *["--root", str(small_tree), "--store", str(store), "--array-size", "2"],
        *["--partition", "cpu", "--time", "0:30:00", "--set", "aggregate.window=2"],
        out=script,
    )
    jobs = _submit_to_stand_in(script, tmp_path)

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
