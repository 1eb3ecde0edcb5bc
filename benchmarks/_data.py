"""Benchmark inputs built in temporary folders (nothing from ../shared/data is copied: symlinks only)."""

from __future__ import annotations

from pathlib import Path

SHARED_KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "semkitti-seq00-0to5"


def cycled_tree(src_root: Path, dst_root: Path, n_scans: int, seq: str = "00") -> Path:
    """A SemanticKITTI tree of ``n_scans`` scans linking the source sequence's files in a cycle, each
    with its own pose (so the static world lines up and the scene repeats every len(source) scans)."""
    src = Path(src_root) / "sequences" / seq
    dst = Path(dst_root) / "sequences" / seq
    (dst / "velodyne").mkdir(parents=True)
    bins = sorted((src / "velodyne").glob("*.bin"))
    has_labels = (src / "labels").is_dir()
    if has_labels:
        (dst / "labels").mkdir()
    for i in range(n_scans):
        b = bins[i % len(bins)]
        (dst / "velodyne" / f"{i:06d}.bin").symlink_to(b.resolve())
        if has_labels:
            (dst / "labels" / f"{i:06d}.label").symlink_to((src / "labels" / f"{b.stem}.label").resolve())
    poses = (src / "poses.txt").read_text().splitlines()
    (dst / "poses.txt").write_text("".join(poses[i % len(poses)] + "\n" for i in range(n_scans)))
    (dst / "calib.txt").symlink_to((src / "calib.txt").resolve())
    return Path(dst_root)
