"""The pseudo-label stages end to end: quality on real scans, identity with the reference clustering,
ids across window boundaries, resume after SIGKILL, executors, exports."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import only_artifact, output_files
from sklearn.metrics import adjusted_rand_score

from sft3d.app.project import Options, open_pipeline
from sft3d.io.ragged import RaggedGroup
from sft3d.pipeline import ExecutorSpec

SMALL_WINDOWS = ("aggregate.window=3", "aggregate.stride=3")


def _pipe(root, store, *sets):
    return open_pipeline(Options(store=str(store), root=str(root), sets=tuple(sets)))


@pytest.fixture(scope="module")
def sim6_linked(sim6_pipeline):
    """The shared finished pipeline (its windows are SMALL_WINDOWS)."""
    return sim6_pipeline


def test_real_scans_reach_the_reference_quality(real_kitti, tmp_path):
    from sft3d.app.evaluation import run_eval

    pipe = _pipe(real_kitti, tmp_path)
    pipe.run("link")
    s = run_eval(pipe, "link", None).summary()
    # the reference (hdbscan, approximate tree) scores 0.70 on these six scans
    assert s["s_assoc_temp"] >= 0.69
    assert s["n_gt"] == 14


def test_default_clustering_equals_the_hdbscan_library_on_the_same_cells(sim6_linked):
    import hdbscan

    from sft3d.ops.clustering import cluster_cells

    cells = RaggedGroup(sim6_linked.artifact("aggregate").unit_dir("00/w0000") / "cells.zarr")
    X = cells["xyzt"]
    X = X[np.hypot(X[:, 0], X[:, 1]) < 25]  # a crop keeps the library's exact run short
    ours = cluster_cells(X, "sft3d", 300)
    ref = (
        hdbscan.HDBSCAN(
            min_cluster_size=300, min_samples=1, leaf_size=100, gen_min_span_tree=False, approx_min_span_tree=False
        )
        .fit(X)
        .labels_
    )
    assert ours.max() > 5
    assert adjusted_rand_score(ref, ours) >= 0.99


def test_windows_and_tracks_are_recorded(sim6_linked):
    agg = sim6_linked.artifact("aggregate").manifest()
    assert agg["summary"]["n_windows"] == 2 and agg["summary"]["n_scans"] == 6
    link = sim6_linked.artifact("link").manifest()["summary"]
    assert link["n_windows"] == 2 and 0 < link["n_links"] <= link["n_local_segments"]
    assert link["n_tracks"] == link["n_local_segments"] - link["n_links"]


def test_objects_crossing_the_window_boundary_keep_their_id(sim6_linked, sim6):
    from sft3d.data.semantickitti import SemanticKitti

    seq = SemanticKitti(sim6).sequence("00")
    g = RaggedGroup(sim6_linked.artifact("link").unit_dir("00") / "labels.zarr")
    kept, total = 0, 0
    lab2 = seq.labels("000002")
    gt2, gt3 = lab2 >> 16, seq.labels("000003") >> 16
    tr2, tr3 = g.scan("track", 2), g.scan("track", 3)
    for inst in np.intersect1d(np.unique(gt2[gt2 > 0]), np.unique(gt3[gt3 > 0])):
        a, b = tr2[gt2 == inst], tr3[gt3 == inst]
        parked = set(np.unique(lab2[gt2 == inst] & 0xFFFF)) == {10}
        if not parked or len(a) < 300 or len(b) < 300 or (a <= 0).mean() > 0.5:
            continue
        total += 1
        kept += np.bincount(a[a > 0]).argmax() == np.bincount(b[b > 0]).argmax()
    # parked cars seen well on both sides of the boundary keep their id (moving ones are harder: the
    # BEV-hull rule only links them when their views overlap enough, see test_pseudolabel_ops)
    assert total >= 4 and kept == total
    # linking matters: without it, the two windows' ids of these objects always differ
    cl = list(sim6_linked.stages["cluster"].scan_values(sim6_linked.artifact("cluster"), ["00/w0000", "00/w0001"]))
    ids_w0 = set(np.unique(cl[2][2])) - {0, -1}
    ids_w1 = set(np.unique(cl[3][2])) - {0, -1}
    assert not ids_w0 & ids_w1


def test_link_export_writes_sequence_long_ids(sim6_linked, tmp_path):
    from sft3d.io.export import export_scans, read_seg

    pipe = sim6_linked
    n = export_scans(pipe.stages["link"].scan_values(pipe.artifact("link"), ["00"]), tmp_path, "seg")
    assert n == 6
    g = RaggedGroup(pipe.artifact("link").unit_dir("00") / "labels.zarr")
    for i in range(6):
        np.testing.assert_array_equal(read_seg(tmp_path / "00" / f"{i:06d}.seg"), g.scan("track", i))


@pytest.mark.slow
def test_local_processes_give_the_same_clusters(sim6, sim6_linked, tmp_path):
    pipe = _pipe(sim6, tmp_path, *SMALL_WINDOWS)
    pipe.run("cluster", ExecutorSpec("local", jobs=2))
    assert output_files(pipe.artifact("cluster").path) == output_files(sim6_linked.artifact("cluster").path)


@pytest.mark.slow
def test_sigkill_during_clustering_then_rerun_gives_identical_outputs(sim6, sim6_linked, tmp_path):
    store = tmp_path / "store"
    cmd = [
        sys.executable,
        "-m",
        "sft3d.cli",
        "run",
        "cluster",
        "--root",
        str(sim6),
        "--store",
        str(store),
        "-q",
        *[a for s in SMALL_WINDOWS for a in ("--set", s)],
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 240
    while time.time() < deadline and not list(store.glob("cluster/*/00/w0000/unit.json")):
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not list(store.glob("cluster/*/manifest.json"))
    r = subprocess.run(
        cmd[: -1 - 2 * len(SMALL_WINDOWS)] + [a for s in SMALL_WINDOWS for a in ("--set", s)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert output_files(only_artifact(store, "cluster")) == output_files(sim6_linked.artifact("cluster").path)


def test_missing_poses_for_a_window_is_a_clear_error(fresh_tree, tmp_path):
    from conftest import run_sft3d

    poses = fresh_tree / "sequences" / "01" / "poses.txt"
    poses.write_text("".join(poses.read_text().splitlines(keepends=True)[:1]))
    r = run_sft3d("run", "link", "--root", str(fresh_tree), "--store", str(tmp_path / "s"), "-q")
    assert r.returncode == 2 and str(poses) in r.stderr and "1 pose rows for 3 scans" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_window_without_non_ground_cells_gives_no_segments(tmp_path):
    """Flat ground only: every point is ground or noise, and nothing breaks."""
    from kitti_tree import write_kitti_tree

    root = write_kitti_tree(tmp_path / "d", n_sequences=1, n_scans=2, seed=9)
    for lab in (root / "sequences/00/velodyne").glob("*.bin"):
        pts = np.fromfile(lab, dtype=np.float32).reshape(-1, 4)
        pts[pts[:, 2] < -1.5].tofile(lab)  # the ground alone
    for lab in (root / "sequences/00/labels").glob("*.label"):
        lab.unlink()
    (root / "sequences/00/labels").rmdir()
    pipe = _pipe(root, tmp_path / "s")
    pipe.run("link")
    stats = pipe.artifact("cluster").manifest()["summary"]
    assert stats["n_segments"] == 0


def test_pseudolabels_command_runs_exports_and_summarises(sim6, tmp_path):
    from click.testing import CliRunner

    from sft3d.cli import main

    out = tmp_path / "exp"
    args = [
        "pseudolabels",
        "--dataset",
        "sim",
        "--root",
        str(sim6),
        "--store",
        str(tmp_path / "s"),
        "--out",
        str(out),
        "--json",
        *[a for s in SMALL_WINDOWS for a in ("--set", s)],
    ]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert (summary["scans"], summary["windows"]) == (6, 2)
    assert summary["tracks"] == summary["segments"] - summary["links"]
    assert set(summary["stages"]) == {"ground", "aggregate", "cluster", "link"}
    assert {k: v["units"] for k, v in summary["stages"].items()} == {
        "ground": 1,
        "aggregate": 2,
        "cluster": 2,
        "link": 1,
    }
    assert all(v["unit_wall_s"] > 0 for v in summary["stages"].values())
    # the scores are those of `sft3d eval` on the same link artifact, and the exports are its values
    from sft3d.app.evaluation import run_eval

    # the preset the command ran with (sim keeps whole sequences; semantickitti's ground runs in chunks)
    pipe = open_pipeline(Options(store=str(tmp_path / "s"), root=str(sim6), dataset="sim", sets=SMALL_WINDOWS))
    expected = run_eval(pipe, "link", None).summary()
    assert summary["scores"] == {k: expected[k] for k in ("s_assoc_temp", "iou_star", "s_assoc", "n_gt")}
    assert summary["scores"]["s_assoc_temp"] > 0.2
    from sft3d.io.export import read_seg

    for seq, scan, v in pipe.stages["link"].scan_values(pipe.artifact("link"), ["00"]):
        np.testing.assert_array_equal(read_seg(out / seq / f"{scan}.seg"), v)
    assert summary["exported"]["files"] == 6 and len(list(out.glob("00/*.seg"))) == 6


def test_overlapping_windows_link_by_shared_points(sim6, tmp_path):
    pipe = _pipe(sim6, tmp_path, "aggregate.window=4", "aggregate.stride=2")
    pipe.run("link")
    assert pipe.artifact("aggregate").manifest()["summary"]["n_windows"] == 2  # scans 0–3 and 2–5
    link = pipe.artifact("link").manifest()["summary"]
    assert link["n_links"] >= 10
    import pyarrow.parquet as pq

    rows = pq.read_table(pipe.artifact("link").unit_dir("00") / "links.parquet").to_pydict()
    linked = [iou for iou, ok in zip(rows["iou"], rows["linked"]) if ok]
    assert linked and min(linked) > 0.5
    # every scan is labelled once, from the window whose centre is nearest
    g = RaggedGroup(pipe.artifact("link").unit_dir("00") / "labels.zarr")
    assert g.n_scans == 6
