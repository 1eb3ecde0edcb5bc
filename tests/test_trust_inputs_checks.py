"""Trusting the inputs, attacked as someone who hands a user a dataset, a record or a folder would:
a calib Tr that is not rigid, times that are not finite or run backwards (SemanticKITTI, nuScenes,
PandaSet), a ``--reuse-runs`` record with an empty or foreign value, a read-only ``export --out``, a
cell grid too fine for the scan. Each ends in one line naming the file (and row, column or key) and
a non-zero exit, through the real command line on real files."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from kitti_tree import TR

from sft3d.cli import main
from sft3d.eval.rules import METRIC_KEYS

RIGID = "Tr is not a rigid transform (its rotation part must be orthonormal with determinant +1)"


def _cli(*args: str | Path):
    return CliRunner().invoke(main, [str(a) for a in args])


def _one_line(r, code: int = 2) -> str:
    assert r.exit_code == code, r.output
    assert isinstance(r.exception, SystemExit), r.exception  # an error handled as one line, not a traceback
    (line,) = r.output.strip().splitlines()
    return line


@pytest.fixture
def tree(small_tree, tmp_path) -> Path:
    """A copy of the small SemanticKITTI tree, private to one test (it damages files)."""
    return Path(shutil.copytree(small_tree, tmp_path / "data"))


def _ground(root: Path, store: Path, *extra: str):
    return _cli("run", "ground", "-q", "--root", root, "--store", store, *extra)


# --- calib.txt: Tr must be rigid -----------------------------------------------------------------


def _tr_line(T: np.ndarray) -> str:
    return "Tr: " + " ".join(f"{v:.9e}" for v in T[:3].reshape(-1)) + "\n"


def _scaled(k: float) -> np.ndarray:
    T = TR.copy()
    T[:3, :3] *= k
    return T


@pytest.mark.parametrize(
    "case, T",
    [
        ("scaled ×2", _scaled(2.0)),  # was accepted: every pose silently stretched
        ("all zeros", np.zeros((4, 4))),  # was a LinAlgError traceback
        ("mirrored", TR @ np.diag([1.0, 1.0, -1.0, 1.0])),  # orthonormal, determinant −1
        ("sheared", TR @ np.array([[1, 0.01, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])),
    ],
)
def test_a_calib_tr_that_is_not_rigid_is_refused(tree, tmp_path, case, T):
    calib = tree / "sequences" / "01" / "calib.txt"
    lines = calib.read_text().splitlines(keepends=True)
    calib.write_text(lines[0] + _tr_line(T))
    store = tmp_path / "s"
    assert _one_line(_ground(tree, store)) == f"error: {calib}: line 2: {RIGID}"
    assert not list(store.rglob("manifest.json"))
    # within the tolerance (KITTI prints Tr rounded, orthonormal to ~1e-6): a rotation off by 1e-4 reads
    calib.write_text(lines[0] + _tr_line(_scaled(1.0001)))
    r = _cli("status", "--root", tree, "--store", store)
    assert r.exit_code == 0, r.output


# --- times.txt: finite, never decreasing ---------------------------------------------------------


@pytest.mark.parametrize(
    "values, problem",
    [
        ("0 0.1 0.2 nan", "line 4: the time is not finite (nan)"),  # a NaN last: every speed was NaN
        ("0 inf 0.2 0.3", "line 2: the time is not finite (inf)"),
        ("0 0.1 -1e999 0.3", "line 3: the time is not finite (-1e999)"),
        ("0 0.2 0.1 0.3", "line 3: time 0.1 s is before the previous scan's 0.2 s (times must not decrease)"),
        ("0 0.1 zero 0.3", "line 3: not numeric"),
    ],
)
def test_times_that_are_not_finite_or_run_backwards_are_refused(tree, tmp_path, values, problem):
    times = tree / "sequences" / "02" / "times.txt"
    times.write_text("".join(f"{v}\n" for v in values.split()))
    store = tmp_path / "s"
    assert _one_line(_ground(tree, store)) == f"error: {times}: {problem}"
    assert not list(store.rglob("manifest.json"))
    times.write_text("0\n0.1\n0.1\n0.2\n")  # equal times are not running backwards
    r = _cli("status", "--root", tree, "--store", store)
    assert r.exit_code == 0, r.output


# --- nuScenes and PandaSet timestamps ------------------------------------------------------------


@pytest.fixture(scope="module")
def nu_root(tmp_path_factory) -> Path:
    from sft3d.sim.nuscenes_writer import simulate_nuscenes

    root = tmp_path_factory.mktemp("nuscenes")
    simulate_nuscenes(root, 1, 6, seed=5)
    return root


def _lidar_chain(records: list[dict]) -> list[dict]:
    """The LIDAR_TOP sample_data records of the one scene, in their ``next`` order."""
    lidar = {r["token"]: r for r in records if "LIDAR_TOP" in r["filename"]}
    first = next(r for r in lidar.values() if not r.get("prev"))
    chain = [first]
    while chain[-1]["next"]:
        chain.append(lidar[chain[-1]["next"]])
    return chain


def test_nuscenes_timestamps_running_backwards_or_infinite_are_refused(nu_root, tmp_path):
    root = Path(shutil.copytree(nu_root, tmp_path / "nu"))
    table = root / "v1.0-mini" / "sample_data.json"
    records = json.loads(table.read_text())
    chain = _lidar_chain(records)
    prev, late = chain[2], chain[3]
    late["timestamp"] = prev["timestamp"] - 1
    table.write_text(json.dumps(records))
    args = ("run", "ground", "-q", "--dataset", "nuscenes", "--root", root, "--store", tmp_path / "s")
    assert _one_line(_cli(*args)) == (
        f"error: {table}: record {late['token']!r}: timestamp {late['timestamp']} is before that of the sweep "
        f"it follows ({prev['token']!r}, {prev['timestamp']}): times must not decrease"
    )
    late["timestamp"] = float("inf")  # json writes Infinity, which Python's json reads back: int() overflowed
    table.write_text(json.dumps(records))
    assert _one_line(_cli(*args)) == f"error: {table}: record {late['token']!r}: no valid 'timestamp'"


@pytest.fixture(scope="module")
def ps_root(tmp_path_factory) -> Path:
    pytest.importorskip("pandas")
    from sft3d.sim.pandaset_writer import simulate_pandaset

    root = tmp_path_factory.mktemp("pandaset")
    simulate_pandaset(root, 1, 4, seed=6)
    return root


@pytest.mark.parametrize(
    "change, problem",
    [
        (lambda t: t[:3] + [float("nan")], "entry 3: the time is not finite (NaN)"),
        (lambda t: [t[0], float("inf"), *t[2:]], "entry 1: the time is not finite (Infinity)"),
        (lambda t: [t[0], "0.1", *t[2:]], 'entry 1: "0.1" is not a time in seconds'),
        (lambda t: [t[0], None, *t[2:]], "entry 1: null is not a time in seconds"),  # was a TypeError
        (
            lambda t: [t[0], t[2], t[1], t[3]],
            "entry 2: time {1:.6f} s is before the previous frame's {2:.6f} s (times must not decrease)",
        ),
    ],
)
def test_pandaset_timestamps_not_finite_or_backwards_are_refused(ps_root, tmp_path, change, problem):
    root = Path(shutil.copytree(ps_root, tmp_path / "ps"))
    path = root / "000" / "lidar" / "timestamps.json"
    times = json.loads(path.read_text())
    path.write_text(json.dumps(change(times)))
    r = _cli("run", "ground", "-q", "--dataset", "pandaset", "--root", root, "--store", tmp_path / "s")
    assert _one_line(r) == f"error: {path}: {problem.format(*times)}"


# --- --from-runs: a record's rows are checked before a table is made of them -------------------------

TOML = """
[experiment]
title = "One variant"
about = "A table remade from its record."

