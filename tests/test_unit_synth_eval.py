"""Issue 44, items 2 and 3: `sft3d export synth --format unit` (the synthetic sequences as a root UNIT's
SemanticKITTI ``LidarDataset`` trains on unchanged) and `sft3d eval --pred-dir` on UNIT's layouts (its
int32 predictions, its int16 segments). The root is walked by the reader of tests/test_unit_layout.py,
written from UNIT's contract: sorted velodyne listing zipped with the sorted segment listing of the
path UNIT makes by editing the velodyne path's string, pairs within equal ``w``, int16 values."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import SIM6_SETS
from digests import REAL_SETS
from test_unit_layout import _contents, _files, float_count, unit_pairs, unit_walk, window_of

from sft3d.app.evaluation import run_eval
from sft3d.app.project import Options, open_pipeline
from sft3d.cli import main
from sft3d.eval.rules import METRIC_KEYS, evaluate, rules_for
from sft3d.io.export import unit_place
from sft3d.ops.unit_layout import scan_windows


def _args(root: Path, store: Path, sets, dataset: str | None = None) -> list[str]:
    out = ["--root", str(root), "--store", str(store), *[a for s in sets for a in ("--set", s)]]
    return (["--dataset", dataset] if dataset else []) + out


def invoke(*args: str, expect: int = 0):
    r = CliRunner().invoke(main, list(args))
    assert r.exit_code == expect, (r.output, r.exception)
    return r


# -- item 2: export synth --format unit -------------------------------------------------------------


@pytest.fixture(scope="module")
def synth_args(sim6_pipeline, sim6) -> list[str]:
    return _args(sim6, sim6_pipeline.store.root, SIM6_SETS)


def export_synth(args: list[str], out: Path, *extra: str, expect: int = 0):
    return invoke("export", "synth", "--format", "unit", "--out", str(out), *extra, *args, expect=expect)


def unit_synth_walk(root: Path) -> dict[str, list[tuple[Path, Path]]]:
    """UNIT's SemanticKITTI reader on ``data_dir=root``: each sequence folder's velodyne path with
    ``sequences`` → ``assets/segments_gridsample`` and ``velodyne`` → "" (its string edits)."""
    vel = sorted((root / "sequences").glob("*/velodyne"))
    return unit_walk(vel, lambda p: p.replace("sequences", "assets/segments_gridsample").replace("velodyne", ""))


def check_synthetic_root(pipe, frames: dict[str, list[tuple[Path, Path]]]) -> None:
    """Each synthetic sequence's frames (as UNIT pairs them) against what ``train`` reads for them:
    the scan bit for bit, the targets renumbered one-to-one, one window per synthetic sequence."""
    from sft3d.stages.training import synthetic_sources

    sources = synthetic_sources(pipe.context("train"))  # what `train` reads
    assert [s.name for s in sources] == [f"synth/{u}" for u in pipe.units("synth")]
    assert sorted(frames) == [f"{k:02d}" for k in range(len(sources))]  # named as UNIT's sequence lists name them
    for k, src in enumerate(sources):
        fr = frames[f"{k:02d}"]
        assert len(fr) == src.n_scans
        assert {window_of(seg) for _, seg in fr} == {k}  # one window per synthetic sequence, counted on
        assert unit_pairs(fr) == [(i, i + 1) for i in range(src.n_scans - 1)]  # every neighbour pair trains
        values, targets = [], []
        for i, (bin_file, seg_file) in enumerate(fr):
            assert bin_file.name == f"{src.scans[i]}.bin" and seg_file.name == f"{src.scans[i]}_{k}.seg"
            pts = np.fromfile(bin_file, dtype=np.float32).reshape(-1, 4)
            np.testing.assert_array_equal(pts, src.points(i))  # the scan train reads, bit for bit
            v = np.fromfile(seg_file, dtype=np.int16)
            assert len(v) == float_count(4)(bin_file) and seg_file.stat().st_size == 2 * len(v)
            values.append(v.astype(np.int64))
            targets.append(src.targets(i))
        v, t = np.concatenate(values), np.concatenate(targets)
        n_ids = int(v.max(initial=0))
        assert set(np.unique(v).tolist()) <= {-1, 0} | set(range(1, n_ids + 1))
        assert set(np.unique(v[v > 0]).tolist()) == set(range(1, n_ids + 1))
        # the targets train reads, renumbered one-to-one over the sequence: same ground, same noise,
        # same segments (the base window's pseudo-labels and the pasted objects' ids)
        assert np.array_equal(v == 0, t == 0) and np.array_equal(v < 0, t < 0)
        pairs = np.unique(np.stack([v[v > 0], t[t > 0]], axis=1), axis=0)
        assert len(pairs) == n_ids == len(np.unique(t[t > 0])) > 0
        sizes = np.bincount(v[v > 0])[1:]
        assert np.all(sizes[:-1] >= sizes[1:])  # by size, largest first


def test_synthetic_root_holds_what_train_reads(sim6_pipeline, synth_args, tmp_path):
    from sft3d.data.semantickitti import SemanticKitti

    store_before = _contents(sim6_pipeline.store.root / "synth")
    root = tmp_path / "synthetic"
    r = export_synth(synth_args, root)
    assert "synth: wrote 12 scans as a SemanticKITTI tree" in r.output
    assert f"data.train_dataset.data_dir={root}" in r.output
    # nothing but the two trees: no marker, no temporary
    assert sorted(p.name for p in root.iterdir()) == ["assets", "sequences"]
    assert [p.name for p in (root / "assets").iterdir()] == ["segments_gridsample"]
    frames = unit_synth_walk(root)
    assert sorted(frames) == ["00", "01"]  # s000, s001 in order, named as UNIT's sequence lists name them

    check_synthetic_root(sim6_pipeline, frames)

    # the tree is today's tree export of synth, renamed 00, 01: sft3d itself reads it as SemanticKITTI
    plain = tmp_path / "plain"
    invoke("export", "synth", "--out", str(plain), *synth_args)
    for name, unit in (("00", "s000"), ("01", "s001")):
        assert _contents(root / "sequences" / name) == _contents(plain / "sequences" / unit)
    ds = SemanticKitti(root)
    assert ds.sequence_ids == ["00", "01"] and len(ds.sequence("01").scan_ids) == 6
    assert _contents(sim6_pipeline.store.root / "synth") == store_before  # the store is only read

    # again: refused whole in one line; --force replaces both folders of each sequence as they were
    before = _contents(root)
    r = export_synth(synth_args, root, expect=1)
    assert r.output.count("\n") == 1 and "holds 5 file(s) already" in r.output and "--force" in r.output
    export_synth(synth_args, root, "--force")
    assert _contents(root) == before


@pytest.mark.parametrize("word", ["sequences", "velodyne"])
def test_synthetic_root_path_unit_would_edit_is_refused(synth_args, tmp_path, word):
    r = export_synth(synth_args, tmp_path / f"my{word}" / "synthetic", expect=1)
    assert r.output.count("\n") == 1 and f"holds the word {word!r}" in r.output
    assert not (tmp_path / f"my{word}").exists()


@pytest.mark.parametrize(
    "placed,force,message",
    [
        ("sequences/01/notes.txt", False, "sequences/01: holds 1 file(s) already"),
        ("sequences/01/notes.txt", True, "'notes.txt' is not one of its earlier export's files"),
        ("assets/segments_gridsample/00/000000_0.seg", False, "segments_gridsample/00: holds 1 file(s) already"),
        ("sequences/05/velodyne/000000.bin", True, "sequences/05: not one of this export's 2 sequence(s) (00–01)"),
        ("assets/segments_gridsample/07/x.seg", True, "segments_gridsample/07: not one of this export's"),
    ],
)
def test_synthetic_root_with_other_files_is_refused(synth_args, tmp_path, placed, force, message):
    root = tmp_path / "synthetic"
    (root / placed).parent.mkdir(parents=True)
    (root / placed).write_text("mine")
    before = _files(root)
    r = export_synth(synth_args, root, *(["--force"] if force else []), expect=1)
    assert r.output.count("\n") == 1 and message in r.output, r.output
    assert _files(root) == before  # nothing written


def test_synthetic_sequence_overflowing_int16_is_refused(synth_args, tmp_path, monkeypatch):
    """UNIT's bound is int16's 32,767; lowered to 1 so that a synthetic sequence overflows it."""
    import sft3d.app.export as app_export

    monkeypatch.setattr(app_export, "UNIT_MAX_ID", 1)
    root = tmp_path / "synthetic"
    r = export_synth(synth_args, root, expect=1)
    assert r.output.count("\n") == 1 and "synth sequence s000 (w = 0, sequences/00): " in r.output
    assert "do not fit UNIT's int16 .seg files (at most 1)" in r.output
    assert not root.exists()


def test_export_unit_of_another_stage_is_refused(synth_args, tmp_path):
    r = invoke("export", "objects", "--format", "unit", "--out", str(tmp_path / "o"), *synth_args, expect=1)
    assert r.output.count("\n") == 1 and "not 'objects'" in r.output


# -- item 3: eval --pred-dir on UNIT's layouts -------------------------------------------------------


def _scores(summary: dict) -> dict:
    return {k: summary[k] for k in (*METRIC_KEYS, "n_gt", "n_gt_filtered", "n_scans")}


def assert_same_scores(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == pytest.approx(b[k], abs=1e-12, rel=0), k


def eval_json(args: list[str], pred: Path, *extra: str) -> dict:
    r = invoke("eval", "--pred-dir", str(pred), *extra, "--json", *args)
    return json.loads(r.output[r.output.index("{") :])


def write_unit_predictions(pipe, out: Path, adapter: str) -> int:
    """The link stage's sequence-long ids as UNIT's inference writes its predictions (int32,
    ``<folder>/<stem>.seg``, the folders of ``io.export.unit_place``)."""
    ds, link, n = pipe.dataset.open(), pipe.reader("link"), 0
    for seq_id in pipe.units("link"):
        seq, g = ds.sequence(seq_id), link.labels(seq_id)
        for i, scan in enumerate(g.attrs["scans"]):
            folder, stem = unit_place(adapter, seq_id, scan, seq.scan_file(scan))
            (out / folder).mkdir(parents=True, exist_ok=True)
            (out / folder / f"{stem}.seg").write_bytes(g.scan("track", i).astype("<i4").tobytes())
            n += 1
    return n


def link_with_window_offsets(pipe):
    """``(sequence, scan, ids)``: link's ids made distinct per aggregate window (what UNIT's
    segments keep of them), with an offset unrelated to eval's."""
    agg, link = pipe.params["aggregate"], pipe.reader("link")
    for seq_id in pipe.units("link"):
        g = link.labels(seq_id)
        scans = list(g.attrs["scans"])
        wins = scan_windows(len(scans), agg.window, agg.stride)
        for i, scan in enumerate(scans):
            t = g.scan("track", i).astype(np.int64)
            yield seq_id, scan, np.where(t > 0, t + (wins[i] + 1) * (1 << 40), t)


