"""One simulated scene written in all three layouts (SemanticKITTI, nuScenes v1.0-mini, PandaSet) with
the same sensor and rate reads back as the same points in the same sensor frames, the same ground
truth, and — with the same stage parameters — the same pseudo-labels and scores through each adapter."""

from __future__ import annotations

import numpy as np
import pytest

from sft3d.app.common import point_values
from sft3d.config import FileConfig, parse_set, resolve_params
from sft3d.data import EvalRules, dataset_ref
from sft3d.eval.rules import FILTER_POINTS, add_scan
from sft3d.ops.association import AssociationEval
from sft3d.pipeline import Pipeline, Store
from sft3d.sim.nuscenes_writer import simulate_nuscenes
from sft3d.sim.pandaset_writer import simulate_pandaset
from sft3d.sim.sensor import SensorModel
from sft3d.sim.writer import simulate
from sft3d.stages import all_stages

N_SCANS = 6
SEED = 3
SEQ = {"semantickitti": "00", "nuscenes": "scene-0000", "pandaset": "000"}
SETS = ("aggregate.window=3", "aggregate.stride=3")
# the rules of no dataset in particular: nothing ignored, 0 and −1 "no instance"; the three datasets'
# own rules differ (which classes are dropped, whether a predicted 0 counts), so scores under them
# differ by design and only a common rule compares the adapters
COMMON_RULES = EvalRules(ignore_classes=(), no_instance=(0, -1))


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """The scene of (seed 3, sequence 0) at 10 Hz with the HDL-64E-like sensor in each layout, every
    nuScenes sweep a key frame (so that every scan is labelled in all three)."""
    root = tmp_path_factory.mktemp("layouts")
    simulate(root / "semantickitti", 1, N_SCANS, SEED)
    simulate_nuscenes(root / "nuscenes", 1, N_SCANS, SEED, sensor=SensorModel(), dt=0.1, key_every=1)
    simulate_pandaset(root / "pandaset", 1, N_SCANS, SEED, sensor=SensorModel(), gt_sensor=False, dt=0.1)
    return root


@pytest.fixture(scope="module")
def pipelines(layouts, tmp_path_factory):
    """ground → link through each adapter, with the same parameters (the sim preset's and SETS)."""
    params = resolve_params("sim", FileConfig(), parse_set(SETS))
    out = {}
    for name in SEQ:
        ref = dataset_ref(name, layouts / name, None)
        pipe = Pipeline(Store(tmp_path_factory.mktemp(f"store-{name}")), all_stages(), dict(params), ref)
        pipe.run("link")
        out[name] = pipe
    return out


def sequences(layouts):
    return {name: dataset_ref(name, layouts / name, None).open().sequence(seq) for name, seq in SEQ.items()}


