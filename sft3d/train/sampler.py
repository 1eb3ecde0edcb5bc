"""What each training step sees: single scans (stage 1) or scan pairs with flexible temporal sampling
(stage 2), real or synthetic, drawn from a generator seeded by (seed, step) — so a resumed run draws
exactly what the uninterrupted run would have drawn, with no sampler state to save.

Flexible temporal sampling (FTS): a pair (P_t, P_{t+k}) with k uniform in 1..max_gap (or a fixed k),
fed in reversed order with probability ``reverse_p``. ``chain > 2`` (sft3d's extension) draws chains
P_t, P_{t+k1}, P_{t+k1+k2}, … with every gap drawn the same way, so training sees queries carried over
several hops, as inference does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FtsConfig:
    max_gap: int = 4  # 1: adjacent scans only
    reverse_p: float = 0.5  # 0: always forward in time
    fixed_gap: int = 0  # > 0: always this gap (the paper's "fixed k" ablation)
    chain: int = 2  # scans per stage-2 sample, queries carried from each to the next (2: the paper's pairs)


@dataclass(frozen=True)
class Sample:
    """One item of a step: the source (index into the step's source list) and its scan indices, in the
    order the model sees them (one scan in stage 1, ``FtsConfig.chain`` in stage 2, two by default)."""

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


def draw_chain(rng: np.random.Generator, n_scans: int, fts: FtsConfig) -> tuple[int, ...]:
    """``fts.chain`` scan indices as the model sees them (pairs: :func:`draw_pair`, unchanged); gaps
    are drawn one by one and shortened when the sequence is too short, a chain never repeats a scan
    and has at most ``n_scans`` of them."""
    if fts.chain <= 2:
        return draw_pair(rng, n_scans, fts)
    n = min(fts.chain, n_scans)
    gaps = [draw_gap(rng, n_scans, fts) for _ in range(n - 1)]
    while sum(gaps) > n_scans - 1:  # shorten the longest gap until the chain fits
        gaps[int(np.argmax(gaps))] -= 1
    t = int(rng.integers(0, n_scans - sum(gaps)))
    chain = tuple(int(x) for x in t + np.concatenate([[0], np.cumsum(gaps)]))
    return chain[::-1] if rng.random() < fts.reverse_p else chain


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
            scans = draw_chain(rng, lengths[src], fts)
        else:
            scans = (int(rng.integers(0, lengths[src])),)
        out.append(Sample(source=src + (len(real_lengths) if synthetic else 0), scans=scans))
    return out