[[variant]]
name = "plain"
"""
IDENTITY = {"root": "test", "preset": "sim", "sequences": {"00": 4}, "digest": "0f" * 8}


@pytest.fixture(scope="module")
def exp_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("exp")
    (root / "one.toml").write_text(TOML)
    return root


def _record_row(**change) -> dict:
    row = {
        "experiment": "one",
        "variant": "plain",
        "label": "plain",
        "kind": "trained",
        "seed": 0,
        "test_set": "sim",
        "test_root": "test",
        "ids": "link",
        **dict.fromkeys(METRIC_KEYS, 0.5),
        "n_gt": 3,
        "steps": 2,
        "train_fp": "0123456789ab",
        "pred_stage": "infer",
        "pred_fp": "ba9876543210",
        "infer_params": "00ff00ff00ff",
        "eval_command": "sft3d eval --pred-stage infer",
        "seconds": 1.5,
        "note": "",
    }
    return {**row, **change}


def _write_record(path: Path, rows: list[dict], data: object = None) -> Path:
    """A runs record as ``sft3d experiment`` writes one: the rows, with the data in its metadata."""
    table = pa.Table.from_pylist(rows)
    meta = {"commit": "abc", "date": "2025-01-01", "data": json.dumps(data or {"sim": IDENTITY})}
    pq.write_table(table.replace_schema_metadata(meta), path)
    return path


def _experiment(data: Path, record: Path, tmp_path: Path):
    return _cli("experiment", data / "one.toml", "--from-runs", record, "--out", tmp_path / "out")


@pytest.mark.parametrize(
    "column, value, problem",
    [
        ("steps", None, "column 'steps' is empty (expected a whole number of training steps)"),  # a TypeError
        ("steps", "2", "column 'steps' holds '2' (expected a whole number of training steps)"),
        ("seed", None, "column 'seed' is empty (expected a seed: a whole number ≥ 0, or -1 for a baseline)"),
        ("test_root", None, "column 'test_root' is empty (expected text)"),
        ("ids", 3, "column 'ids' holds 3 (expected text)"),
        ("train_fp", 7, "column 'train_fp' holds 7 (expected text or empty)"),
        ("s_assoc", "high", "column 's_assoc' holds 'high' (expected a finite number or empty)"),
        ("iou_star", float("inf"), "column 'iou_star' holds inf (expected a finite number or empty)"),
        ("seconds", "1 s", "column 'seconds' holds '1 s' (expected a finite number or empty)"),
        ("note", 5, "column 'note' holds 5 (expected text or empty)"),
    ],
)
def test_a_record_row_with_an_empty_or_foreign_value_is_refused(exp_data, tmp_path, column, value, problem):
    # a Parquet column holds one type: the baseline row before holds the value too, and every row of the
    # record is checked (each becomes part of the table): row 1 is refused
    base = {**_record_row(kind="baseline", seed=-1, train_fp="", steps=0, ids=""), column: value}
    record = _write_record(tmp_path / "rec.runs.parquet", [base, _record_row(**{column: value})])
    assert _one_line(_experiment(exp_data, record, tmp_path)) == f"error: {record}: row 1: {problem}"
    record = _write_record(tmp_path / "rec.runs.parquet", [_record_row(**{column: value})])
    assert _one_line(_experiment(exp_data, record, tmp_path)) == f"error: {record}: row 1: {problem}"


def test_a_good_record_makes_its_table(exp_data, tmp_path):
    base = _record_row(kind="baseline", seed=-1, train_fp="", steps=0, ids="", infer_params="")
    record = _write_record(tmp_path / "rec.runs.parquet", [base, _record_row()])
    r = _experiment(exp_data, record, tmp_path)
    assert r.exit_code == 0, r.output
    md = (tmp_path / "out" / "dev" / "one" / "one.md").read_text()
    assert "- commit abc, 2025-01-01" in md and "| plain | 1 | 50.0 |" in md


@pytest.mark.parametrize("data", [["train"], {"sim": "data/sim"}, {"sim": {"root": "test"}}])
def test_a_record_whose_metadata_is_not_data_identities_is_refused(exp_data, tmp_path, data):
    record = _write_record(tmp_path / "rec.runs.parquet", [_record_row()], data)
    problem = "its metadata 'data' is not an object of data identities ({name: {root, …}})"
    assert _one_line(_experiment(exp_data, record, tmp_path)) == f"error: {record}: {problem}"


# --- export --out on a read-only folder: --out is to blame, not the store --------------------------


@pytest.fixture(scope="module")
def ground_store(small_tree, tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("ground") / "s"
    r = _ground(small_tree, store)
    assert r.exit_code == 0, r.output
    return store


@pytest.fixture
def readonly_dir(tmp_path):
    """A folder that cannot be written: a read-only tmpfs mount when this runs as root (root ignores
    file modes), else file modes. Yields the folder and the cause its writes fail with."""
    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() == 0:
        if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", str(d)]).returncode != 0:
            pytest.skip("running as root without the right to mount a tmpfs: cannot make a read-only folder")
        yield d, "Read-only file system (--out is on a read-only file system: pass --out DIR on a writable one)"
        subprocess.run(["umount", str(d)], check=True)
    else:
        d.chmod(0o555)
        yield d, "Permission denied (no permission: pass --out DIR where you may write)"
        d.chmod(0o755)


def test_a_read_only_export_folder_is_named_as_out_not_the_store(small_tree, ground_store, readonly_dir):
    ro, cause = readonly_dir
    out = ro / "x"
    r = _cli("export", "ground", "--root", small_tree, "--store", ground_store, "--out", out)
    assert _one_line(r, 4) == f"error: {out}: {cause}"
    assert "--store" not in r.output
    # a writable --out next to it works
    r = _cli("export", "ground", "--root", small_tree, "--store", ground_store, "--out", ro.parent / "fine")
    assert r.exit_code == 0, r.output


# --- aggregate: a cell grid too fine for the scan blames the voxel, not the pose ------------------


def _add_point(bin_path: Path, xyz: tuple[float, float, float]) -> None:
    pts = np.fromfile(bin_path, dtype=np.float32).reshape(-1, 4)
    np.concatenate([pts, np.array([[*xyz, 0.5]], np.float32)]).tofile(bin_path)
    labels = bin_path.parents[1] / "labels" / f"{bin_path.stem}.label"
    np.concatenate([np.fromfile(labels, dtype=np.uint32), np.array([40], np.uint32)]).tofile(labels)


def test_a_voxel_too_small_for_the_scan_names_the_voxel(tree, tmp_path):
    """At 1 cm the packed keys hold z within ±41 m: a point 60 m above the sensor does not fit, in any
    pose; the old line said "is the pose in metres?"."""
    scan = tree / "sequences" / "00" / "velodyne" / "000001.bin"
    _add_point(scan, (10.0, 0.0, 60.0))
    opts = ("-q", "--root", tree, "--store", tmp_path / "s", "--sequences", "00", "--set", "aggregate.voxel=0.01")
    r = _cli("run", "aggregate", *opts)
    assert _one_line(r) == (
        f"error: aggregate.voxel=0.01: the cell grid reaches only ±41 m in z, and {scan} has points 60.0 m from "
        "the sensor: a larger aggregate.voxel (this scan alone needs about 0.015 m or more)"
    )
    r = _cli("run", "aggregate", *opts[:-1], "aggregate.voxel=0.05")  # ±205 m: fits
    assert r.exit_code == 0, r.output


def test_a_pose_that_carries_points_off_the_grid_names_the_pose_with_the_reach(tree, tmp_path):
    """A pose 100 km away (millimetres taken for metres): the scan fits at the sensor, not in the
    sequence frame; the line says how far the grid reaches."""
    poses = tree / "sequences" / "00" / "poses.txt"
    cam = np.loadtxt(poses).reshape(-1, 3, 4)
    velo = np.eye(4)
    velo[0, 3] = 1e5
    cam[3] = (TR @ velo @ np.linalg.inv(TR))[:3]
    np.savetxt(poses, cam.reshape(-1, 12), fmt="%.9e")
    r = _cli("run", "aggregate", "-q", "--root", tree, "--store", tmp_path / "s", "--sequences", "00")
    line = _one_line(r)
    scan = tree / "sequences" / "00" / "velodyne" / "000003.bin"
    assert line.startswith(f"error: {scan}: x coordinates out of the packable range of the cell grid (±52428.8 m; ")
    assert line.endswith(" m) (is the pose in metres?)")


def test_the_grid_error_says_which_axis_how_far_it_reaches_and_the_farthest_value():
    """What aggregate decides the blame from: a window of more time bins than the keys hold (256) is
    the parameters' fault whatever the points; a value is checked before it is cast (no overflow)."""
    from sft3d.ops.voxel import GridRangeError, grid_reach, pack_keys

    assert grid_reach(0.05, 5) == (52428.8, 52428.8, 204.8, 1275.0)
    xyz = np.array([[1.0, 2.0, 3.0], [4.0, -5.0, 6.0]])
    with pytest.raises(GridRangeError) as e:
        pack_keys(xyz, np.array([0, 300]), 0.05, 1)
    assert (e.value.axis, e.value.reach, e.value.worst) == ("time", 255.0, 300.0)
    with pytest.raises(GridRangeError) as e:
        pack_keys(xyz, np.zeros(2), 1e-300, 1)  # 5 / 1e-300 would overflow int64
    assert (e.value.axis, e.value.worst) == ("x", 4.0)
    assert str(e.value).startswith("x coordinates out of the packable range of the cell grid (±1.04858e-294 m; ")


# --- a full disk during a stage names where ------------------------------------------------------


def test_a_full_disk_during_a_stage_names_the_store_path(small_tree, tmp_path):
    if os.geteuid() != 0:
        pytest.skip("a full disk needs a small tmpfs, mounted as root")
    full = tmp_path / "full"
    full.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=40k", "tmpfs", str(full)]).returncode != 0:
        pytest.skip("running as root without the right to mount a tmpfs")
    try:
        store = full / "s"
        line = _one_line(_ground(small_tree, store, "--sequences", "00"), 4)
    finally:
        subprocess.run(["umount", str(full)], check=True)
    assert "No space left on device (the disk is full" in line
    assert line.startswith(f"error: {store}/ground/"), line
