"""`sft3d export link --format unit`: the pseudo-labels in valeoai/UNIT's layout, read back by a
reader written from UNIT's contract (its ``LidarDataset``): the sorted listing of
``<segments>/<seq>/`` zipped with the sorted ``velodyne/`` listing, frames paired only within equal
``w`` (the number after the last ``_``), int16 values."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from kitti_tree import write_kitti_tree

from sft3d.app.project import Options, open_pipeline
from sft3d.cli import main
from sft3d.io.export import encode_unit
from sft3d.ops.unit_layout import renumber_window, scan_windows
from sft3d.ops.windows import window_bounds

# -- the pure parts --------------------------------------------------------------------------------


def test_renumber_window_by_size_one_to_one():
    values = np.array([5, 5, 0, -1, 9, 9, 9, -3, 5, 7, 0])
    ids, k = renumber_window(values)
    # 5 and 9 have 3 points each (the lower id first), 7 one; ground stays 0, any noise becomes -1
    assert ids.tolist() == [1, 1, 0, -1, 2, 2, 2, -1, 1, 3, 0] and k == 3
    assert renumber_window(np.array([0, -1, 0]))[1] == 0
    assert renumber_window(np.zeros(0, dtype=np.int32))[0].tolist() == []


def test_scan_windows_take_the_nearest_centre():
    assert scan_windows(10, 4, 4) == [0, 0, 0, 0, 1, 1, 1, 1, 2, 2]
    # windows (0,4) (2,6) (4,8) (6,10): centres 1.5, 3.5, 5.5, 7.5
    assert scan_windows(10, 4, 2) == [0, 0, 0, 1, 1, 2, 2, 3, 3, 3]


def test_encode_unit_is_little_endian_int16_and_never_wraps():
    assert encode_unit(np.array([-1, 0, 1, 32767])) == np.array([-1, 0, 1, 32767], dtype="<i2").tobytes()
    for bad in ([32768], [-2]):
        with pytest.raises(ValueError, match="do not fit UNIT's int16"):
            encode_unit(np.array(bad))


# -- a reader written from UNIT's contract ------------------------------------------------------------


def unit_walk(velodyne_dirs: list[Path], to_segments) -> dict[str, list[tuple[Path, Path]]]:
    """Per sequence, (scan file, segment file) of every frame, as LidarDataset lists them: the sorted
    velodyne listing zipped with the sorted listing of the segment folder that ``to_segments`` makes
    of the velodyne path's string (UNIT: ``sequences`` → ``assets/<segments_dir>``, ``velodyne`` → "")."""
    out = {}
    for vel in velodyne_dirs:
        files = [vel / f for f in sorted(os.listdir(vel))]
        seg_dir = Path(to_segments(str(vel)))
        labels = [seg_dir / f for f in sorted(os.listdir(seg_dir))]
        assert len(labels) == len(files), f"{seg_dir}: {len(labels)} files for {len(files)} scans"
        out[vel.parent.name] = list(zip(files, labels))
    return out


def window_of(label: Path) -> int:
    return int(str(label).split("_")[-1].split(".")[0])


def unit_pairs(frames: list[tuple[Path, Path]]) -> list[tuple[int, int]]:
    """LidarDataset's pairs with num_frames = 2: frames i and i+1 when both carry the same w."""
    return [(i, i + 1) for i in range(len(frames) - 1) if window_of(frames[i][1]) == window_of(frames[i + 1][1])]


def kitti_name(scan: str, scan_file: Path, w: int) -> str:
    return f"{scan}_{w}.seg"


def float_count(floats: int):
    return lambda scan_file: len(np.fromfile(scan_file, dtype=np.float32)) // floats