def test_same_points_in_the_same_sensor_frames(layouts):
    seqs = sequences(layouts)
    kitti = seqs["semantickitti"]
    for name, seq in seqs.items():
        assert len(seq.scan_ids) == N_SCANS, name
        for a, b in zip(kitti.scan_ids, seq.scan_ids):
            pa, pb = kitti.points(a), seq.points(b)
            assert pa.shape == pb.shape and pb.dtype == np.float32, name
            expected = pa[:, :3]
            if name == "pandaset":
                # stored in the world frame, back through the inverse pose: the same float32 values,
                # except that coordinates within a nanometre of 0 (the simulator's azimuth-0 column
                # has y ≈ 6e-16) come back as exactly 0 (see PandaSetSequence.points)
                expected = np.where(np.abs(expected) < 1e-9, np.float32(0), expected)
            assert np.array_equal(pb[:, :3], expected), name
            # nuScenes and PandaSet store intensity as 0–255: scaled back to [0, 1]
            np.testing.assert_allclose(pb[:, 3], pa[:, 3], rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(seq.pose(b), kitti.pose(a), atol=1e-9)
            assert seq.time(b) == pytest.approx(kitti.time(a), abs=1e-6)


def same_instances(x: np.ndarray, y: np.ndarray) -> bool:
    """Two uint32 labellings have the same ground-truth instances up to their ids: the same points
    have none, and the pairs (x id, y id) are as many as the ids of either (a one-to-one renaming)."""
    ix = np.where((x >> 16) != 0, x.astype(np.int64), 0)
    iy = np.where((y >> 16) != 0, y.astype(np.int64), 0)
    n_pairs = len(np.unique(np.stack([ix, iy]), axis=1)[0])
    return bool(np.array_equal(ix == 0, iy == 0)) and len(np.unique(ix)) == len(np.unique(iy)) == n_pairs


def test_same_ground_truth_instances(layouts):
    seqs = sequences(layouts)
    kitti = seqs["semantickitti"]
    for a, b, c in zip(kitti.scan_ids, seqs["nuscenes"].scan_ids, seqs["pandaset"].scan_ids):
        la = kitti.labels(a)
        lb, lc = seqs["nuscenes"].labels(b), seqs["pandaset"].labels(c)
        # nuScenes-panoptic from the exact instances: the same partition of the points
        assert same_instances(la, lb)
        # PandaSet instances come from cuboids (points inside a box get its track): the boxes are drawn
        # around each thing's points, so they hold exactly its points but the odd stray return
        inst_a, inst_c = (la >> 16) > 0, (lc >> 16) > 0
        assert (inst_a & ~inst_c).sum() == 0  # every instance point is in its box
        assert (inst_c & ~inst_a).sum() <= 3  # an outlier or sidewalk point inside a box
        both = inst_a & inst_c
        assert same_instances(la[both], lc[both])


def test_same_pseudo_labels_and_scores_through_each_adapter(pipelines):
    values = {name: {(seq, scan): v for seq, scan, v in point_values(pipe, "link")} for name, pipe in pipelines.items()}
    kitti = list(values["semantickitti"].values())
    assert len(kitti) == N_SCANS and max(int(v.max()) for v in kitti) > 5  # segments were found
    for name in ("nuscenes", "pandaset"):
        assert [np.array_equal(a, b) for a, b in zip(kitti, values[name].values())] == [True] * N_SCANS, name
    scores = {}
    for name, pipe in pipelines.items():
        seq = pipe.dataset.open().sequence(SEQ[name])
        acc = AssociationEval(min_points=(0, FILTER_POINTS))
        for (seq_id, scan), pred in values[name].items():
            # the instance bits only: SemanticKITTI's moving classes make a car that starts moving a
            # second instance of its full label, nuScenes' and PandaSet's classes do not
            instances = seq.labels(scan) & np.uint32(0xFFFF0000)
            add_scan(acc, COMMON_RULES, seq_id, instances, pred)
        scores[name] = acc.scores()
    assert scores["semantickitti"]["s_assoc_temp"] > 0.2
    # equal (to the last bits: the sums run in the order of the ids, which differ between formats)
    assert scores["nuscenes"] == pytest.approx(scores["semantickitti"], rel=1e-12)
    for k, v in scores["semantickitti"].items():  # PandaSet: up to 3 stray points per scan in a box
        assert scores["pandaset"][k] == pytest.approx(v, abs=2e-3), k


@pytest.mark.parametrize("fmt, n_scans, n_files", [("nuscenes", 3, 3 + 1 + 14 + 1 + 1), ("pandaset", 1, 3 + 3 + 1)])
def test_simulate_format_writes_the_same_bytes_for_the_same_seed(tmp_path, fmt, n_scans, n_files):
    from click.testing import CliRunner

    from sft3d.cli import main

    outs = []
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        args = ["simulate", "--out", str(tmp_path / name), "--format", fmt, "--scans", str(n_scans)]
        r = CliRunner().invoke(main, [*args, "--seed", str(seed), "-q"])
        assert r.exit_code == 0 and f"({fmt} layout)" in r.output, r.output
        outs.append(
            {p.relative_to(tmp_path / name): p.read_bytes() for p in (tmp_path / name).rglob("*") if p.is_file()}
        )
    # nuScenes: 3 sweeps, 1 panoptic file (one key frame), 14 tables, 1 map; PandaSet: a frame's 3 pickles,
    # 3 json; and the manifest sft3d-sim.json (seed, sequences, scans) in both
    assert len(outs[0]) == n_files and outs[0] == outs[1]
    assert outs[0] != outs[2]