def test_eval_pred_dir_kitti(sim6_pipeline, synth_args, tmp_path):
    """sim6 (3-scan windows, 2 per sequence): UNIT's predictions score as link; UNIT's segments score
    as link per scan, and over the sequence as link's ids cut at the windows."""
    link = _scores(run_eval(sim6_pipeline, "link", None).summary())
    pred = tmp_path / "assets" / "sk_temporal"
    assert write_unit_predictions(sim6_pipeline, pred, "semantickitti") == 6
    for extra in ((), ("--pred-format", "unit-pred"), ("--pred-format", "sft3d")):
        assert_same_scores(_scores(eval_json(synth_args, pred, *extra)), link)

    seg = tmp_path / "assets" / "segments_gridsample"
    invoke("export", "link", "--format", "unit", "--out", str(seg), *synth_args)
    got = eval_json(synth_args, seg)
    assert got["source"].endswith("(unit-segments)")
    for k in ("s_assoc", "s_assoc_filtered", "n_gt", "n_gt_filtered", "n_scans"):  # per scan: the same
        assert got[k] == pytest.approx(link[k], abs=1e-12, rel=0), k
    assert got["s_assoc_temp"] < link["s_assoc_temp"]  # two windows: no id crosses from one to the other
    ds = sim6_pipeline.dataset.open()
    cut = evaluate(ds, link_with_window_offsets(sim6_pipeline), rules_for("semantickitti")).scores()
    assert_same_scores(_scores(got), {k: cut[k] for k in _scores(got)})
    assert_same_scores(_scores(eval_json(synth_args, seg, "--pred-format", "unit-segments")), _scores(got))


