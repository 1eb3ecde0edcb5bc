"""The ground stage: real Patchwork++ on real and written scans, quality, state across scans, resume."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import output_files
from kitti_tree import write_kitti_tree

from sft3d.app.project import Options, open_pipeline
from sft3d.data import registry
from sft3d.io.ragged import RaggedGroup
from sft3d.ops.ground import _NOT_PATCHWORK as _OURS
from sft3d.ops.ground import ground_confusion, ground_mask, make_patchwork, prf
from sft3d.pipeline import Shard
from sft3d.pipeline.runner import fingerprinted_params
from sft3d.stages.ground import GroundParams, chunk_bounds, parse_unit, sequence_units

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
from digests import artifact_digests  # noqa: E402


def _pipe(root, store, *sets, sequences=None):
    return open_pipeline(Options(store=str(store), root=str(root), sets=tuple(sets), sequences=sequences))


def test_defaults_are_the_library_defaults():
    import pypatchworkpp

    lib = pypatchworkpp.Parameters()
    for name in GroundParams.model_fields:
        if name in _OURS or name == "intensity_thr":  # ours / uninit.
            continue
        ours = getattr(GroundParams(), name)
        theirs = getattr(lib, name)
        assert (list(ours) if isinstance(ours, tuple) else ours) == pytest.approx(theirs), name


def test_confusion_by_hand():
    mask = np.array([1, 1, 0, 0, 1, 0], bool)
    sem = np.array([40, 10, 40, 10, 0, 72], np.uint32)  # class 0 (unlabeled) is not scored
    labels = sem | (np.uint32(7) << 16)
    assert ground_confusion(mask, labels, (40, 72)) == (1, 1, 2)
    assert prf(1, 1, 2) == {"precision": 0.5, "recall": pytest.approx(1 / 3, abs=1e-6), "f1": 0.4}


def test_ground_quality_on_real_semantickitti(real_kitti, tmp_path):
    pipe = _pipe(real_kitti, tmp_path / "store")
    pipe.run("ground")
    summary = pipe.artifact("ground").manifest()["summary"]
    q = summary["ground_vs_labels"]
    # Patchwork++ with its defaults on these six scans: F1 0.953–0.962 per scan (measured)
    assert q["f1"] >= 0.95 and q["recall"] >= 0.98 and q["precision"] >= 0.9
    assert summary["n_scans"] == 6 and summary["n_points"] == 745811


def test_mask_matches_bare_patchwork_in_sensor_frame(real_kitti, tmp_path):
    pipe = _pipe(real_kitti, tmp_path / "store")
    pipe.run("ground")
    g = RaggedGroup(pipe.artifact("ground").unit_dir("00") / "ground.zarr")
    seq = pipe.dataset.open().sequence("00")
    pp = make_patchwork(GroundParams())
    for i, scan in enumerate(seq.scan_ids):
        np.testing.assert_array_equal(g.scan("ground", i), ground_mask(pp, seq.points(scan)))


def test_state_carries_over_scans_and_resume_gives_the_same_masks(small_tree, tmp_path):
    stateful = _pipe(small_tree, tmp_path / "a")
    stateful.run("ground")
    fresh = _pipe(small_tree, tmp_path / "b", "ground.stateful=false")
    assert fresh.fingerprint("ground") != stateful.fingerprint("ground")
    fresh.run("ground")
    # a resumed run (first shard, then the rest) equals an uninterrupted one
    resumed = _pipe(small_tree, tmp_path / "c")
    resumed.run("ground", shard=Shard(1, 3))
    resumed.run("ground")
    assert output_files(resumed.artifact("ground").path) == output_files(stateful.artifact("ground").path)


def test_parameters_reach_patchwork(small_tree, tmp_path):
    a = _pipe(small_tree, tmp_path / "s", sequences="00")
    b = _pipe(small_tree, tmp_path / "s", "ground.th_dist=0.01", "ground.th_seeds=0.01", sequences="00")
    a.run("ground")
    b.run("ground")
    ga = RaggedGroup(a.artifact("ground").unit_dir("00") / "ground.zarr")["ground"]
    gb = RaggedGroup(b.artifact("ground").unit_dir("00") / "ground.zarr")["ground"]
    assert gb.sum() < ga.sum()


def test_written_scene_ground_is_found(small_tree, tmp_path):
    pipe = _pipe(small_tree, tmp_path / "s")
    pipe.run("ground")
    q = pipe.artifact("ground").manifest()["summary"]["ground_vs_labels"]
    assert q["f1"] > 0.9


def test_stateful_patchwork_differs_from_a_fresh_object_per_scan(real_kitti, tmp_path):
    """The reason ``stateful`` exists and a sequence is one unit: scan 5 after scans 0–4 differs."""
    stateful = _pipe(real_kitti, tmp_path / "s")
    fresh = _pipe(real_kitti, tmp_path / "s", "ground.stateful=false")
    stateful.run("ground")
    fresh.run("ground")
    a = RaggedGroup(stateful.artifact("ground").unit_dir("00") / "ground.zarr").scan("ground", 5)
    b = RaggedGroup(fresh.artifact("ground").unit_dir("00") / "ground.zarr").scan("ground", 5)
    assert 50 < np.count_nonzero(a != b) < 5000
    # the first scan sees no history either way
    a0 = RaggedGroup(stateful.artifact("ground").unit_dir("00") / "ground.zarr").scan("ground", 0)
    b0 = RaggedGroup(fresh.artifact("ground").unit_dir("00") / "ground.zarr").scan("ground", 0)
    np.testing.assert_array_equal(a0, b0)


# -- chunked sequences (issue 43, item 4) -----------------------------------------------------------
# SemanticKITTI 00–10, scans per sequence
KITTI_00_10 = (4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071, 1591, 1201)


def test_chunk_bounds_cover_a_sequence_in_units_of_bounded_size():
    assert chunk_bounds(6, 0) == chunk_bounds(6, 6) == [(0, 6)]
    assert chunk_bounds(7, 3) == [(0, 2), (2, 4), (4, 7)]
    for n in (1, 250, 251, 4541):
        for c in (1, 7, 250):
            b = chunk_bounds(n, c)
            assert b[0][0] == 0 and b[-1][1] == n and all(e == s for (_, e), (s, _) in zip(b, b[1:]))
            sizes = [e - s for s, e in b]
            assert max(sizes) <= c and max(sizes) - min(sizes) <= 1 and len(b) == -(-n // c)
    assert sequence_units("00", 6, 250) == ["00"]  # a short sequence stays one unit, named as before
    assert sequence_units("00", 7, 3) == ["00/c0000", "00/c0001", "00/c0002"]
    assert parse_unit("00/c0002") == ("00", 2) and parse_unit("00") == ("00", None)
    # the cluster setting of docs/guide/cluster.md: ≥ 90 ground tasks over SemanticKITTI 00–10
    assert sum(len(sequence_units("s", n, 250)) for n in KITTI_00_10) == 100


def test_whole_sequences_keep_their_fingerprints_and_semantickitti_runs_in_chunks(real_kitti, tmp_path):
    """chunk_scans = 0 and the default warm-up are fingerprint-neutral (artifacts made before the
    parameters existed stay current); the SemanticKITTI preset chunks, the others do not; the six real
    scans stay the one unit 00 under it, the same masks as a whole-sequence run."""
    assert "chunk_scans" not in fingerprinted_params(GroundParams())
    assert "warmup_scans" not in fingerprinted_params(GroundParams(chunk_scans=250))
    assert fingerprinted_params(GroundParams(chunk_scans=250, warmup_scans=7))["warmup_scans"] == 7
    chunks = {
        d: open_pipeline(Options(store=str(tmp_path / "s"), root=str(real_kitti), dataset=d)).params["ground"]
        for d in ("semantickitti", "sim")
    }
    assert chunks["semantickitti"].chunk_scans == 250 and chunks["sim"].chunk_scans == 0
    for name in ("nuscenes", "pandaset", "synthetic"):
        assert registry.preset(name).params.get("ground", {}).get("chunk_scans", 0) == 0, name
    preset = _pipe(real_kitti, tmp_path / "s")
    whole = _pipe(real_kitti, tmp_path / "s", "ground.chunk_scans=0")
    assert preset.units("ground") == whole.units("ground") == ["00"]
    preset.run("ground")
    whole.run("ground")
    # the same values (the group's attrs name its fingerprint)
    assert artifact_digests(preset.artifact("ground").path) == artifact_digests(whole.artifact("ground").path)


@pytest.fixture(scope="module")
def tree7(tmp_path_factory):
    """2 sequences × 7 scans: 3 chunks each at ground.chunk_scans=3."""
    root = tmp_path_factory.mktemp("tree7")
    write_kitti_tree(root, n_sequences=2, n_scans=7, seed=1)
    return root


def test_chunks_warmed_up_on_every_scan_before_them_equal_the_whole_sequence(tree7, tmp_path):
    """A chunk whose warm-up reaches the sequence's first scan sees what the whole-sequence run saw:
    the same masks and scores, and downstream the same values, through the reader that composes it."""
    whole = _pipe(tree7, tmp_path / "s", "ground.chunk_scans=0")
    chunked = _pipe(tree7, tmp_path / "s", "ground.chunk_scans=3")
    assert chunked.fingerprint("ground") != whole.fingerprint("ground")
    assert chunked.units("ground") == [f"{s}/c000{k}" for s in ("00", "01") for k in range(3)]
    whole.run("aggregate")
    chunked.run("aggregate")
    a, b = whole.reader("ground"), chunked.reader("ground")
    for seq in ("00", "01"):
        ga, gb = a.group(seq), b.group(seq)
        assert gb.n_scans == 7 and gb.attrs["scans"] == ga.attrs["scans"] and gb.attrs["skipped"] == []
        np.testing.assert_array_equal(gb.offsets, ga.offsets)
        np.testing.assert_array_equal(gb["ground"], ga["ground"])
        for i in range(7):
            np.testing.assert_array_equal(gb.scan("ground", i), ga.scan("ground", i))
        assert b.scans_table(seq).to_pydict() == a.scans_table(seq).to_pydict()
        assert b.has_unit(seq) and b.units_of(seq) == [f"{seq}/c000{k}" for k in range(3)]
    man = chunked.artifact("ground").manifest()
    assert man["summary"] == whole.artifact("ground").manifest()["summary"]
    assert man["units"]["00/c0002"]["stats"]["chunk"] == {"index": 2, "of": 3, "start": 4, "warmup_scans": 4}
    # what aggregate wrote from them: the same values (its attrs name its own fingerprint)
    assert artifact_digests(chunked.artifact("aggregate").path) == artifact_digests(whole.artifact("aggregate").path)
    # sft3d view / inspect read the chunk units
    values = list(chunked.stages["ground"].scan_values(chunked.artifact("ground"), chunked.units("ground")))
    assert [(s, scan) for s, scan, _ in values] == [(s, f"{i:06d}") for s in ("00", "01") for i in range(7)]
    per_scan = chunked.stages["ground"].inspect_extra(chunked.artifact("ground"), chunked.units("ground"))["per_scan"]
    assert len(per_scan["scan"]) == 14


def test_without_warm_up_a_chunk_starts_from_fresh_thresholds(tree7, tmp_path):
    whole = _pipe(tree7, tmp_path / "s", "ground.chunk_scans=0")
    cold = _pipe(tree7, tmp_path / "s", "ground.chunk_scans=3", "ground.warmup_scans=0")
    short = _pipe(tree7, tmp_path / "s", "ground.chunk_scans=3", "ground.warmup_scans=1")
    for p in (whole, cold, short):
        p.run("ground")
    g = {name: p.reader("ground").group("00") for name, p in (("whole", whole), ("cold", cold), ("short", short))}
    differ = {
        name: [int(np.count_nonzero(g[name].scan("ground", i) != g["whole"].scan("ground", i))) for i in range(7)]
        for name in ("cold", "short")
    }
    assert differ["cold"][:2] == [0, 0] and differ["cold"][2] > 0  # the second chunk's first scan
    # a fresh object on a chunk's first scan is what a fresh object per scan gives there
    fresh = _pipe(tree7, tmp_path / "s", "ground.stateful=false")
    fresh.run("ground")
    np.testing.assert_array_equal(g["cold"].scan("ground", 2), fresh.reader("ground").group("00").scan("ground", 2))
    assert differ["short"][:2] == [0, 0] and sum(differ["short"]) <= sum(differ["cold"])
    # stateless chunks need no warm-up: they equal the stateless whole-sequence run
    fresh_chunks = _pipe(tree7, tmp_path / "s", "ground.stateful=false", "ground.chunk_scans=3")
    fresh_chunks.run("ground")
    assert fresh_chunks.artifact("ground").manifest()["units"]["00/c0001"]["stats"]["chunk"]["warmup_scans"] == 0
    np.testing.assert_array_equal(
        fresh_chunks.reader("ground").group("01")["ground"], fresh.reader("ground").group("01")["ground"]
    )


def test_chunks_run_by_shards_resume_and_commit_as_one_run(tree7, tmp_path):
    sets = ("ground.chunk_scans=3",)
    serial = _pipe(tree7, tmp_path / "serial", *sets)
    serial.run("ground")
    sharded = _pipe(tree7, tmp_path / "sharded", *sets)
    sharded.run("ground", shard=Shard(0, 4))  # 00/c0000 and 01/c0001 (sorted units, every 4th)
    reader = sharded.reader("ground")
    assert sharded.status_of("ground").label() == "PARTIAL 2/6"
    assert not reader.has_unit("00") and not reader.has_unit("01") and reader.has_unit("00/c0000")
    # aggregate plans its windows from the dataset's scans meanwhile, then from the ground artifact
    assert sharded.units("aggregate") == serial.units("aggregate")
    for i in (1, 2, 3):
        sharded.run("ground", shard=Shard(i, 4))
    assert sharded.artifact("ground").is_complete()
    assert output_files(sharded.artifact("ground").path) == output_files(serial.artifact("ground").path)
    # a unit redone alone is what it was
    before = output_files(sharded.artifact("ground").path)
    sharded.redo_units("ground", ["01/c0002"])
    sharded.run("ground")
    assert output_files(sharded.artifact("ground").path) == before


def test_an_edited_scan_makes_its_chunk_and_those_it_warms_up_stale(tmp_path):
    root = write_kitti_tree(tmp_path / "data", n_sequences=2, n_scans=7, seed=1)
    sets = ("ground.chunk_scans=3", "ground.warmup_scans=2", "aggregate.window=3", "aggregate.stride=3")
    pipe = _pipe(root, tmp_path / "store", *sets)
    pipe.run("aggregate")
    # 00's chunks: scans 0–1, 2–3, 4–6; c0002 warms up on scans 2–3, so scan 2 is read by c0001 and c0002
    scan = root / "sequences" / "00" / "velodyne" / "000002.bin"
    pts = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
    pts[:300, 2] += 0.5
    pts.tofile(scan)
    pipe = _pipe(root, tmp_path / "store", *sets)
    assert sorted(pipe.staleness("ground").units) == ["00/c0001", "00/c0002"]
    assert sorted(pipe.staleness("aggregate").units) == ["00/w0000"]  # the window that read the scan
    assert pipe.status_of("ground").state == "STALE"
    pipe.run("ground")
    # aggregate's windows of sequence 00 stand on every ground unit of 00, 01's on none of them
    assert sorted(pipe.staleness("aggregate").units) == ["00/w0000", "00/w0001", "00/w0002"]
    pipe.run("aggregate")
    fresh = _pipe(root, tmp_path / "fresh", *sets)
    fresh.run("aggregate")
    for stage in ("ground", "aggregate"):
        assert pipe.status_of(stage).state == "FRESH"
        assert output_files(pipe.artifact(stage).path) == output_files(fresh.artifact(stage).path)


def test_a_skipped_scan_is_listed_once_by_the_chunk_that_holds_it(tmp_path):
    root = write_kitti_tree(tmp_path / "data", n_sequences=1, n_scans=7, seed=1)
    bad = root / "sequences" / "00" / "velodyne" / "000003.bin"
    pts = np.fromfile(bad, dtype=np.float32).reshape(-1, 4)
    pts[5, 0] = np.nan  # found on reading: by c0001 (its own scan) and by c0002's warm-up
    pts.tofile(bad)
    pipe = open_pipeline(
        Options(store=str(tmp_path / "s"), root=str(root), sets=("ground.chunk_scans=3",), on_bad_scan="skip")
    )
    pipe.run("ground")
    man = pipe.artifact("ground").manifest()
    assert [s["file"] for s in man["skipped"]] == [str(bad)]
    g = pipe.reader("ground").group("00")
    assert g.n_scans == 6 and "000003" not in g.attrs["scans"] and len(g.attrs["skipped"]) == 1
