"""Bird's-eye pictures of per-point labels (matplotlib, headless): instances in their own colour,
ground grey, noise faint, axes in metres with a scale bar and a legend of counts."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .colors import GROUND_RGB, NOISE_RGBA, id_colors


def bev_axes(
    ax, points: np.ndarray, values: np.ndarray, extent: float = 50.0, title: str = "", point_size: float = 0.3
) -> dict[str, int]:
    """Draw one BEV panel. values: (N,) int, 0 = ground, < 0 = noise / none, > 0 = instance id.
    Returns the counts shown in the legend."""
    x, y = points[:, 0], points[:, 1]
    inside = (np.abs(x) <= extent) & (np.abs(y) <= extent)
    x, y, v = x[inside], y[inside], values[inside]
    ground, noise, inst = v == 0, v < 0, v > 0
    ax.scatter(x[noise], y[noise], s=point_size * 0.5, c=[NOISE_RGBA], linewidths=0, rasterized=True)
    ax.scatter(x[ground], y[ground], s=point_size * 0.5, c=[GROUND_RGB], linewidths=0, rasterized=True)
    if inst.any():
        ax.scatter(x[inst], y[inst], s=point_size * 2, c=id_colors(v[inst]), linewidths=0, rasterized=True)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    bar = 10.0 if extent >= 25 else 5.0
    x0, y0 = -extent * 0.92, -extent * 0.92
    ax.plot([x0, x0 + bar], [y0, y0], color="k", lw=2)
    ax.text(x0 + bar / 2, y0 + extent * 0.03, f"{bar:g} m", ha="center", fontsize=8)
    counts = {
        "instances": int(len(np.unique(v[inst]))),
        "instance points": int(inst.sum()),
        "ground points": int(ground.sum()),
        "other points": int(noise.sum()),
    }
    legend = (
        f"{counts['instances']} ids on {counts['instance points']} pts · ground {counts['ground points']}"
        f" · other {counts['other points']}"
    )
    ax.set_title(title + ("\n" if title else "") + legend, fontsize=8)
    return counts


def save_bev(
    out: Path,
    points: np.ndarray,
    values: np.ndarray,
    extent: float = 50.0,
    title: str = "",
    dpi: int = 110,
    size: float = 6.0,
) -> dict[str, int]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(size, size))
    counts = bev_axes(ax, points, values, extent, title)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return counts