def check_export(
    pipe,
    frames_by_seq: dict[str, list[tuple[Path, Path]]],
    window: int,
    stride: int,
    name=kitti_name,
    count=None,
) -> int:
    """Every contract point against the link, aggregate and ground stages; returns the file count.
    ``name``: the file name a scan's values must have; ``count``: a scan file's points, as UNIT reads it
    (default: SemanticKITTI's 4 floats per point)."""
    count = count or float_count(4)
    link, agg, ground = pipe.reader("link"), pipe.reader("aggregate"), pipe.reader("ground")
    base, n_files = 0, 0
    for seq in sorted(frames_by_seq):
        frames = frames_by_seq[seq]
        g = link.labels(seq)
        scans = list(g.attrs["scans"])
        assert len(frames) == len(scans)  # one file per scan, paired with its own scan (the name below)
        wins = scan_windows(len(scans), window, stride)
        bounds = window_bounds(len(scans), window, stride)
        values, tracks, ground_cells, ground_mask = [], [], [], []
        for i, (scan_file, seg_file) in enumerate(frames):
            assert seg_file.name == name(scans[i], scan_file, base + wins[i])
            v = np.fromfile(seg_file, dtype=np.int16)
            assert len(v) == count(scan_file)  # one value per point
            assert seg_file.stat().st_size == 2 * len(v)
            values.append(v.astype(np.int64))
            tracks.append(g.scan("track", i).astype(np.int64))
            k = wins[i]
            cells = agg.points(f"{seq}/w{k:04d}")
            ground_cells.append(cells.scan("cell", i - bounds[k][0]) < 0)
            ground_mask.append(ground.group(seq).scan("ground", i))
        for a, b in unit_pairs(frames):  # pairs never cross a window
            assert wins[a] == wins[b]
        for k in sorted(set(wins)):
            sel = [i for i in range(len(scans)) if wins[i] == k]
            v = np.concatenate([values[i] for i in sel])
            t = np.concatenate([tracks[i] for i in sel])
            assert set(np.unique(v).tolist()) <= {-1, 0} | set(range(1, int(v.max(initial=0)) + 1))
            n_ids = int(v.max(initial=0))
            assert set(np.unique(v[v > 0]).tolist()) == set(range(1, n_ids + 1))  # 1..K, none missing
            # a one-to-one renumbering of the link stage's ids: the same points, the same segments
            assert np.array_equal(v <= 0, t <= 0) and np.array_equal(v[v <= 0], np.where(t < 0, -1, t)[t <= 0])
            pairs = np.unique(np.stack([v[v > 0], t[t > 0]], axis=1), axis=0)
            assert len(pairs) == n_ids == len(np.unique(t[t > 0]))
            sizes = np.bincount(v[v > 0])[1:]
            assert np.all(sizes[:-1] >= sizes[1:])  # numbered by size, largest first
            # ground: the ground stage's mask through the aggregate grid (a cell is ground when its
            # first point is: UNIT's grid_sample rule), i.e. exactly the points in ground cells
            gc = np.concatenate([ground_cells[i] for i in sel])
            assert np.array_equal(v == 0, gc)
            gm = np.concatenate([ground_mask[i] for i in sel])
            assert (gm == gc).mean() > 0.9
        n_files += len(frames)
        base += len(bounds)
    return n_files


def run_link(root: Path, store: Path, sets: tuple[str, ...]):
    args = ["--root", str(root), "--store", str(store), *[a for s in sets for a in ("--set", s)]]
    r = CliRunner().invoke(main, ["run", "link", "-q", *args])
    assert r.exit_code == 0, (r.output, r.exception)
    return args, open_pipeline(Options(store=str(store), root=str(root), sets=sets))


def export_unit(args: list[str], out: Path, *extra: str, expect: int = 0):
    r = CliRunner().invoke(main, ["export", "link", "--format", "unit", "--out", str(out), *extra, *args])
    assert r.exit_code == expect, (r.output, r.exception)
    return r


def test_kitti_root_read_exactly_as_unit_reads_it(tmp_path):
    """A tree at ROOT/sequences (UNIT's data_dir is ROOT), the export at ROOT/assets/segments_gridsample,
    walked with UNIT's own path edits (``sequences`` → ``assets/segments_gridsample``, ``velodyne`` → "")."""
    root = tmp_path / "kitti"
    write_kitti_tree(root, n_sequences=3, n_scans=4, seed=1)
    sets = ("aggregate.window=3", "aggregate.stride=3")
    args, pipe = run_link(root, tmp_path / "store", sets)
    out = root / "assets" / "segments_gridsample"
    r = export_unit(args, out)
    assert r.output.strip().endswith("link: wrote 12 .seg files under " + str(out) + " (UNIT's layout)")
    assert sorted(p.name for p in out.iterdir()) == ["00", "01", "02"]  # no marker, no temporary
    assert sorted(p.name for p in root.iterdir()) == ["assets", "sequences"]
    vel = [root / "sequences" / s / "velodyne" for s in ("00", "01", "02")]
    frames = unit_walk(vel, lambda p: p.replace("sequences", "assets/segments_gridsample").replace("velodyne", ""))
    assert check_export(pipe, frames, 3, 3) == 12
    # w counts windows over the sequences in order: 2 per sequence
    assert sorted({window_of(lab) for fr in frames.values() for _, lab in fr}) == [0, 1, 2, 3, 4, 5]
    assert frames["01"][0][1].name == "000000_2.seg" and frames["01"][3][1].name == "000003_3.seg"
    # again into the same folders: refused in one line, nothing changed; --force replaces them whole
    before = _contents(out)
    r = export_unit(args, out, expect=1)
    assert r.output.count("\n") == 1 and "holds 4 file(s) already" in r.output and "--force" in r.output
    assert _contents(out) == before
    export_unit(args, out, "--force")
    assert _contents(out) == before
    assert sorted(p.name for p in out.iterdir()) == ["00", "01", "02"]