def test_eval_pred_dir_kitti_one_window_equals_link(sim6, tmp_path):
    """One window per sequence: UNIT's segments are a renumbering of link's ids over the sequence."""
    sets = ("aggregate.window=6", "aggregate.stride=6")
    args = _args(sim6, tmp_path / "store", sets)
    invoke("run", "link", "-q", *args)
    pipe = open_pipeline(Options(store=str(tmp_path / "store"), root=str(sim6), sets=sets))
    seg = tmp_path / "assets" / "segments_gridsample"
    invoke("export", "link", "--format", "unit", "--out", str(seg), *args)
    assert_same_scores(_scores(eval_json(args, seg)), _scores(run_eval(pipe, "link", None).summary()))


def test_eval_pred_dir_nuscenes(tmp_path):
    from sft3d.sim.nuscenes_writer import simulate_nuscenes

    root = tmp_path / "nuscenes"
    simulate_nuscenes(root, 2, 8, seed=5, key_every=3)
    sets = ("aggregate.window=8", "aggregate.stride=8")
    args = _args(root, tmp_path / "store", sets, "nuscenes")
    invoke("run", "link", "-q", *args)
    pipe = open_pipeline(Options(store=str(tmp_path / "store"), dataset="nuscenes", root=str(root), sets=sets))
    link = _scores(run_eval(pipe, "link", None).summary())
    assert link["n_scans"] == 6  # the key frames: 3 of each scene's 8 sweeps
    seg = root / "assets" / "segments_gridsample"
    invoke("export", "link", "--format", "unit", "--out", str(seg), *args)
    assert_same_scores(_scores(eval_json(args, seg)), link)
    pred = root / "assets" / "ns_temporal"
    assert write_unit_predictions(pipe, pred, "nuscenes") == 16
    assert sorted(p.name for p in pred.iterdir()) == ["samples", "sweeps"]
    assert_same_scores(_scores(eval_json(args, pred)), link)
    # UNIT's key-frame inference (its nuscenes_keyframes reader) writes samples/ only: enough to score
    import shutil

    shutil.rmtree(pred / "sweeps")
    assert_same_scores(_scores(eval_json(args, pred, "--pred-format", "unit-pred")), link)


