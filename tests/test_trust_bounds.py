"""Trust the store, part three (issue 42, items 5 and 6): no value hangs or blows up the program.

Every numeric parameter has bounds that reflect physics and memory, so the values of the attack on
414ea7b (``ground.num_iter`` at 10⁹ hung inside Patchwork++; batch sizes, synthetic sequences, objects
and neighbours at 10⁹ ran out of memory; ``train.lr=1e300`` ended in a RuntimeError) are refused with
one line before anything runs; an in-bound value that still cannot fit in memory is refused with one
line naming it before the allocation; and SIGTERM stops a run inside a long Patchwork++ call within
2 s (the call runs in a child process the run kills), with nothing partial marked complete."""

from __future__ import annotations

import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import TRAIN_SETS, sim_args
from kitti_tree import scan_points, write_kitti_tree

from sft3d.cli import main

TERMINATED = "terminated (SIGTERM): finished work is kept; run the same command again to resume"


def _cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _sft3d(*args, limit_as: int | None = None, **kw) -> subprocess.Popen:
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit_as, limit_as))

    return subprocess.Popen(
        [sys.executable, "-m", "sft3d.cli", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=limit if limit_as else None,
        **kw,
    )


def _completed(store: Path, stage: str) -> list[Path]:
    """What marks work of ``stage`` complete: manifests and unit records."""
    return [*store.glob(f"{stage}/*/manifest.json"), *store.glob(f"{stage}/*/**/unit.json")]


# --- 5. bounds: the attack's values, refused with one line before anything runs --------------------
ATTACK = [
    # (stage to run, --set, what is allowed); at 414ea7b: a hang, memory errors, a RuntimeError
    ("ground", "ground.num_iter=1000000000", "must be ≤ 100"),
    ("train", "train.batch_single=1000000000", "must be ≤ 256"),
    ("train", "train.batch_pair=1000000000", "must be ≤ 256"),
    ("synth", "synth.n_sequences=1000000000", "must be ≤ 10000"),
    ("synth", "synth.n_objects=1000000000", "must be ≤ 10000"),
    ("cluster", "cluster.knn=1000000000", "must be ≤ 1000"),
    ("train", "train.lr=1e300", "must be ≤ 1.0"),
    # Patchwork++ reads and writes out of bounds on other zone counts (a crash or heap corruption at
    # 414ea7b), and class ids index a 16-bit table (an IndexError)
    ("ground", "ground.num_zones=5", "must be ≤ 4"),
    ("ground", "ground.num_rings_of_interest=10", "must be ≤ 4"),
    ("ground", "ground.num_sectors_each_zone=16,32,0,32", "each value must be ≥ 1"),
    ("ground", "ground.elevation_thr=0.0", "expected at least 4 values, got 1"),
    ("ground", "ground.ground_classes=40,70000", "each value must be ≤ 65535"),
    ("aggregate", "aggregate.voxel=1e-9", "must be ≥ 0.01"),
    ("train", "train.seed=-1", "must be ≥ 0"),
]


@pytest.mark.timeout(120)  # 414ea7b's behaviour for the first value: a hang
@pytest.mark.parametrize("stage, value, allowed", ATTACK, ids=[a[1] for a in ATTACK])
def test_out_of_bound_values_are_refused_with_one_line_before_anything_runs(
    small_tree, tmp_path, stage, value, allowed
):
    store = tmp_path / "s"
    r = _cli("run", stage, "--root", small_tree, "--store", store, "--set", value)
    assert r.exit_code == 2, r.output
    assert r.output.strip().splitlines() == [f"error: --set: {value}: {allowed}"]
    assert not store.exists()


def test_a_config_file_value_out_of_bounds_names_the_file_key_and_bound(small_tree, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[ground]\nnum_iter = 1000000000\n")
    store = tmp_path / "s"
    r = _cli("run", "ground", "--root", small_tree, "--store", store, "--config", cfg)
    assert r.exit_code == 2
    assert r.output.strip().splitlines() == [f"error: {cfg}: ground.num_iter=1000000000: must be ≤ 100"]
    assert not store.exists()


def test_patchwork_ranges_must_leave_a_ring_between_them(small_tree, tmp_path):
    r = _cli("run", "ground", "--root", small_tree, "--store", tmp_path / "s", "--set", "ground.min_range=80")
    assert r.exit_code == 2
    assert r.output.strip().endswith("ground.min_range (80.0) must be < ground.max_range (80.0)")
    assert len(r.output.strip().splitlines()) == 1


def test_every_numeric_parameter_has_an_upper_and_a_lower_bound():
    """Bounds on every number a user can set: a new parameter without them fails here."""
    from sft3d.config import derived_params, stage_params

    missing = []
    for stage, cls in {**stage_params(), **derived_params()}.items():
        for name, info in cls.model_fields.items():
            annotation = info.annotation
            element = next(iter(getattr(annotation, "__args__", ())), None)
            metadata = list(info.metadata) + [m for f in getattr(element, "__metadata__", ()) for m in f.metadata]
            numeric = (
                annotation in (int, float)
                or element in (int, float)
                or getattr(element, "__origin__", None) in (int, float)
            )
            if not numeric:
                continue
            lower = any(getattr(m, k, None) is not None for m in metadata for k in ("ge", "gt"))
            upper = any(getattr(m, k, None) is not None for m in metadata for k in ("le", "lt"))
            if not (lower and upper):
                missing.append(f"{stage}.{name}")
    assert not missing, f"numeric parameters without both bounds: {missing}"


# --- 5. memory: an in-bound value that cannot fit is refused with one line naming it ---------------
@pytest.mark.slow
def test_a_neighbour_search_that_cannot_fit_is_refused_before_it_allocates(real_kitti, tmp_path):
    """knn = 1,000 (in bounds) over the 221,993 cells of the six real scans in one window is 4.4 GB;
    under a 3 GB address-space limit (``ulimit -v``, as a cluster's memory limit) the stage refuses with
    one line before the search (at 414ea7b: scipy's MemoryError, a traceback)."""
    store = tmp_path / "s"
    sets = ("--set", "aggregate.window=6", "--set", "aggregate.stride=6")
    r = _cli("run", "aggregate", "-q", "--root", real_kitti, "--store", store, *sets)
    assert r.exit_code == 0, r.output
    proc = _sft3d(
        "run", "cluster", "-q", "--root", real_kitti, "--store", store, *sets, "--set", "cluster.knn=1000",
        limit_as=3 << 30,
    )  # fmt: skip
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, err
    assert re.fullmatch(
        r"error: cluster\.knn=1000: the neighbours of window 00/w0000's 221,993 cells need ≈ 4\.4 GB of memory "
        r"and \d+\.\d GB is free: lower cluster\.knn",
        err.strip(),
    ), err
    assert not _completed(store, "cluster")


@pytest.fixture(scope="module")
def linked_sim8(sim8, tmp_path_factory) -> Path:
    """A store holding the pseudo-labels (through link) that training reads, on ``sim8``."""
    store = tmp_path_factory.mktemp("linked") / "store"
    r = _cli("run", "link", "-q", *sim_args(sim8, store, TRAIN_SETS))
    assert r.exit_code == 0, r.output
    return store


@pytest.mark.slow
def test_a_training_batch_that_cannot_fit_is_refused_before_the_first_step(sim8, linked_sim8, tmp_path):
    """256 scans a step (in bounds) hold ≈ 7 kB per voxel of each, ≈ 34 GB: under an 8 GB address-space
    limit one line names the batch before the first step (at 414ea7b the step ran ≈ 30 s until torch's
    allocator failed: a RuntimeError traceback)."""
    store = tmp_path / "store"
    shutil.copytree(linked_sim8, store)
    proc = _sft3d(
        "run", "pretrain", "-q", *sim_args(sim8, store, (*TRAIN_SETS, "train.batch_single=256")), limit_as=8 << 30
    )
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, err
    assert re.fullmatch(
        r"error: train\.batch_single=256: training steps on 256 scans of ≈ [\d,]+ voxels need ≈ [\d.]+ GB of "
        r"memory and \d+\.\d GB is free: lower train\.batch_single",
        err.strip(),
    ), err
    assert not _completed(store, "pretrain")


# --- 6. SIGTERM within 2 s, inside a long native call --------------------------------------------
@pytest.fixture(scope="module")
def dense_tree(tmp_path_factory) -> Path:
    """One sequence of one dense scan (4.95 M points, 80 MB): at ground.num_iter = 100 (in bounds) one
    Patchwork++ call takes ≈ 6 s on this machine, a C++ call that holds the GIL until it returns."""
    root = tmp_path_factory.mktemp("dense")
    write_kitti_tree(root, n_sequences=1, n_scans=1, seed=0, with_labels=False)
    pts, _ = scan_points(np.random.default_rng(0), n_azimuth=90_000)
    pts.tofile(root / "sequences" / "00" / "velodyne" / "000000.bin")
    return root


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
@pytest.mark.parametrize("jobs", [[], ["-j", "2"]], ids=["serial", "workers"])
def test_sigterm_inside_a_long_patchwork_call_stops_the_run_within_2_s(dense_tree, tmp_path, jobs):
    """As `timeout` and SLURM do, SIGTERM to every process of the job, 1 s into the scan's Patchwork++
    call: exit 143 within 2 s with one line, no process of the job left (the Patchwork++ process of a
    worker too), nothing marked complete. At 414ea7b the signal waited for the call (≈ 5 s more)."""
    store = tmp_path / "store"
    proc = _sft3d(
        "run", "ground", "-q", *jobs, "--root", dense_tree, "--store", store, "--set", "ground.num_iter=100",
        start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(store.glob("ground/*/.tmp/*")) and proc.poll() is None:
        time.sleep(0.01)
    assert proc.poll() is None, proc.communicate()
    time.sleep(1.0)  # reading the 80 MB scan takes ≈ 0.1 s: well inside the call now
    sent = time.monotonic()
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    took = time.monotonic() - sent
    assert proc.returncode == 143, err
    assert err.splitlines() == [TERMINATED]
    assert took < 2.0, f"{took:.2f} s from SIGTERM to exit"
    while _group_alive(proc.pid) and time.monotonic() < sent + 5:
        time.sleep(0.01)
    assert not _group_alive(proc.pid), "a process of the run outlived it"
    assert not _completed(store, "ground")
