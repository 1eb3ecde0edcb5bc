"""What each training step sees: single scans (stage 1) or scan pairs with flexible temporal sampling
(stage 2), real or synthetic, drawn from a generator seeded by (seed, step) — so a resumed run draws
exactly what the uninterrupted run would have drawn, with no sampler state to save.

Flexible temporal sampling (FTS): a pair (P_t, P_{t+k}) with k uniform in 1..max_gap (or a fixed k),
fed in reversed order with probability ``reverse_p``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FtsConfig:
    max_gap: int = 4  # 1: adjacent scans only
    reverse_p: float = 0.5  # 0: always forward in time
    fixed_gap: int = 0  # > 0: always this gap (the paper's "fixed k" ablation)


@dataclass(frozen=True)
class Sample:
    """One item of a step: the source (index into the step's source list) and its scan indices, in the
    order the model sees them (one scan in stage 1, two in stage 2)."""

    source: int
    scans: tuple[int, ...]


def step_rng(seed: int, step: int, stream: int = 0) -> np.random.Generator:
    """The generator for one step (``stream`` separates the sampler from the augmentation)."""
    return np.random.default_rng([seed, step, stream])


def draw_gap(rng: np.random.Generator, n_scans: int, fts: FtsConfig) -> int:
    """k ≥ 1, at most ``n_scans − 1``."""
    k = fts.fixed_gap if fts.fixed_gap > 0 else int(rng.integers(1, fts.max_gap + 1))
    return max(1, min(k, n_scans - 1))


def draw_pair(rng: np.random.Generator, n_scans: int, fts: FtsConfig) -> tuple[int, int]:
    """(first, second) scan indices as the model sees them (second = first ± k)."""
    if n_scans < 2:
        raise ValueError("a pair needs a sequence of at least 2 scans")
    k = draw_gap(rng, n_scans, fts)
    t = int(rng.integers(0, n_scans - k))
    if rng.random() < fts.reverse_p:
        return t + k, t
    return t, t + k


def draw_step(
    seed: int,
    step: int,
    pairs: bool,
    batch: int,
    real_lengths: list[int],
    synth_lengths: list[int],
    synthetic_ratio: float,
    fts: FtsConfig,
) -> list[Sample]:
    """The samples of one step. Sources are numbered real first, then synthetic; each sample is
    synthetic with probability ``synthetic_ratio`` (when synthetic sources exist), its sequence drawn
    in proportion to its length (every scan equally likely)."""
    rng = step_rng(seed, step)
    out = []
    for _ in range(batch):
        synthetic = bool(synth_lengths) and (not real_lengths or rng.random() < synthetic_ratio)
        lengths = synth_lengths if synthetic else real_lengths
        usable = np.array([n if (n >= 2 or not pairs) else 0 for n in lengths], dtype=np.float64)
        if usable.sum() == 0:
            raise ValueError("no sequence long enough for scan pairs")
        src = int(rng.choice(len(lengths), p=usable / usable.sum()))
        scans: tuple[int, ...]
        if pairs:
            scans = draw_pair(rng, lengths[src], fts)
        else:
            scans = (int(rng.integers(0, lengths[src])),)
        out.append(Sample(source=src + (len(real_lengths) if synthetic else 0), scans=scans))
    return out