def _contents(folder: Path) -> dict[str, bytes | None]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() if p.is_file() else None for p in folder.rglob("*")}


def sim_velodyne(root: Path) -> list[Path]:
    return sorted((root / "sequences").glob("*/velodyne"))


def _sim_segments(root: Path, out: Path):
    return lambda p: p.replace(str(root / "sequences"), str(out)).replace("velodyne", "")


@pytest.mark.parametrize("window,stride", [(3, 3), (4, 1)])
def test_sim6_export(sim6, tmp_path, window, stride):
    """The simulator's SemanticKITTI tree; overlapping windows give each scan its nearest window's file."""
    sets = (f"aggregate.window={window}", f"aggregate.stride={stride}")
    args, pipe = run_link(sim6, tmp_path / "store", sets)
    out = tmp_path / "assets" / "segments_gridsample"
    export_unit(args, out)
    frames = unit_walk(sim_velodyne(sim6), _sim_segments(sim6, out))
    assert check_export(pipe, frames, window, stride) == 6
    ws = [window_of(lab) for _, lab in frames["00"]]
    # (4, 1): windows (0,4) (1,5) (2,6), centres 1.5, 2.5, 3.5 (a tie goes to the earlier window)
    assert ws == ([0, 0, 0, 1, 1, 1] if stride == window else [0, 0, 0, 1, 2, 2])
    assert unit_pairs(frames["00"]) == (
        [(0, 1), (1, 2), (3, 4), (4, 5)] if stride == window else [(0, 1), (1, 2), (4, 5)]
    )


def test_real_kitti_export(real_kitti, tmp_path):
    sets = ("aggregate.window=3", "aggregate.stride=3")
    args, pipe = run_link(real_kitti, tmp_path / "store", sets)
    out = tmp_path / "assets" / "segments_gridsample"
    export_unit(args, out)
    frames = unit_walk(sim_velodyne(real_kitti), _sim_segments(real_kitti, out))
    assert check_export(pipe, frames, 3, 3) == 6
    assert max(int(np.fromfile(lab, dtype=np.int16).max()) for _, lab in frames["00"]) > 1


# -- nuScenes -------------------------------------------------------------------------------------


def nuscenes_walk(root: Path, segments: Path) -> dict[str, list[tuple[Path, Path]]]:
    """Per scene, (sweep file, segment file) as UNIT's nuScenes LidarDataset finds them: the LIDAR_TOP
    chain from the scene's first key frame along ``next``; each file looked up in the sorted listings
    of ``segments/{samples,sweeps}/LIDAR_TOP`` by its name less ``.bin``, the previous frame's ``w``
    tried first, else the first listed name holding it (taken off the list)."""
    tables = {n: json.loads((root / "v1.0-mini" / f"{n}.json").read_text()) for n in ("scene", "sample_data")}
    by_token = {r["token"]: r for r in tables["sample_data"]}
    lists = {k: sorted(os.listdir(segments / k / "LIDAR_TOP")) for k in ("samples", "sweeps")}
    out, w = {}, 0
    for scene in tables["scene"]:
        first = [
            r
            for r in tables["sample_data"]
            if r["sample_token"] == scene["first_sample_token"] and r["filename"].startswith("samples/LIDAR_TOP/")
        ]
        assert len(first) == 1
        rec, frames = first[0], []
        while True:
            kind = rec["filename"].split("/")[0]
            stem = rec["filename"][len(kind) + len("/LIDAR_TOP/") : -len(".bin")]
            if f"{stem}_{w}.seg" not in lists[kind]:
                hit = next(i for i, n in enumerate(lists[kind]) if stem in n)
                w = int(lists[kind].pop(hit).rsplit("_", 1)[1].split(".")[0])
            frames.append((root / rec["filename"], segments / f"{rec['filename'][: -len('.bin')]}_{w}.seg"))
            if not rec["next"]:
                break
            rec = by_token[rec["next"]]
        out[scene["name"]] = frames
    return out


