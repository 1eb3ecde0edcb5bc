"""The dataset registry: presets, evaluation rules, and a new adapter added as one file at run time."""

from __future__ import annotations

import os
import sys
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner

from sft3d.cli import main
from sft3d.data import registry
from sft3d.errors import ConfigError

TOY_MODULE = '''
"""A toy format: <root>/<seq>/points_NNN.npy ((N, 4) float32, sensor frame) and poses.npy ((S, 4, 4))."""
from pathlib import Path

import numpy as np

from sft3d.data.base import Dataset, EvalRules, Sequence
from sft3d.data.registry import Adapter, register


class ToySequence(Sequence):
    def __init__(self, root, seq_id, on_bad_scan="fail"):
        super().__init__()
        self.id, self.dir, self.on_bad_scan = seq_id, Path(root) / seq_id, on_bad_scan
        self.scan_ids = sorted(p.stem.split("_")[1] for p in self.dir.glob("points_*.npy"))
        self._poses = np.load(self.dir / "poses.npy")
        self.has_labels = False

    def points(self, scan):
        return np.load(self.scan_file(scan))

    def labels(self, scan):
        return None

    def pose(self, scan):
        return self._poses[self.scan_ids.index(scan)]

    def time(self, scan):
        return 0.1 * self.scan_ids.index(scan)

    def scan_file(self, scan):
        return self.dir / f"points_{scan}.npy"

    def label_file(self, scan):
        return self.dir / f"labels_{scan}.npy"

    def n_points(self, scan):
        return len(np.load(self.scan_file(scan), mmap_mode="r"))


class ToyDataset(Dataset):
    name = "toy"

    def __init__(self, root, sequences=None, on_bad_scan="fail"):
        self.root = Path(root)
        self.on_bad_scan = on_bad_scan
        self.sequence_ids = list(sequences) if sequences else sorted(d.name for d in self.root.iterdir() if d.is_dir())

    def sequence(self, seq_id):
        return ToySequence(self.root, seq_id, self.on_bad_scan)


ADAPTER = register(Adapter(
    name="toy", dataset=ToyDataset,
    presets={"toy": {"aggregate": {"window": 2, "stride": 2, "voxel": 0.2},
                     "cluster": {"min_cluster_size": 5, "min_points": 5}}},
    rules={"*": EvalRules(ignore_classes=(), no_instance=(0, -1))},
), __name__)
'''


def _write_toy_data(root, n_scans=4, seed=0):
    """A flat ground plane and two boxes, seen from a sensor 1.7 m up that moves 0.5 m per scan."""
    rng = np.random.default_rng(seed)
    seq = root / "00"
    seq.mkdir(parents=True)
    poses = []
    for i in range(n_scans):
        g = np.column_stack([rng.uniform(-20, 20, (4000, 2)), np.full(4000, -1.7)])
        boxes = [
            np.column_stack([rng.uniform(c - 0.8, c + 0.8, (400, 2)), rng.uniform(-1.7, 0.0, 400)]) for c in (6.0, -8.0)
        ]
        pts = np.concatenate([g] + boxes)
        pts = np.column_stack([pts, rng.uniform(0, 1, len(pts))]).astype(np.float32)
        np.save(seq / f"points_{i:03d}.npy", pts)
        T = np.eye(4)
        T[0, 3] = 0.5 * i
        poses.append(T)
        # boxes are static in the world: shift them back into the moving sensor frame
        pts[len(g) :, 0] -= 0.5 * i
        np.save(seq / f"points_{i:03d}.npy", pts)
    np.save(seq / "poses.npy", np.array(poses))


@pytest.fixture
def toy_adapter(tmp_path, monkeypatch):
    plugin = tmp_path / "plugins"
    plugin.mkdir()
    (plugin / "sft3d_toy_adapter.py").write_text(textwrap.dedent(TOY_MODULE))
    monkeypatch.syspath_prepend(str(plugin))
    # worker processes and subprocesses find it through the environment, as a user's plugin would be
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(plugin), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv(registry.ENV_MODULES, "sft3d_toy_adapter")
    yield "sft3d_toy_adapter"
    registry._ADAPTERS.pop("toy", None)
    registry._MODULES.pop("toy", None)
    registry._scanned = False
    sys.modules.pop("sft3d_toy_adapter", None)


def test_builtin_presets_and_rules_come_from_their_adapters():
    presets = registry.presets()
    assert {"semantickitti", "sim", "synthetic", "nuscenes", "pandaset"} <= set(presets)
    assert presets["sim"].adapter.name == "semantickitti"  # a preset, not a special case
    assert presets["nuscenes"].params["ground"]["sensor_height"] == 1.84
    assert presets["semantickitti"].rules.no_instance == (0, -1)
    assert presets["nuscenes"].rules.no_instance == (-1,)
    assert presets["pandaset"].rules.no_instance == ()
    with pytest.raises(ConfigError, match="unknown dataset 'kitti360'"):
        registry.preset("kitti360")


def test_a_toy_adapter_in_one_new_file_runs_link(toy_adapter, tmp_path):
    root = tmp_path / "toydata"
    _write_toy_data(root)
    store = tmp_path / "store"
    args = ["--dataset", "toy", "--root", str(root), "--store", str(store)]
    r = CliRunner().invoke(main, ["run", "link", "-q", *args])
    assert r.exit_code == 0, r.output
    assert "link: complete" in r.output
    r = CliRunner().invoke(main, ["inspect", "link", "--json", *args])
    assert r.exit_code == 0, r.output
    import json

    info = json.loads(r.output)
    assert info["manifest"]["dataset"]["adapter"] == "toy"
    assert info["manifest"]["summary"]["n_tracks"] >= 2  # the two boxes
    # the same run in worker processes: they find the plugin through $SFT3D_ADAPTERS
    r = CliRunner().invoke(main, ["run", "link", "-q", "-j", "2", "--set", "link.min_points=6", *args])
    assert r.exit_code == 0, r.output
