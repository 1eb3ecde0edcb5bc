"""The spinning LiDAR: HDL-64E-like beam elevations, azimuth steps, range noise and dropouts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def hdl64_elevations() -> np.ndarray:
    """(64,) degrees, descending: an upper block of 32 beams from +2.0° to −8.33° and a lower block of
    32 from −8.83° to −24.9°, close to the HDL-64E's published layout."""
    return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)])


@dataclass(frozen=True)
class SensorModel:
    elevations_deg: tuple[float, ...] = tuple(hdl64_elevations().round(4))
    n_azimuth: int = 2000
    height: float = 1.73  # metres above the ground under the sensor
    max_range: float = 100.0
    min_range: float = 0.9
    range_noise: float = 0.02  # metres, 1 σ along the ray
    dropout: float = 0.015  # base probability of losing a return
    spurious_per_scan: int = 40  # returns from nothing (dust, multipath), labelled outlier

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)

    def azimuths(self) -> np.ndarray:
        """(W,) radians in [−π, π), the column angles of the ray grid (sensor frame, x forward, y left)."""
        return -np.pi + np.arange(self.n_azimuth) * (2 * np.pi / self.n_azimuth)

    def ray_grid(self) -> np.ndarray:
        """(B, W, 3) float64 unit ray directions in the sensor frame; rows by descending elevation."""
        e = np.deg2rad(np.asarray(self.elevations_deg))[:, None]
        a = self.azimuths()[None, :]
        return np.stack(np.broadcast_arrays(np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)), axis=-1)
