"""Moving points between frames."""

from __future__ import annotations

import numpy as np


def to_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) float64: (N, ≥3) points moved by a (4, 4) pose (e.g. sensor frame → sequence frame)."""
    xyz = points[:, :3].astype(np.float64)
    return xyz @ pose[:3, :3].T + pose[:3, 3]
