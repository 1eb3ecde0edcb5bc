"""Crash and concurrency with real processes: SIGKILL mid-stage then rerun, and two runs on one store."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import only_artifact, output_files
from kitti_tree import write_kitti_tree

pytestmark = pytest.mark.slow  # real worker processes, clusters or kills


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("killtree")
    write_kitti_tree(root, n_sequences=8, n_scans=6, seed=5)
    return root


@pytest.fixture(scope="module")
def clean_outputs(tree, tmp_path_factory):
    store = tmp_path_factory.mktemp("clean")
    subprocess.run(_cmd(tree, store), check=True, capture_output=True, timeout=300)
    return output_files(only_artifact(store, "ground"))


def _cmd(tree, store, *extra):
    return [sys.executable, "-m", "sft3d.cli", "run", "ground", "--root", str(tree), "--store", str(store), *extra]


def _done_units(store):
    return len(list(store.glob("ground/*/[0-9][0-9]/unit.json")))


@pytest.mark.parametrize("kill_after_units", [0, 1, 4])
def test_sigkill_mid_stage_then_rerun_gives_identical_outputs(tree, clean_outputs, tmp_path, kill_after_units):
    store = tmp_path / "store"
    proc = subprocess.Popen(
        _cmd(tree, store, "-q"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.time() + 120
    if kill_after_units == 0:
        # as soon as the artifact directory exists: inside the first unit
        while time.time() < deadline and not list(store.glob("ground/*/.tmp/*")):
            time.sleep(0.002)
    else:
        while time.time() < deadline and _done_units(store) < kill_after_units:
            time.sleep(0.002)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not list(store.glob("ground/*/manifest.json")), "a killed run must not be complete"
    done_before = _done_units(store)
    assert done_before < 8

    r = subprocess.run(_cmd(tree, store), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"{8 - done_before} of 8 units to run" in r.stderr
    assert output_files(only_artifact(store, "ground")) == clean_outputs


def test_two_concurrent_runs_share_the_store_without_corrupting_it(tree, clean_outputs, tmp_path):
    store = tmp_path / "store"
    procs = [
        subprocess.Popen(_cmd(tree, store), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    art = only_artifact(store, "ground")
    assert (art / "manifest.json").exists()
    assert output_files(art) == clean_outputs
    assert not list((art / ".tmp").iterdir())


TOY_RUN = """
import signal, sys
# as a run started from a terminal: a shell starts background jobs with SIGINT ignored, and a pytest
# run in the background (CI) would pass that on, so Ctrl-C would never reach the run
signal.signal(signal.SIGINT, signal.default_int_handler)
from toy_stages import SourceParams, DoubleParams, toy_dataset, toy_stages
from sft3d.pipeline import ExecutorSpec, Pipeline, Store
source = SourceParams(delay_s=float(sys.argv[2]), delay_in_callback="callback" in sys.argv[3:], scale=2.0)
pipe = Pipeline(Store(sys.argv[1]), toy_stages(), {"source": source, "double": DoubleParams()}, toy_dataset(4))
try:
    pipe.run("source", ExecutorSpec(kind="local", jobs=2))
except KeyboardInterrupt:
    print("interrupted", file=sys.stderr)
    sys.exit(130)
"""


def _start_toy_run(tmp_path, *args, stderr=subprocess.DEVNULL):
    """The toy pipeline with 2 local workers in a subprocess of its own session; returns when both
    workers are inside a unit."""
    script = tmp_path / "toy_run.py"
    script.write_text(TOY_RUN)
    store = tmp_path / "store"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), *sys.path]))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(store), *args],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=stderr,
        text=True,
        start_new_session=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and len(list(store.glob("source/*/.tmp/*"))) < 2:
        time.sleep(0.01)
    assert len(list(store.glob("source/*/.tmp/*"))) == 2
    return proc, store


def _group_members(pgid: int) -> list[int]:
    """Live processes of a process group (zombies are dead: they hold no lock and write nothing)."""
    out = []
    for stat in os.listdir("/proc"):
        if not stat.isdigit():
            continue
        try:
            fields = open(f"/proc/{stat}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(stat))
    return out


def test_kill_9_of_the_main_process_leaves_no_worker_that_commits_later(tmp_path):
    """Workers die with their parent: no unit appears after the kill, no child outlives it for long."""
    proc, store = _start_toy_run(tmp_path, "3.0")  # both workers inside a 3 s unit
    os.kill(proc.pid, signal.SIGKILL)  # the main process only, as the OOM killer would
    proc.wait()
    committed = sorted(store.glob("source/*/i*/unit.json"))
    deadline = time.time() + 10
    while time.time() < deadline and _group_members(proc.pid):
        time.sleep(0.05)
    survivors = _group_members(proc.pid)
    for pid in survivors:
        os.kill(pid, signal.SIGKILL)
    assert not survivors, "worker processes outlived the killed run"
    assert sorted(store.glob("source/*/i*/unit.json")) == committed, "a unit was committed after the kill"


def test_ctrl_c_with_two_workers_prints_one_line(tmp_path):
    """Ctrl-C reaches the whole process group; the workers (here inside a C callback, as numba's
    compiler is) must not print their own tracebacks beside the run's one line."""
    proc, _ = _start_toy_run(tmp_path, "2.0", "callback", stderr=subprocess.PIPE)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert err.splitlines() == ["interrupted"], err


def test_gc_during_a_run_of_another_configuration_leaves_the_run_intact(tmp_path):
    """gc with another configuration removes what that configuration does not use, except what a
    live run uses; it lists and removes directories that are no artifact; the run then completes."""
    from toy_stages import SourceParams, toy_dataset, toy_stages

    from sft3d.pipeline import Pipeline, Store

    proc, store = _start_toy_run(tmp_path, "1.5", stderr=subprocess.PIPE)  # source, scale 2, 4 units
    other = Pipeline(Store(store), toy_stages(), {"source": SourceParams(), "double": None}, toy_dataset(4))
    stray = store / "source" / "0123456789ab"  # e.g. left by a run whose artifact gc removed under it
    (stray / ".tmp").mkdir(parents=True)

    listed = other.gc(dry_run=True)
    assert [(p, why.split(" (")[0]) for p, _, why, _ in listed] == [(stray, "not an artifact")]
    removed = other.gc(dry_run=False)
    assert [(p, gone) for p, _, _, gone in removed] == [(stray, True)] and not stray.exists()

    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    (running,) = [d for d in (store / "source").iterdir() if d.is_dir()]
    assert (running / "manifest.json").exists() and len(list(running.glob("i*/unit.json"))) == 4
    # once the run is over, the same gc removes that configuration's artifact
    assert [p for p, *_ in other.gc(dry_run=False)] == [running]


def test_sigterm_to_a_run_with_workers_keeps_finished_units_and_exits_143(tree, clean_outputs, tmp_path):
    """`timeout` and SLURM send SIGTERM to every process of the job: one line, exit 143, the finished
    units kept and nothing partial complete; the same command then finishes to identical outputs."""
    store = tmp_path / "store"
    proc = subprocess.Popen(
        _cmd(tree, store, "-q", "-j", "2"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and _done_units(store) < 1:
        time.sleep(0.002)
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.splitlines() == ["terminated (SIGTERM): finished work is kept; run the same command again to resume"]
    assert not list(store.glob("ground/*/manifest.json")) and _done_units(store) >= 1
    subprocess.run(_cmd(tree, store, "-q"), check=True, capture_output=True, timeout=300)
    assert output_files(only_artifact(store, "ground")) == clean_outputs
