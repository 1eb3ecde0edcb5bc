"""Shared fixtures: the real SemanticKITTI scans (skipped when absent), small SemanticKITTI trees
written on the fly, and ONE simulated sequence with a finished pipeline that the pseudo-label,
synthesis, picture and golden tests share (built once per session)."""

from __future__ import annotations

import os

# before torch is imported anywhere (see sft3d/train/__init__.py)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from kitti_tree import write_kitti_tree
from slurm_cluster import slurm, slurm_cluster  # noqa: F401  (fixtures: a real SLURM on this host)

REPO = Path(__file__).resolve().parents[1]
SHARED_KITTI = REPO.parent / "shared" / "data" / "semkitti-seq00-0to5"


@pytest.fixture(scope="session")
def real_kitti() -> Path:
    """The six real labelled SemanticKITTI scans of ../shared/data (read in place, never copied)."""
    if not (SHARED_KITTI / "sequences" / "00" / "velodyne").is_dir():
        pytest.skip(f"real SemanticKITTI scans not found at {SHARED_KITTI} (../shared/data is absent)")
    return SHARED_KITTI


# The default small run (6 simulated scans, 3-scan windows, two 6-scan paper-mode synthetic
# sequences): the golden digests' settings, one definition (tests/golden/digests.py SIM_SETS)
sys.path.insert(0, str(REPO / "tests" / "golden"))
from digests import SIM_SETS as SIM6_SETS  # noqa: E402


@pytest.fixture(scope="session")
def sim6(tmp_path_factory) -> Path:
    """1 simulated sequence of 6 scans (seed 3), a SemanticKITTI tree with exact labels."""
    from sft3d.sim.writer import simulate

    root = tmp_path_factory.mktemp("sim6")
    simulate(root, n_sequences=1, n_scans=6, seed=3)
    return root


@pytest.fixture(scope="session")
def sim6_pipeline(sim6, tmp_path_factory):
    """The finished pipeline (every stage through synth) on ``sim6`` with ``SIM6_SETS``. Read only:
    a test that changes a store makes its own."""
    from sft3d.app.project import Options, open_pipeline

    pipe = open_pipeline(Options(store=str(tmp_path_factory.mktemp("sim6-store")), root=str(sim6), sets=SIM6_SETS))
    pipe.run("synth")
    return pipe


# The small training runs the training tests share (on ``sim8``): 4-scan windows, two 4-scan
# synthetic sequences, half the steps on single scans, a checkpoint every 2 steps.
TRAIN_SETS = (
    "aggregate.window=4",
    "aggregate.stride=4",
    "synth.n_objects=100",
    "synth.length=4",
    "train.stage1_fraction=0.5",
    "train.checkpoint_every=2",
)


@pytest.fixture(scope="session")
def sim8(tmp_path_factory) -> Path:
    """1 simulated sequence of 8 scans (seed 5): what the training tests train on. Read only."""
    from sft3d.sim.writer import simulate

    root = tmp_path_factory.mktemp("sim8")
    simulate(root, n_sequences=1, n_scans=8, seed=5)
    return root


def sim_args(root, store, sets) -> list[str]:
    """``--dataset sim --root ROOT --store STORE`` and a ``--set`` per item of ``sets``."""
    return ["--dataset", "sim", "--root", str(root), "--store", str(store), *[a for s in sets for a in ("--set", s)]]


@pytest.fixture(scope="session")
def small_tree(tmp_path_factory) -> Path:
    """3 sequences × 4 scans of a simple scene (flat ground and boxes), labelled, with poses."""
    root = tmp_path_factory.mktemp("kitti")
    write_kitti_tree(root, n_sequences=3, n_scans=4, seed=1)
    return root


@pytest.fixture
def fresh_tree(tmp_path) -> Path:
    """A small tree private to one test (for tests that damage files)."""
    root = tmp_path / "data"
    write_kitti_tree(root, n_sequences=2, n_scans=3, seed=2)
    return root


def run_sft3d(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """The real console entry point in a subprocess."""
    env = dict(os.environ)
    env.pop("COLUMNS", None)
    return subprocess.run(
        [sys.executable, "-m", "sft3d.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=timeout, env=env
    )


def output_files(artifact_dir: Path) -> dict[str, bytes]:
    """The data files of an artifact (not records with timings, locks or temporaries) by relative path."""
    out = {}
    for p in sorted(artifact_dir.rglob("*")):
        rel = p.relative_to(artifact_dir)
        if p.is_dir() or rel.parts[0] in (".tmp", ".locks"):
            continue
        if p.name in ("unit.json", "manifest.json", "fingerprint.json"):
            continue
        out[str(rel)] = p.read_bytes()
    return out


def only_artifact(store: Path, stage: str) -> Path:
    dirs = [d for d in (store / stage).iterdir() if d.is_dir()]
    assert len(dirs) == 1, dirs
    return dirs[0]


@pytest.fixture
def rng():
    return np.random.default_rng(0)
