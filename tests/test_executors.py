"""Every executor gives byte-identical outputs: serial, local processes, a real Dask and a real Ray cluster."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import output_files

from sft3d.app.project import Options, open_pipeline
from sft3d.pipeline import ExecutorSpec

pytestmark = pytest.mark.slow  # real worker processes, clusters or kills


@pytest.fixture(scope="module")
def serial_outputs(small_tree, tmp_path_factory):
    pipe = open_pipeline(Options(store=str(tmp_path_factory.mktemp("serial")), root=str(small_tree)))
    pipe.run("ground", ExecutorSpec("serial"))
    return output_files(pipe.artifact("ground").path)


def _run(small_tree, store, spec):
    pipe = open_pipeline(Options(store=str(store), root=str(small_tree)))
    pipe.run("ground", spec)
    art = pipe.artifact("ground")
    assert art.is_complete()
    return art


def test_local_processes(small_tree, tmp_path, serial_outputs):
    art = _run(small_tree, tmp_path, ExecutorSpec("local", jobs=2))
    assert output_files(art.path) == serial_outputs


def test_dask_local_cluster(small_tree, tmp_path, serial_outputs):
    pytest.importorskip("dask.distributed", reason="the dask executor needs the 'cluster' extra")
    art = _run(small_tree, tmp_path, ExecutorSpec("dask", jobs=2))
    assert output_files(art.path) == serial_outputs


def test_dask_at_an_address(small_tree, tmp_path, serial_outputs):
    distributed = pytest.importorskip("dask.distributed", reason="the dask executor needs the 'cluster' extra")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        art = _run(small_tree, tmp_path, ExecutorSpec("dask", jobs=2, address=cluster.scheduler_address))
    assert output_files(art.path) == serial_outputs
    hosts_pids = {art_rec["timing"]["pid"] for art_rec in (art.unit_record(u) for u in ("00", "01", "02"))}
    assert os.getpid() not in hosts_pids  # ran on the cluster's workers


def test_ray_local_cluster(small_tree, tmp_path, serial_outputs):
    pytest.importorskip("ray", reason="the ray executor needs the 'cluster' extra")
    art = _run(small_tree, tmp_path, ExecutorSpec("ray", jobs=2))
    assert output_files(art.path) == serial_outputs


@pytest.mark.parametrize("kind", ["local", "dask", "ray"])
def test_input_errors_keep_their_type_across_workers(fresh_tree, tmp_path, kind):
    from sft3d.errors import InputError

    if kind != "local":
        pytest.importorskip("dask.distributed" if kind == "dask" else "ray", reason="needs the 'cluster' extra")

    bad = fresh_tree / "sequences" / "01" / "velodyne" / "000001.bin"
    import numpy as np

    a = np.fromfile(bad, dtype=np.float32).reshape(-1, 4)
    a[0, 0] = np.inf
    a.tofile(bad)
    pipe = open_pipeline(Options(store=str(tmp_path), root=str(fresh_tree)))
    with pytest.raises(InputError, match="non-finite") as info:
        pipe.run("ground", ExecutorSpec(kind, jobs=2))
    assert str(info.value).startswith(str(bad)) and "\n" not in str(info.value)


RECYCLE_SCRIPT = """
import tempfile, warnings
from toy_stages import DoubleParams, SourceParams, toy_dataset, toy_stages
from sft3d.pipeline import ExecutorSpec, Pipeline, Store
warnings.simplefilter("always")
params = {"source": SourceParams(delay_s=1.1, keep_mb=350), "double": DoubleParams()}
pipe = Pipeline(Store(tempfile.mkdtemp()), toy_stages(), params, toy_dataset(6))
pipe.run("source", ExecutorSpec("local", jobs=2))
art = pipe.artifact("source")
print(len({art.unit_record(u)["timing"]["pid"] for u in pipe.units("source")}))
"""

RELEASE_SCRIPT = """
import psutil
from toy_stages import fragment_heap
from sft3d.pipeline.executors import release_memory
rss = lambda: psutil.Process().memory_info().rss / 2**20
before = rss()
fragment_heap(400)
held = rss()
release_memory()
print(round(held - before), round(rss() - before))
"""


def _python(script: str) -> subprocess.CompletedProcess:
    tests = Path(__file__).parent
    # a clean environment: with what earlier tests of this file leave in os.environ the heap did not
    # fragment (measured: 3 MB held instead of 400); which variable does it is not pinned down
    env = {"PATH": os.environ.get("PATH", ""), "PYTHONPATH": str(tests)}
    return subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=tests, timeout=120, env=env
    )


def test_local_workers_are_not_recycled_when_their_memory_grows():
    # The third unit leaves 350 MB in use for good, as the libraries and compiled code of a later
    # stage do: loky took that for a leak (RSS > 300 MB over its reading after the worker's first
    # unit), stopped the worker with "A worker stopped while some jobs were given to the executor"
    # and started another. The workers now allow that growth.
    r = _python(RECYCLE_SCRIPT)
    assert r.returncode == 0, r.stderr
    assert "A worker stopped" not in r.stderr, r.stderr
    assert r.stdout.split() == ["2"]  # the same two workers ran every unit


def test_workers_hand_back_freed_heap():
    # 400 MB freed in holes of the heap stay in the RSS until malloc_trim hands them back
    pytest.importorskip("psutil")
    r = _python(RELEASE_SCRIPT)
    assert r.returncode == 0, r.stderr
    held, after = (int(x) for x in r.stdout.split())
    assert held > 350 and after < 50, (held, after)


def test_a_stopped_runs_loky_resource_tracker_prints_nothing(tmp_path):
    """A worker stopped mid-unit (Ctrl-C, SIGTERM) leaves semaphores for loky's resource tracker to
    unlink; the tracker it starts does so without warnings after the run's one-line message. Here a
    semaphore registered and never unregistered stands for that worker's."""
    script = tmp_path / "stopped.py"
    script.write_text(
        "from sft3d.pipeline import ExecutorSpec\n"
        "from sft3d.pipeline.executors import executor\n"
        "from joblib.externals.loky.backend import resource_tracker\n"
        "with executor(ExecutorSpec('local', jobs=2)) as run:\n"
        "    assert sorted(run(abs, [-1, -2])) == [1, 2]\n"
        "resource_tracker.register('/sft3d-test-left-behind', 'semlock')\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    # the same left-behind semaphore from a process that did not ask: the tracker's warnings
    plain = tmp_path / "plain.py"
    plain.write_text(
        "from joblib.externals.loky.backend import resource_tracker\n"
        "resource_tracker.register('/sft3d-test-left-behind', 'semlock')\n"
    )
    out = subprocess.run([sys.executable, str(plain)], capture_output=True, text=True, timeout=120)
    assert "leaked semlock" in out.stderr