def test_eval_pred_dir_pandaset(tmp_path):
    from sft3d.sim.pandaset_writer import simulate_pandaset

    root = tmp_path / "pandaset"
    simulate_pandaset(root, 1, 8, seed=4)
    sets = ("aggregate.window=8", "aggregate.stride=8")
    args = _args(root, tmp_path / "store", sets, "pandaset")
    invoke("run", "link", "-q", *args)
    pipe = open_pipeline(Options(store=str(tmp_path / "store"), dataset="pandaset", root=str(root), sets=sets))
    link = _scores(run_eval(pipe, "link", None).summary())
    seg = root / "assets" / "pandar_64" / "segments_gridsample"
    invoke("export", "link", "--format", "unit", "--out", str(seg), *args)
    assert_same_scores(_scores(eval_json(args, seg)), link)
    pred = root / "assets" / "pd64_temporal"
    write_unit_predictions(pipe, pred, "pandaset")
    assert [p.relative_to(pred).as_posix() for p in sorted(pred.rglob("00.seg"))] == ["000/lidar/00.seg"]
    assert_same_scores(_scores(eval_json(args, pred)), link)


def test_eval_pred_dir_refuses_what_it_cannot_tell_or_read(sim6_pipeline, synth_args, tmp_path):
    seg = tmp_path / "segments"
    invoke("export", "link", "--format", "unit", "--out", str(seg), *synth_args)
    mixed = tmp_path / "mixed"
    write_unit_predictions(sim6_pipeline, mixed, "semantickitti")
    (mixed / "00" / "000000_0.seg").write_bytes((seg / "00" / "000000_0.seg").read_bytes())
    r = invoke("eval", "--pred-dir", str(mixed), *synth_args, expect=2)
    assert r.output.count("\n") == 1 and "holds files of two formats for scan 000000" in r.output
    assert "choose with --pred-format sft3d or unit-segments" in r.output
    invoke("eval", "--pred-dir", str(mixed), "--pred-format", "sft3d", *synth_args)
    # a format that does not fit: one line naming the file and what would read it
    r = invoke("eval", "--pred-dir", str(seg), "--pred-format", "unit-pred", *synth_args, expect=2)
    assert r.output.count("\n") == 1 and "000000.seg: missing, but a <scan>_<w>.seg file" in r.output
    r = invoke("eval", "--pred-dir", str(mixed), "--pred-format", "unit-segments", *synth_args, expect=2)
    assert r.output.count("\n") == 1 and "000001_<w>.seg: segment file missing for scan 000001" in r.output
    int32 = tmp_path / "int32"
    (int32 / "00").mkdir(parents=True)
    (int32 / "00" / "000000_0.seg").write_bytes(
        np.fromfile(seg / "00" / "000000_0.seg", dtype="<i2").astype("<i4").tobytes()
    )
    r = invoke("eval", "--pred-dir", str(int32), "--pred-format", "unit-segments", *synth_args, expect=2)
    assert r.output.count("\n") == 1 and "4 bytes a point is --pred-format unit-pred (int32)" in r.output
    r = invoke("eval", "--pred-dir", str(tmp_path / "empty"), *synth_args, expect=2)
    assert "prediction folder not found" in r.output
    (tmp_path / "nothing" / "00").mkdir(parents=True)
    r = invoke("eval", "--pred-dir", str(tmp_path / "nothing"), *synth_args, expect=2)
    assert r.output.count("\n") == 1 and "no predictions found for scan 000000 of sequence 00" in r.output


