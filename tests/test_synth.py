"""Object database, ValidMap and synthetic sequences: placement invariants, motion, ids, occlusion,
determinism, bad cases, CLI and export."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import SIM6_SETS, output_files

from sft3d.app.project import Options, open_pipeline
from sft3d.cli import main
from sft3d.io.ragged import RaggedGroup
from sft3d.ops.boxes import min_area_box, overlaps, points_in_box
from sft3d.ops.occlusion import ray_cells, visible

SETS = SIM6_SETS  # the paper's mode (synth.mode=paper): the PCSS placement tests read it


@pytest.fixture(scope="module")
def synth_pipe(sim6_pipeline):
    """The shared finished pipeline (conftest.SIM6_SETS, paper-mode synthetic sequences)."""
    return sim6_pipeline


def _placements(pipe, unit="s000"):
    return pq.read_table(pipe.artifact("synth").unit_dir(unit) / "placements.parquet").to_pydict()


def _boxes(rows, idx):
    return np.array([[rows[k][i] for k in ("box_x", "box_y", "box_length", "box_width", "box_yaw")] for i in idx])


def test_database_holds_object_like_snippets(synth_pipe):
    m = synth_pipe.artifact("objects").manifest()["summary"]
    assert m["n_objects"] > 10
    objs = pq.read_table(synth_pipe.artifact("objects").unit_dir("00") / "objects.parquet").to_pydict()
    p = synth_pipe.params["objects"]
    assert max(objs["max_extent"]) <= p.max_extent and min(objs["max_height"]) >= p.min_height
    assert min(objs["n_frames"]) >= p.min_frames
    frames = pq.read_table(synth_pipe.artifact("objects").unit_dir("00") / "object_frames.parquet").to_pydict()
    pool = RaggedGroup(synth_pipe.artifact("objects").unit_dir("00") / "points.zarr")
    # object frame: the first frame's AABB is centred on the origin; z is above the local ground
    first = [i for i, f in enumerate(frames["frame"]) if f == 0]
    for i in first[:10]:
        assert abs(frames["aabb_min_x"][i] + frames["aabb_max_x"][i]) < 1e-4
        pts = pool.scan("xyzi", frames["pool_index"][i])
        assert len(pts) == frames["n_points"][i] and pts[:, 2].max() <= p.max_height + 1e-4


def test_no_two_placed_boxes_overlap_and_centres_are_on_valid_ground(synth_pipe):
    maps = synth_pipe.reader("validmap").maps("00")
    for unit in ("s000", "s001"):
        rows = _placements(synth_pipe, unit)
        assert rows["scan"], "nothing placed"
        g = RaggedGroup(synth_pipe.artifact("synth").unit_dir(unit) / "scans.zarr")
        start = [int(s) for s in g.attrs["base_scans"]][0]
        for t in set(rows["scan"]):
            idx = [i for i, s in enumerate(rows["scan"]) if s == t]
            boxes = _boxes(rows, idx)
            for a in range(len(boxes)):
                assert not overlaps(boxes[a], np.delete(boxes, a, axis=0)).any()
            valid, _ = maps.lookup(start + t).query(boxes[:, :2])
            assert valid.all()


def test_placed_frames_follow_the_source_motion_under_the_placement(synth_pipe):
    rows = _placements(synth_pipe)
    frames = pq.read_table(synth_pipe.artifact("objects").unit_dir("00") / "object_frames.parquet").to_pydict()
    src = {(o, f): i for i, (o, f) in enumerate(zip(frames["object"], frames["frame"]))}
    checked = 0
    for i in range(len(rows["instance"])):
        j = src[(rows["source_object"][i], rows["frame"][i])]
        c, s, sc = np.cos(rows["yaw"][i]), np.sin(rows["yaw"][i]), rows["scale"][i]
        bx, by = frames["box_x"][j], frames["box_y"][j]
        expect = (rows["x"][i] + sc * (c * bx - s * by), rows["y"][i] + sc * (s * bx + c * by))
        assert (rows["box_x"][i], rows["box_y"][i]) == pytest.approx(expect, abs=1e-4)
        assert rows["box_length"][i] == pytest.approx(sc * frames["box_length"][j], rel=1e-5)
        assert 0.9 <= sc <= 1.1
        checked += 1
    assert checked > 0


def test_ids_are_new_unique_and_stable_over_time(synth_pipe):
    rows = _placements(synth_pipe)
    g = RaggedGroup(synth_pipe.artifact("synth").unit_dir("s000") / "scans.zarr")
    link = RaggedGroup(synth_pipe.artifact("link").unit_dir("00") / "labels.zarr")
    base_max = max(int(link.scan("track", i).max()) for i in range(link.n_scans))
    instances = sorted(set(rows["instance"]))
    assert min(instances) > base_max  # never a base id
    per_instance_source = {}
    for inst, src in zip(rows["instance"], rows["source_object"]):
        assert per_instance_source.setdefault(inst, src) == src  # one source per id, over all frames
    for t in range(g.n_scans):
        lab, syn = g.scan("label", t), g.scan("synthetic", t)
        assert set(np.unique(lab[syn])) <= set(instances)
        assert not (set(np.unique(lab[~syn])) & set(instances))
        shown = {inst for inst, s, n in zip(rows["instance"], rows["scan"], rows["n_points"]) if s == t and n > 0}
        assert shown == set(np.unique(lab[syn]).tolist())


def test_occlusion_removes_exactly_the_hidden_points():
    base = np.array(
        [
            [20.0, 0.0, 0.0],  # behind the pasted point on the same ray → hidden
            [20.0, 5.0, 0.0],  # another ray → kept
            [5.0, -3.0, 0.0],  # a base wall in front of a pasted point → kept
            [10.05, 0.0, 0.0],  # just behind the pasted surface but within the margin → kept
        ]
    )
    pasted = np.array(
        [
            [10.0, 0.0, 0.0],  # in front of base point 0 → kept
            [15.0, -9.0, 0.0],  # behind the wall (same ray as base point 2) → hidden
            [10.0, 0.02, 0.0],  # a second point of the same object right beside the first → kept
        ]
    )
    assert ray_cells(base[[0]])[0] == ray_cells(pasted[[0]])[0] == ray_cells(base[[3]])[0]
    assert ray_cells(base[[2]])[0] == ray_cells(pasted[[1]])[0]
    xyz = np.concatenate([base, pasted])
    group = np.array([0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(visible(xyz, group, margin=0.25), [False, True, True, True, True, False, True])
    # a second pasted object behind the first is hidden by it too
    xyz2 = np.concatenate([xyz, [[12.0, 0.0, 0.0]]])
    assert not visible(xyz2, np.append(group, 2), margin=0.25)[-1]


def test_same_seed_same_bytes(sim6, synth_pipe, tmp_path):
    again = open_pipeline(Options(store=str(tmp_path), root=str(sim6), sets=SETS))
    again.run("synth")
    assert output_files(again.artifact("synth").path) == output_files(synth_pipe.artifact("synth").path)
    other = open_pipeline(Options(store=str(tmp_path), root=str(sim6), sets=SETS + ("synth.seed=7",)))
    other.run("synth")
    assert output_files(other.artifact("synth").path) != output_files(synth_pipe.artifact("synth").path)


def test_empty_database_and_missing_ground_give_zero_placements_and_a_note(sim6, synth_pipe, tmp_path):
    empty = open_pipeline(
        Options(store=str(synth_pipe.store.root), root=str(sim6), sets=SETS + ("objects.min_frames=1000",))
    )
    empty.run("synth")
    s = empty.artifact("synth").manifest()["summary"]
    assert s["n_accepted"] == 0 and "the object database is empty" in " ".join(s["notes"])
    no_ground = open_pipeline(
        Options(store=str(synth_pipe.store.root), root=str(sim6), sets=SETS + ("validmap.min_points=1000000",))
    )
    no_ground.run("synth")
    s = no_ground.artifact("synth").manifest()["summary"]
    assert s["n_accepted"] == 0 and "no base scan of this window has valid ground" in " ".join(s["notes"])


def test_synth_command_and_export(sim6, synth_pipe, tmp_path):
    store = str(synth_pipe.store.root)
    sets = [a for s in SETS[:2] for a in ("--set", s)]
    r = CliRunner().invoke(
        main,
        [
            "synth",
            "--root",
            str(sim6),
            "--store",
            store,
            "--mode",
            "paper",
            "--n-objects",
            "150",
            "--n-sequences",
            "2",
            "--length",
            "6",
            "--json",
            *sets,
        ],
    )
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    records = [synth_pipe.artifact("synth").unit_record(u)["stats"] for u in ("s000", "s001")]
    assert summary["mode"] == "paper" and summary["n_sequences"] == 2
    assert summary["n_sampled"] == sum(sum(st["per_scan"]["requested"]) for st in records)
    assert summary["n_accepted"] == len(set(_placements(synth_pipe, "s000")["instance"])) + len(
        set(_placements(synth_pipe, "s001")["instance"])
    )
    objects = [n for st in records for n in st["per_scan"]["objects"]]
    assert summary["objects_per_scan"] == pytest.approx(np.mean(objects)) and max(objects) <= 150
    out = tmp_path / "exp"
    r = CliRunner().invoke(
        main,
        [
            "export",
            "synth",
            "--root",
            str(sim6),
            "--store",
            store,
            "--out",
            str(out),
            *[a for s in SETS for a in ("--set", s)],
        ],
    )
    assert r.exit_code == 0, r.output
    from sft3d.data.semantickitti import SemanticKitti

    ds = SemanticKitti(out)
    assert ds.sequence_ids == ["s000", "s001"]
    seq = ds.sequence("s000")
    g = RaggedGroup(synth_pipe.artifact("synth").unit_dir("s000") / "scans.zarr")
    np.testing.assert_array_equal(seq.points("000002"), g.scan("points", 2))
    np.testing.assert_allclose(seq.pose("000000"), np.eye(4), atol=1e-9)
    gt = seq.labels("000002")
    np.testing.assert_array_equal(gt >> 16, np.where(g.scan("synthetic", 2), g.scan("label", 2), 0))
    seg = np.fromfile(out / "s000" / "000002.seg", dtype="<i4")
    np.testing.assert_array_equal(seg, g.scan("label", 2))


def test_min_area_box_by_hand():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (500, 2)) * [2.0, 0.5]
    c, s = np.cos(0.5), np.sin(0.5)
    rot = pts @ np.array([[c, s], [-s, c]]) + [3, 4]
    box = min_area_box(rot)
    assert box[:2] == pytest.approx([3, 4], abs=0.05) and box[2] == pytest.approx(4, abs=0.05)
    assert box[3] == pytest.approx(1, abs=0.05) and box[4] == pytest.approx(0.5, abs=0.01)
    assert points_in_box(rot, box, margin=1e-6).all()


def test_synthetic_sequences_read_through_the_dataset_interface(synth_pipe, tmp_path):
    from sft3d.app.evaluation import run_eval
    from sft3d.data.synthetic import SyntheticDataset

    art = synth_pipe.artifact("synth").path
    ds = SyntheticDataset(art)
    assert ds.sequence_ids == ["s000", "s001"]
    seq = ds.sequence("s000")
    g = RaggedGroup(art / "s000" / "scans.zarr")
    np.testing.assert_array_equal(seq.points("000003"), g.scan("points", 3))
    np.testing.assert_allclose(seq.pose("000000"), np.eye(4), atol=1e-9)
    gt = seq.labels("000003")
    np.testing.assert_array_equal(gt >> 16, np.where(g.scan("synthetic", 3), g.scan("label", 3), 0))
    # the pipeline runs on it, and the pasted objects score as exact ground truth
    pipe = open_pipeline(
        Options(
            store=str(tmp_path), root=str(art), dataset="synthetic", sets=("aggregate.window=3", "aggregate.stride=3")
        )
    )
    pipe.run("link")
    s = run_eval(pipe, "link", None).summary()
    seen = sum(
        len({i for i, n in zip(r["instance"], r["n_points"]) if n > 0})
        for r in (_placements(synth_pipe, "s000"), _placements(synth_pipe, "s001"))
    )
    assert s["n_gt"] == seen  # every pasted object that kept a point, and nothing else
    assert 0.0 < s["s_assoc_temp"] < 1.0  # pseudo-labels are not perfect
    # the ground truth's own ids score exactly 1 (labels and evaluation rules agree)
    from sft3d.eval.rules import evaluate, rules_for

    ds = pipe.dataset.open()
    truth = (
        (q, scan, (ds.sequence(q).labels(scan) >> 16).astype(np.int32))
        for q in ds.sequence_ids
        for scan in ds.sequence(q).scan_ids
    )
    perfect = evaluate(ds, truth, rules_for("synthetic")).scores()
    assert perfect["s_assoc_temp"] == pytest.approx(1.0) and perfect["iou_star"] == pytest.approx(1.0)


def test_what_synth_built_is_what_export_view_inspect_and_eval_read_without_repeating_options(
    sim6, synth_pipe, tmp_path
):
    """The README's flow: `sft3d synth --mode paper --n-objects N …` then `sft3d export synth --out DIR` with only
    the dataset options: the export is the synth just built (and says so), not the default one."""
    import shutil

    store = tmp_path / "store"
    shutil.copytree(synth_pipe.store.root, store)
    base = ["--root", str(sim6), "--store", str(store)]
    sets = [a for s in SETS[:2] for a in ("--set", s)]
    runner = CliRunner()
    out1 = tmp_path / "direct"
    args = ["synth", *base, "--mode", "paper", "--n-objects", "150", "--n-sequences", "2", "--length", "6"]
    args += ["--out", str(out1), *sets]
    r = runner.invoke(main, args)
    assert r.exit_code == 0, r.output
    assert f"exported 12 .seg files and 12 tree scans under {out1}" in r.output
    # paper mode tries each database object at most once per scan: an N_s beyond the database is said
    n_db = synth_pipe.artifact("objects").manifest()["summary"]["n_objects"]
    assert n_db < 150
    assert f"warning: N_s = 150 objects per scan asked for, the database holds {n_db}: every N_s ≥ {n_db}" in r.output

    out2 = tmp_path / "later"
    r = runner.invoke(main, ["export", "synth", "--out", str(out2), *base])
    assert r.exit_code == 0, r.output
    assert "note: synth: the artifact of your last run (--set aggregate.window=3" in r.output
    assert output_files(out2) == output_files(out1)
    g = RaggedGroup(synth_pipe.artifact("synth").unit_dir("s001") / "scans.zarr")
    np.testing.assert_array_equal(np.fromfile(out2 / "s001" / "000003.seg", dtype="<i4"), g.scan("label", 3))

    r = runner.invoke(main, ["inspect", "synth", "--json", *base])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.split("\n", 1)[1])["fingerprint"] == synth_pipe.fingerprint("synth")
    r = runner.invoke(main, ["view", "synth", "--scan", "2", "--out", str(tmp_path / "v.png"), *base])
    assert r.exit_code == 0 and "note: synth: the artifact of your last run" in r.output, r.output
    r = runner.invoke(main, ["eval", "--pred-stage", "link", "--json", *base])
    assert r.exit_code == 0, r.output
    # explicit options win: the default configuration's synth was never built
    r = runner.invoke(main, ["export", "synth", "--out", str(tmp_path / "x"), *base, "--set", "synth.seed=0"])
    assert r.exit_code == 1 and "synth is STALE" in r.output


def test_copy_paste_pastes_each_object_into_one_scan_only(synth_pipe, sim6, tmp_path):
    """synth.snippets=false (per-scan copy-paste, Table VIII's baseline): every pasted id is in exactly
    one scan, never overlapping another placed box there, with new ids as with PCSS."""
    store = tmp_path / "store"  # the shared store is read only: a copy, so only synth runs
    shutil.copytree(synth_pipe.store.root, store)
    pipe = open_pipeline(Options(root=str(sim6), store=str(store), sets=SETS + ("synth.snippets=false",)))
    assert pipe.run("synth")["link"] != "ran"
    pipe.run("synth")
    rows = _placements(pipe)
    assert rows["instance"], "nothing placed"
    scans_of: dict[int, set] = {}
    for inst, t, f in zip(rows["instance"], rows["scan"], rows["frame"]):
        scans_of.setdefault(inst, set()).add(t)
        assert f == 0  # the first frame of the object's snippet
    assert all(len(s) == 1 for s in scans_of.values())
    for t in set(rows["scan"]):
        idx = [i for i, s in enumerate(rows["scan"]) if s == t]
        b = _boxes(rows, idx)
        for i in range(len(b)):
            assert not overlaps(b[i], np.delete(b, i, axis=0)).any()


def test_the_default_synthetic_mode_is_the_one_measured_better():
    # docs/results/dev/synth_mode/synth_mode.md: scene mode trained the better model on the development sequence
    from sft3d.stages.synth import SynthParams

    assert SynthParams().mode == "scene"
    assert SynthParams(mode="paper").occlusion_on is False and SynthParams().occlusion_on is True


# -- the placement strategies (sft3d.ops.synthesis), on arrays alone ----------------------------------


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:2, 3] = [x, y]
    return pose


def _valid_square(half: int, cell: float = 1.0):
    """Every cell of [−half, half)² metres valid, ground at height 0."""
    from sft3d.ops.validmap import ValidMapLookup

    ij = np.arange(-int(half / cell), int(half / cell))
    cells = np.stack(np.meshgrid(ij, ij), -1).reshape(-1, 2).astype(np.int32)
    return ValidMapLookup(cells, np.zeros(len(cells), np.float32), cell)


def _scan_points() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four points (sensor frame): one ground point (label 0), two of segment 3, one of segment 5."""
    pts = np.array(
        [[0.1, 0.1, -1.7, 0.5], [0.2, 0.2, 0.0, 0.1], [0.3, 0.3, 0.5, 0.2], [1.1, -0.2, 0.3, 0.9]], np.float32
    )
    return pts, np.array([0, 3, 3, 5], np.int32), np.array([True, False, False, False])


def test_paper_strategy_keeps_the_base_ground_only_labelled_ground():
    from sft3d.ops.synthesis import PaperPlacement

    pts, lab, ground = _scan_points()
    b = PaperPlacement(n_objects=10, box_padding=0.1).base_scan(pts, lab, ground, _pose(10.0, 0.0, 0.0))
    np.testing.assert_array_equal(b.points, pts[:1])
    assert b.labels.dtype == np.int32 and b.labels.tolist() == [0]
    assert b.obstacles.shape == (0, 2)  # nothing to keep clear of: the paper pastes onto ground only


def test_scene_strategy_keeps_the_scene_and_rasterises_its_non_ground_points():
    from sft3d.ops.synthesis import ScenePlacement

    pts, lab, ground = _scan_points()
    strategy = ScenePlacement(n_objects=10, scale_range=(1.0, 1.0), ego_clearance=0.0, obstacle_cell=0.5)
    # a sensor at x = −10: the points' cells have x < 0 (the case below has x ≥ 0)
    b = strategy.base_scan(pts, lab, ground, _pose(-10.0, 0.0, 0.0))
    np.testing.assert_array_equal(b.points, pts)
    np.testing.assert_array_equal(b.labels, lab)
    # in the sequence frame the non-ground points lie at (−9.8, 0.2), (−9.7, 0.3): cell (−20, 0), and
    # (−8.9, −0.2): cell (−18, −1); the ground point (−9.9, 0.1) occupies nothing
    np.testing.assert_allclose(sorted(b.obstacles.tolist()), [[-9.75, 0.25], [-8.75, -0.25]])
    # a sensor at x = +10: non-ground points at (10.2, 0.2), (10.3, 0.3): cell (20, 0), and (11.1, −0.2):
    # cell (22, −1) — until synth's code version 3 these came back 2³² cells away (x − 2³²)
    b = strategy.base_scan(pts, lab, ground, _pose(10.0, 0.0, 0.0))
    np.testing.assert_allclose(sorted(b.obstacles.tolist()), [[10.25, 0.25], [11.25, -0.25]])


def test_bev_cell_keys_round_trip_in_every_quadrant():
    from sft3d.ops.bev import pack_cells, unpack_cells

    ij = np.array([[0, 0], [5, -3], [-5, 3], [-7, -9], [2**31 - 1, 2**31 - 1], [-(2**31), -(2**31)], [1, 0]])
    keys = pack_cells(ij)
    assert len(np.unique(keys)) == len(ij)
    np.testing.assert_array_equal(unpack_cells(keys), ij)


def test_nothing_to_place_or_nowhere_to_place_it_says_so_and_draws_nothing():
    from sft3d.ops.synthesis import ObjectSnippets, PaperPlacement, place_objects
    from sft3d.ops.validmap import ValidMapLookup

    pts, lab, ground = _scan_points()
    strategy = PaperPlacement(n_objects=7, box_padding=0.1)
    window = [strategy.base_scan(pts, lab, ground, np.eye(4))]
    one = ObjectSnippets([np.zeros((1, 5))], [np.eye(4)[None]], [np.zeros(2)])
    rng = np.random.default_rng(0)
    empty = place_objects(strategy, ObjectSnippets([], [], []), window, [_valid_square(5)], rng, 1)
    assert (empty.placements, empty.n_sampled) == ([], 0)
    assert empty.notes == ["the object database is empty: no objects placed"]
    no_ground = ValidMapLookup(np.zeros((0, 2), np.int32), np.zeros(0, np.float32), 1.0)
    nowhere = place_objects(strategy, one, window, [no_ground], rng, 1)
    assert nowhere.placements == [] and nowhere.n_sampled == 7 and nowhere.requested is None
    assert nowhere.notes == ["no base scan of this window has valid ground: no objects placed"]
    assert rng.integers(0, 2**32) == np.random.default_rng(0).integers(0, 2**32)  # the stream is untouched


def test_paper_strategy_pastes_where_recorded_relative_to_the_sensor_and_counts_per_scan():
    from sft3d.ops.synthesis import ObjectSnippets, PaperPlacement, place_objects

    # an object recorded 10 m ahead of a sensor at (100, 0) heading +y, standing still for 3 frames
    src = _pose(100.0, 0.0, np.pi / 2)
    boxes = np.tile([100.0, 10.0, 4.0, 2.0, np.pi / 2], (3, 1))
    objects = ObjectSnippets([boxes], [np.repeat(src[None], 3, 0)], [np.array([100.0, 10.0])])
    pts, lab, ground = _scan_points()
    for snippets, frames in ((True, 3), (False, 1)):
        strategy = PaperPlacement(n_objects=1, box_padding=0.1, snippets=snippets)
        window = [strategy.base_scan(pts, lab, ground, _pose(0.0, 0.0, 0.0)) for _ in range(3)]
        placed = place_objects(strategy, objects, window, [_valid_square(50)] * 3, np.random.default_rng(1), 4)
        assert placed.notes == []
        first = placed.placements[0]
        assert first.instance == 4 and len(first.boxes) == frames
        # 10 m straight ahead of the base sensor (heading +x): the recorded place relative to the sensor
        np.testing.assert_allclose(first.boxes[:, :2], np.tile([10.0, 0.0], (frames, 1)), atol=1e-9)
        np.testing.assert_allclose(first.transform, np.eye(4) @ np.linalg.inv(src), atol=1e-12)
        # one object in the database: tried once per scan it is not already in, accepted once
        assert placed.n_sampled == int(placed.requested.sum())
        assert placed.accepted.sum() == len(placed.placements)
    many = PaperPlacement(n_objects=5, box_padding=0.1)
    assert place_objects(many, objects, window, [_valid_square(50)] * 3, np.random.default_rng(1), 4).notes == [
        "N_s = 5 objects per scan asked for, the database holds 1: every N_s ≥ 1 places the same objects"
    ]


def test_scene_strategy_lands_objects_on_valid_cells_clear_of_the_scene_and_samples_with_replacement():
    from sft3d.ops.boxes import points_in_box
    from sft3d.ops.synthesis import ObjectSnippets, ScenePlacement, place_objects

    # two 1 × 1 m objects of 2 frames, in their object frame (the first frame's box centre at the origin)
    boxes = [np.array([[0.0, 0.0, 1.0, 1.0, 0.0], [0.5, 0.0, 1.0, 1.0, 0.0]])] * 2
    pts, lab, ground = _scan_points()
    for snippets in (True, False):
        strategy = ScenePlacement(
            n_objects=30, scale_range=(0.9, 1.1), ego_clearance=2.0, obstacle_cell=0.5, snippets=snippets
        )
        # the sensor at (−4, 0): its scene's two occupied cells have centres (−3.75, 0.25), (−2.75, −0.25)
        window = [strategy.base_scan(pts, lab, ground, _pose(-4.0, 0.0, 0.0)) for _ in range(4)]
        np.testing.assert_allclose(sorted(window[0].obstacles.tolist()), [[-3.75, 0.25], [-2.75, -0.25]])
        valid = [_valid_square(8)] * 4
        placed = place_objects(strategy, ObjectSnippets(boxes), window, valid, np.random.default_rng(2), 9)
        assert placed.notes == ["30 objects asked for, the database holds 2: sampled with replacement"]
        assert placed.n_sampled == 30 and placed.requested is None
        assert len(placed.placements) + sum(placed.reasons.values()) == 30
        assert len(placed.placements) > 0
        assert [pl.instance for pl in placed.placements] == list(range(9, 9 + len(placed.placements)))
        for pl in placed.placements:
            assert len(pl.boxes) == (2 if snippets else 1)
            assert 0.9 <= pl.scale <= 1.1
            for f in range(max(0, -pl.t0), min(len(pl.boxes), 4 - pl.t0)):
                box = pl.boxes[f]
                assert valid[0].query(box[None, :2])[0][0]
                assert not points_in_box(np.array([[-4.0, 0.0]]), box, margin=2.0)[0]  # clear of the sensor
                assert not points_in_box(window[0].obstacles, box, margin=0.25).any()  # clear of the scene