@pytest.mark.parametrize("window,stride", [(12, 12), (12, 6)])
def test_nuscenes_export(tmp_path, window, stride):
    from sft3d.sim.nuscenes_writer import simulate_nuscenes

    root = tmp_path / "nuscenes"
    simulate_nuscenes(root, 2, 24, seed=5)
    sets = (f"aggregate.window={window}", f"aggregate.stride={stride}")
    r = CliRunner().invoke(
        main,
        [
            "run",
            "link",
            "-q",
            "--dataset",
            "nuscenes",
            "--root",
            str(root),
            "--store",
            str(tmp_path / "store"),
            *[a for s in sets for a in ("--set", s)],
        ],
    )
    assert r.exit_code == 0, r.output
    pipe = open_pipeline(Options(store=str(tmp_path / "store"), dataset="nuscenes", root=str(root), sets=sets))
    out = root / "assets" / "segments_gridsample"
    args = ["--dataset", "nuscenes", "--root", str(root), "--store", str(tmp_path / "store")]
    export_unit([*args, *[a for s in sets for a in ("--set", s)]], out)
    assert sorted(p.relative_to(out).as_posix() for p in out.iterdir()) == ["samples", "sweeps"]
    assert [p.name for p in (out / "samples").iterdir()] == ["LIDAR_TOP"]
    frames = nuscenes_walk(root, out)
    assert sorted(frames) == ["scene-0000", "scene-0001"]
    n = check_export(pipe, frames, window, stride, lambda scan, f, w: f"{f.name[:-4]}_{w}.seg", float_count(5))
    assert n == 48 == sum(len(os.listdir(out / k / "LIDAR_TOP")) for k in ("samples", "sweeps"))
    # w counts on over the scenes: scene-0001's first file takes the window after scene-0000's last
    per_scene = 2 if stride == window else 3
    assert window_of(frames["scene-0001"][0][1]) == per_scene
    # the folders are shared by the scenes: a second export into them is refused whole
    r = export_unit([*args, *[a for s in sets for a in ("--set", s)]], out, expect=1)
    assert r.output.count("\n") == 1 and f"{out / 'samples' / 'LIDAR_TOP'}: holds " in r.output


# -- refusals: one line each, nothing written -----------------------------------------------------


@pytest.fixture
def linked(small_tree, tmp_path):
    args, _ = run_link(small_tree, tmp_path / "store", ())
    return args


def _files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")) if folder.exists() else []


@pytest.mark.parametrize("word", ["sequences", "velodyne"])
def test_a_path_unit_would_edit_is_refused(linked, tmp_path, word):
    out = tmp_path / f"my{word}" / "assets" / "segments_gridsample"
    r = export_unit(linked, out, expect=1)
    assert r.output.count("\n") == 1 and f"holds the word {word!r}" in r.output
    assert not (tmp_path / f"my{word}").exists()


def test_a_non_empty_sequence_folder_is_refused(linked, tmp_path):
    out = tmp_path / "assets" / "segments_gridsample"
    (out / "01").mkdir(parents=True)
    (out / "01" / "notes.txt").write_text("mine")
    for extra in ((), ("--force",)):  # --force replaces .seg files only
        r = export_unit(linked, out, *extra, expect=1)
        assert r.output.count("\n") == 1 and f"{out / '01'}: holds 1 file(s) already" in r.output
        assert _files(out) == ["01", "01/notes.txt"]


def test_too_many_segments_for_int16_is_refused(linked, tmp_path, monkeypatch):
    """The bound is UNIT's int16; lowered to 1 here, so that a window of the small tree overflows it."""
    import sft3d.app.export as app_export

    monkeypatch.setattr(app_export, "UNIT_MAX_ID", 1)
    out = tmp_path / "assets" / "segments_gridsample"
    r = export_unit(linked, out, expect=1)
    assert r.output.count("\n") == 1 and "link window 00/w0000 (w = 0)" in r.output
    assert "do not fit UNIT's int16 .seg files (at most 1)" in r.output
    assert not out.exists()


