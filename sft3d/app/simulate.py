"""``sft3d simulate``: simulated LiDAR sequences written as a SemanticKITTI tree."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


def simulate(
    out_dir: Path,
    n_sequences: int = 1,
    n_scans: int = 120,
    seed: int = 0,
    trajectory: str | None = None,
    calib: str | None = None,
    start: int = 0,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[str]:
    """Write the sequences; ``progress(done, total, sequence)`` after each scan. Returns the sequence ids."""
    from ..sim.writer import read_kitti_trajectory
    from ..sim.writer import simulate as write_sim

    traj = (
        read_kitti_trajectory(Path(trajectory), Path(calib) if calib else None, start, n_scans) if trajectory else None
    )
    total = n_sequences * n_scans
    done = [0]

    def on_scan(seq_id, i):
        done[0] += 1
        if progress is not None:
            progress(done[0], total, seq_id)

    return write_sim(Path(out_dir), n_sequences, n_scans, seed, traj, on_scan)