def test_window_offsets_keep_windows_apart():
    """The offset per w is above any int16 id: ids of two windows never collide."""
    from sft3d.eval.unit import WINDOW_OFFSET

    assert WINDOW_OFFSET > np.iinfo(np.int16).max


def test_real_kitti_synthetic_root_and_eval_pred_dir(real_kitti, tmp_path):
    """The six real scans (one window): the synthetic root holds what train reads, and UNIT's
    segments and predictions of the link stage score as the link stage."""
    args = _args(real_kitti, tmp_path / "store", REAL_SETS)
    invoke("run", "synth", "-q", *args)
    pipe = open_pipeline(Options(store=str(tmp_path / "store"), root=str(real_kitti), sets=REAL_SETS))
    root = tmp_path / "synthetic"
    export_synth(args, root)
    check_synthetic_root(pipe, unit_synth_walk(root))
    link = _scores(run_eval(pipe, "link", None).summary())
    seg = tmp_path / "assets" / "segments_gridsample"
    invoke("export", "link", "--format", "unit", "--out", str(seg), *args)
    assert_same_scores(_scores(eval_json(args, seg)), link)
    pred = tmp_path / "assets" / "sk_temporal"
    write_unit_predictions(pipe, pred, "semantickitti")
    assert_same_scores(_scores(eval_json(args, pred)), link)
