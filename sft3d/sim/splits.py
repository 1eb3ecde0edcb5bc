"""The simulated sequences' three kinds, declared once: training, development and test.

Every choice (a parameter, a recipe, a default) is made on the development sequence; the test
sequences only score finished recipes, so a number reported on them has not been tuned on. A
simulated sequence is identified by (seed, index): the generator seeds each one with
``[seed, index, …]``, so splits with different seeds never share a sequence. The six real
SemanticKITTI scans in ``../shared/data`` are a second test set.

``sft3d simulate --split NAME`` writes a split to its folder with a manifest (:data:`MANIFEST`);
``make sim``, ``make sim-dev`` and ``make sim-test`` call it. A fourth split, ``kitti00``, is for
measuring, not for choosing or scoring: one sequence of SemanticKITTI 00's length (4,541 scans) along
its trajectory (``../shared/data``'s ``poses_full.txt``), what ``benchmarks/scale.py`` runs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

MANIFEST = "sft3d-sim.json"  # what `sft3d simulate` wrote into a folder: format, seed, sequences, scans, split


@dataclass(frozen=True)
class Split:
    """One kind of simulated data: ``n_sequences`` × ``n_scans`` scans of ``seed`` in ``folder``."""

    name: str
    seed: int
    n_sequences: int
    n_scans: int
    folder: str
    use: str
    trajectory: str | None = None  # a KITTI poses.txt to drive along (path from the repo), else a generated street
    calib: str | None = None  # the calib.txt with its Tr

    def sequences(self) -> set[tuple[int, int]]:
        """The (seed, index) of each of its sequences."""
        return {(self.seed, k) for k in range(self.n_sequences)}


# 3 × 120: trained on three sequences, the default recipe's model scored +3.5 ± 2.6 S_assoc^temp (×100)
# higher on the development sequence than on one, the other scores within their spread
# (docs/results/dev/training_data/training_data.md); sequence 00 is the one the earlier 1 × 120 declaration held
TRAINING = Split(
    "training", 0, 3, 120, "data/sim", "pseudo-labels, the object database, synthetic sequences and training"
)
DEVELOPMENT = Split("development", 100, 1, 120, "data/sim_dev", "every choice: parameters, recipes, defaults")
TEST = Split("test", 200, 3, 120, "data/sim_test", "scores finished recipes only; no choice is made on it")
KITTI00_POSES = "../shared/data/semkitti-seq00-0to5/sequences/00"
KITTI00 = Split(
    "kitti00",
    300,
    1,
    4541,
    "data/sim_kitti00",
    "measuring at SemanticKITTI 00's length along its trajectory (benchmarks/scale.py); no choice, no score",
    trajectory=f"{KITTI00_POSES}/poses_full.txt",
    calib=f"{KITTI00_POSES}/calib.txt",
)
SPLITS = {s.name: s for s in (TRAINING, DEVELOPMENT, TEST, KITTI00)}


def manifest(
    fmt: str, seed: int, n_sequences: int, n_scans: int, split: str | None, trajectory: dict | None = None
) -> dict:
    """What a simulated folder holds; ``trajectory`` (driven along a poses file): its ``poses_blake2b``
    (hex digest of the file's bytes), ``start`` row and file ``name``."""
    record = {"format": fmt, "seed": seed, "n_sequences": n_sequences, "n_scans": n_scans, "split": split}
    if trajectory is not None:
        record["trajectory"] = trajectory
    return record


def trajectory_record(poses: Path, start: int) -> dict:
    """The manifest's ``trajectory`` entry for driving along ``poses`` from row ``start``."""
    import hashlib

    digest = hashlib.blake2b(Path(poses).read_bytes(), digest_size=16).hexdigest()
    return {"name": Path(poses).name, "start": start, "poses_blake2b": digest}


def _same_trajectory(record: dict, split: Split) -> bool:
    held = record.get("trajectory")
    if split.trajectory is None or held is None:
        return split.trajectory is None and held is None
    poses = Path(split.trajectory)
    return poses.is_file() and isinstance(held, dict) and held == trajectory_record(poses, 0)


def write_manifest(out: Path, record: dict) -> None:
    """Written last (aside, then renamed): a folder with a manifest holds every sequence it names."""
    tmp = Path(out) / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    tmp.replace(Path(out) / MANIFEST)


def read_manifest(root: Path) -> dict | None:
    """The folder's manifest, or None (written by hand, by an older sft3d, or not simulated)."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def split_of(root: Path) -> str | None:
    """The declared split a folder holds, by its manifest (None: unknown or not a declared one)."""
    record = read_manifest(root)
    if record is None:
        return None
    for split in SPLITS.values():
        if record.get("seed") == split.seed and record.get("n_sequences") == split.n_sequences:
            if record.get("n_scans") == split.n_scans and record.get("format") == "semantickitti":
                if _same_trajectory(record, split):
                    return split.name
    return None


def describe() -> str:
    """One line per split (for help texts and the docs)."""
    return "\n".join(
        f"{s.name}: seed {s.seed}, {s.n_sequences} × {s.n_scans} scans"
        + (f" along {s.trajectory}" if s.trajectory else "")
        + f" in {s.folder} ({s.use})"
        for s in SPLITS.values()
    )


def as_dict() -> dict[str, dict]:
    return {name: asdict(s) for name, s in SPLITS.items()}