def test_only_link_and_semantickitti(linked, tmp_path):
    r = CliRunner().invoke(main, ["export", "ground", "--format", "unit", "--out", str(tmp_path / "o"), *linked])
    assert r.exit_code == 1 and "not 'ground'" in r.output and r.output.count("\n") == 1


def test_a_scan_the_ground_stage_skipped_is_refused(tmp_path):
    """UNIT pairs every velodyne file with a .seg file: a skipped scan would shift every pair after it."""
    root = tmp_path / "data"
    write_kitti_tree(root, n_sequences=2, n_scans=3, seed=2)
    bad = root / "sequences" / "01" / "velodyne" / "000001.bin"
    bad.write_bytes(bad.read_bytes() + b"xyz")
    args = ["--root", str(root), "--store", str(tmp_path / "store")]
    r = CliRunner().invoke(main, ["run", "link", "-q", "--on-bad-scan", "skip", *args])
    assert r.exit_code == 0, r.output
    out = tmp_path / "assets" / "segments_gridsample"
    r = export_unit(args, out, expect=1)
    assert r.output.count("\n") == 1 and f"{bad}: skipped by the ground stage" in r.output
    assert not out.exists()


# -- PandaSet -------------------------------------------------------------------------------------


def pandaset_walk(root: Path, segments: Path, n_frames: int) -> dict[str, list[tuple[Path, Path]]]:
    """Per scene, (frame file, segment file) as UNIT's PandaSet LidarDataset pairs them: the scenes
    with annotations/semseg, frames NN.pkl.gz in order (UNIT: always 80) zipped with the sorted listing
    of ``segments/<scene>/lidar``."""
    scenes = sorted(p.parent.parent.name for p in root.glob("*/annotations/semseg"))
    out = {}
    for scene in scenes:
        files = [root / scene / "lidar" / f"{i:02d}.pkl.gz" for i in range(n_frames)]
        seg_dir = segments / scene / "lidar"
        labels = [seg_dir / f for f in sorted(os.listdir(seg_dir))]
        assert len(labels) == len(files)
        out[scene] = list(zip(files, labels))
    return out


def pandar_points(sensor: int):
    """The points UNIT reads of a frame: the rows whose last column (the sensor) is ``sensor``."""
    import pandas as pd

    return lambda f: int((pd.read_pickle(f).values[:, -1] == sensor).sum())


@pytest.mark.parametrize("window,stride", [(4, 4), (4, 2)])
def test_pandaset_export(tmp_path, window, stride):
    from sft3d.sim.pandaset_writer import simulate_pandaset

    root = tmp_path / "pandaset"
    simulate_pandaset(root, 1, 8, seed=4)
    sets = (f"aggregate.window={window}", f"aggregate.stride={stride}")
    args = ["--dataset", "pandaset", "--root", str(root), "--store", str(tmp_path / "store")]
    args += [a for s in sets for a in ("--set", s)]
    r = CliRunner().invoke(main, ["run", "link", "-q", *args])
    assert r.exit_code == 0, r.output
    pipe = open_pipeline(Options(store=str(tmp_path / "store"), dataset="pandaset", root=str(root), sets=sets))
    # the Pandar64's points (the default sensor) go where UNIT's Pandar64 reader looks, not the PandarGT's
    r = export_unit(args, root / "assets" / "pandar_gt" / "segments_gridsample", expect=1)
    assert r.output.count("\n") == 1 and "pandar_64/segments_gridsample" in r.output
    assert not (root / "assets").exists()
    out = root / "assets" / "pandar_64" / "segments_gridsample"
    export_unit(args, out)
    frames = pandaset_walk(root, out, 8)
    assert sorted(frames) == [p.name for p in out.iterdir()]
    assert check_export(pipe, frames, window, stride, lambda scan, f, w: f"{scan}_{w}.seg", pandar_points(0)) == 8
    # both sensors' points: UNIT's readers read one
    r = export_unit([*args, "--set", "dataset.sensor=both"], tmp_path / "o", expect=1)
    assert r.output.count("\n") == 1 and "dataset.sensor=both" in r.output
