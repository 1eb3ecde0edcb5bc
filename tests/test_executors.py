"""Every executor gives byte-identical outputs: serial, local processes, a real Dask and a real Ray cluster."""

from __future__ import annotations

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
    import os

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
