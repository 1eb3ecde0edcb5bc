"""Colours that stay with an id: the same instance id gets the same colour in every scan and picture."""

from __future__ import annotations

import numpy as np

GROUND_RGB = (0.72, 0.72, 0.72)
NOISE_RGBA = (0.35, 0.35, 0.35, 0.25)


def id_colors(ids: np.ndarray) -> np.ndarray:
    """(N, 3) float RGB in [0, 1] from integer ids via a fixed hash (golden-ratio hues), not a colormap
    over the ids present, so colours do not shift when other ids appear or vanish."""
    ids = np.asarray(ids, dtype=np.uint64)
    h = ((ids * np.uint64(2654435761)) % np.uint64(1 << 32)).astype(np.float64) / float(1 << 32)
    s = 0.65 + 0.35 * (((ids * np.uint64(40503)) % np.uint64(97)).astype(np.float64) / 96.0)
    v = np.full(len(ids), 0.92)
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = np.choose(
        i[None, :], [np.stack(c) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))]
    )
    return rgb.T
