"""``sft3d simulate``: simulated LiDAR sequences written as a SemanticKITTI tree, a nuScenes
``v1.0-mini`` or a PandaSet folder (the same kind of street, each with its dataset's sensor)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..sim.splits import (
    MANIFEST,
    SPLITS,
    Split,
    manifest,
    read_manifest,
    split_of,
    trajectory_record,
    write_manifest,
)

FORMATS = ("semantickitti", "nuscenes", "pandaset")


def simulate(
    out_dir: Path,
    n_sequences: int = 1,
    n_scans: int = 120,
    seed: int = 0,
    trajectory: str | None = None,
    calib: str | None = None,
    start: int = 0,
    progress: Callable[[int, int, str], None] | None = None,
    fmt: str = "semantickitti",
    split: str | None = None,
    first: int = 0,
) -> list[str]:
    """Write the sequences; ``progress(done, total, sequence)`` after each scan. Returns the sequence
    ids. ``first`` (SemanticKITTI, a generated street): the sequences before it are there already."""
    from ..errors import ConfigError
    from ..sim.writer import read_kitti_trajectory

    if fmt not in FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if n_sequences < 1 or n_scans < 1:
        raise ConfigError("--n-sequences and --scans must be at least 1")
    traj = (
        read_kitti_trajectory(Path(trajectory), Path(calib) if calib else None, start, n_scans) if trajectory else None
    )
    total = (n_sequences - first) * n_scans
    done = [0]

    def on_scan(seq_id, i):
        done[0] += 1
        if progress is not None:
            progress(done[0], total, seq_id)

    if fmt == "nuscenes":
        from ..sim.nuscenes_writer import simulate_nuscenes

        ids = simulate_nuscenes(Path(out_dir), n_sequences, n_scans, seed, traj, on_scan)
    elif fmt == "pandaset":
        from ..sim.pandaset_writer import simulate_pandaset

        ids = simulate_pandaset(Path(out_dir), n_sequences, n_scans, seed, traj, on_scan)
    else:
        from ..sim.writer import simulate as write_sim

        ids = write_sim(Path(out_dir), n_sequences, n_scans, seed, traj, on_scan, first=0 if traj else first)
    # the manifest says which sequences these are (for a trajectory: which poses file, by its digest)
    along = trajectory_record(Path(trajectory), start) if trajectory else None
    write_manifest(Path(out_dir), manifest(fmt, seed, n_sequences, n_scans, split, along))
    return ids


def held_dataset(out: Path) -> str | None:
    """What dataset ``out`` holds already (a description naming it), or None (missing, empty, or
    holding no dataset): ``simulate`` writing over one would replace its scans without a word."""
    out = Path(out)
    if not out.is_dir():
        return None
    record = read_manifest(out)
    if record is not None:
        return (
            f"a simulated {record.get('format')} dataset (seed {record.get('seed')}, "
            f"{record.get('n_sequences')} × {record.get('n_scans')} scans)"
        )
    seqs = sorted(p.name for p in (out / "sequences").glob("*") if (p / "velodyne").is_dir())
    if seqs:
        return f"a SemanticKITTI tree (sequences {', '.join(seqs[:6])}{' …' if len(seqs) > 6 else ''})"
    if any(out.glob("v1.0-*")):
        return "a nuScenes tree (" + ", ".join(sorted(p.name for p in out.glob("v1.0-*"))) + ")"
    scenes = sorted(p.name for p in out.iterdir() if (p / "lidar").is_dir())
    if scenes:
        return f"a PandaSet tree (scenes {', '.join(scenes[:6])}{' …' if len(scenes) > 6 else ''})"
    return None


def check_out(out: Path, force: bool) -> str:
    """Refuse (one line) to write into a folder that holds a dataset unless ``force``; with it, the
    note saying what is replaced ("" when nothing is)."""
    from ..errors import ConfigError

    held = held_dataset(out)
    if held is None:
        return ""
    if not force:
        raise ConfigError(
            f"{out}: already holds {held}; simulating into it would overwrite its scans (and make every "
            "artifact built from it stale): choose another --out, or pass --force to replace it"
        )
    return f"{out}: --force: replacing {held} (scans of sequences not written again stay as they are)"


def split_settings(name: str, out_dir: str | None) -> tuple[Path, Split]:
    """The declared split ``name`` and the folder it goes to (``out_dir``, else its own folder)."""
    from ..errors import ConfigError

    if name not in SPLITS:
        raise ConfigError(f"--split {name!r}: one of {', '.join(SPLITS)}")
    split = SPLITS[name]
    for what in (split.trajectory, split.calib):
        if what is not None and not Path(what).is_file():
            raise ConfigError(
                f"--split {name}: drives along {what}, which is not there (the shared data beside the repo, "
                "../shared/data; run from the repo's root)"
            )
    return Path(out_dir or split.folder), split


def split_present(out: Path, split: Split) -> bool:
    """True when ``out`` already holds ``split`` (by its manifest); a ConfigError when it holds
    something else, so a folder of other sequences is never taken for this split."""
    return sequences_present(out, split) == split.n_sequences


def sequences_present(out: Path, split: Split) -> int:
    """How many of ``split``'s sequences ``out`` holds: all of them, the first k of them (the split
    grew: the same seed and scans, fewer sequences, by the manifest), or none (empty or missing); a
    ConfigError when it holds something else."""
    from ..errors import ConfigError

    if not out.exists() or not any(out.iterdir()):
        return 0
    if split_of(out) == split.name:
        return split.n_sequences
    record = read_manifest(out)
    if record is not None and _earlier_version(record, split, out):
        return int(record["n_sequences"])
    if record is None and split.trajectory is None and _holds_split(out, split):  # before manifests: adopted
        write_manifest(out, manifest("semantickitti", split.seed, split.n_sequences, split.n_scans, split.name))
        return split.n_sequences
    held = (
        f"seed {record.get('seed')}, {record.get('n_sequences')} × {record.get('n_scans')} scans"
        if record
        else f"no {MANIFEST}: not written by `sft3d simulate --split`"
    )
    raise ConfigError(
        f"{out}: holds other data than the {split.name} split ({held}); remove the folder, or give another --out"
    )


def _earlier_version(record: dict, split: Split, out: Path) -> bool:
    """The manifest names the first sequences of ``split`` (same seed and scans, fewer sequences) and
    the folder holds exactly those."""
    n = record.get("n_sequences")
    same = record.get("format") == "semantickitti" and record.get("seed") == split.seed
    if not (same and record.get("n_scans") == split.n_scans and isinstance(n, int) and 0 < n < split.n_sequences):
        return False
    root = out / "sequences"
    return root.is_dir() and sorted(p.name for p in root.iterdir()) == [f"{k:02d}" for k in range(n)]


def _holds_split(out: Path, split: Split) -> bool:
    """``out`` has exactly the split's sequences and scans, and each sequence's scan 0 is the bytes
    the split's seed renders (checked by rendering that one scan)."""
    from ..sim.writer import first_scan_bytes

    root = out / "sequences"
    ids = [f"{k:02d}" for k in range(split.n_sequences)]
    if not root.is_dir() or sorted(p.name for p in root.iterdir()) != ids:
        return False
    for k, seq_id in enumerate(ids):
        d = root / seq_id
        if len(list((d / "velodyne").glob("*.bin"))) != split.n_scans:
            return False
        points, labels = first_scan_bytes(split.seed, k, split.n_scans)
        try:
            if (d / "velodyne" / "000000.bin").read_bytes() != points or (
                d / "labels" / "000000.label"
            ).read_bytes() != labels:
                return False
        except OSError:
            return False
    return True
