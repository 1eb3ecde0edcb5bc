"""Ground segmentation (Patchwork++, by name in ``GROUND_METHODS``) and its quality against labelled
ground classes.

A method is a factory ``params → segmenter``; a segmenter maps (N, 4) float32 sensor-frame points to
an (N,) bool ground mask and may keep state from scan to scan (Patchwork++ adapts its thresholds). A
new method is one more entry here (plus its parameters in ``GroundParams``); no other stage changes."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from functools import lru_cache

import numpy as np


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence file descriptor 1: the C++ code prints "INITIALIZATION COMPLETE" to the process stdout."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


# GroundParams fields that are sft3d's own, not Patchwork++'s
_NOT_PATCHWORK = {"method", "stateful", "chunk_scans", "warmup_scans", "ground_classes", "unscored_classes"}


def patchwork_settings(params) -> dict:
    """``pypatchworkpp.Parameters``' attributes from ``params`` (a GroundParams): every one set (the
    binding leaves some uninitialised), lists as lists, quiet."""
    settings = {
        name: list(value) if isinstance(value, tuple) else value
        for name, value in dict(params).items()  # a GroundParams model iterates as (field, value)
        if name not in _NOT_PATCHWORK
    }
    settings["verbose"] = False
    return settings


def patchwork_from_settings(settings: dict) -> object:
    """A ``pypatchworkpp.patchworkpp`` with ``settings`` (``patchwork_settings``)."""
    import pypatchworkpp

    p = pypatchworkpp.Parameters()
    for name, value in settings.items():
        setattr(p, name, value)
    with _quiet_stdout():
        return pypatchworkpp.patchworkpp(p)


def make_patchwork(params) -> object:
    """A ``pypatchworkpp.patchworkpp`` in this process with every parameter set from ``params`` (a
    GroundParams)."""
    return patchwork_from_settings(patchwork_settings(params))


def ground_indices(pp, points: np.ndarray) -> np.ndarray:
    """The indices of the ground points of (N, 4) float32 points in the sensor frame (x forward, y
    left, z up)."""
    pp.estimateGround(points)
    return pp.getGroundIndices()


def ground_mask(pp, points: np.ndarray) -> np.ndarray:
    """(N,) bool ground mask for (N, 4) float32 points in the sensor frame (x forward, y left, z up)."""
    mask = np.zeros(len(points), dtype=bool)
    mask[ground_indices(pp, points)] = True
    return mask


def patchworkpp_segmenter(params) -> Callable[[np.ndarray], np.ndarray]:
    """Patchwork++ in a child process (``ground_process``): its C++ calls hold the GIL until they
    return, and there a signal can still stop the run."""
    from .ground_process import shared_process

    process = shared_process()
    process.configure(patchwork_settings(params))
    return process.ground


GROUND_METHODS: dict[str, Callable[..., Callable[[np.ndarray], np.ndarray]]] = {
    "patchworkpp": patchworkpp_segmenter,
}


def make_segmenter(params) -> Callable[[np.ndarray], np.ndarray]:
    """The segmenter of ``params.method`` (a GroundParams): a fresh state (Patchwork++: a new object)."""
    return GROUND_METHODS[params.method](params)


# SemanticKITTI "unlabeled" and "outlier": no ground truth, so left out of the ground scores (the
# default of ground.unscored_classes; other datasets' presets name their own).
UNSCORED_CLASSES = (0, 1)
_SCORED_OTHER, _TRUTH_GROUND, _UNSCORED = 0, 1, 2


@lru_cache(maxsize=8)
def _truth_codes(ground_classes: tuple[int, ...], unscored_classes: tuple[int, ...]) -> np.ndarray:
    """uint8 per 16-bit class id: 0 scored non-ground, 1 ground truth, 2 not scored (unscored wins)."""
    code = np.full(1 << 16, _SCORED_OTHER, dtype=np.uint8)
    code[list(ground_classes)] = _TRUTH_GROUND
    code[list(unscored_classes)] = _UNSCORED
    code.setflags(write=False)
    return code


def ground_confusion(
    mask: np.ndarray,
    labels: np.ndarray,
    ground_classes: tuple[int, ...],
    unscored_classes: tuple[int, ...] = UNSCORED_CLASSES,
) -> tuple[int, int, int]:
    """(tp, fp, fn) of a ground mask against raw uint32 labels (semantic = low 16 bits); points of
    ``unscored_classes`` take no part.

    One table lookup per point and one small code per point, 2 × truth code + predicted (0.23 ms on
    a 124k-point scan, against 0.67 ms for two class masks and three masked counts)."""
    key = _truth_codes(tuple(ground_classes), tuple(unscored_classes)).take(np.asarray(labels) & 0xFFFF)
    key <<= 1
    key |= np.asarray(mask, dtype=bool).view(np.uint8)
    tp = int(np.count_nonzero(key == 2 * _TRUTH_GROUND + 1))
    fp = int(np.count_nonzero(key == 2 * _SCORED_OTHER + 1))
    fn = int(np.count_nonzero(key == 2 * _TRUTH_GROUND))
    return tp, fp, fn


def prf(tp: int, fp: int, fn: int) -> dict[str, float]:
    """Precision, recall and F1 from confusion counts (0 where undefined)."""
    p = tp / (tp + fp) if tp + fp else 0.0
    r = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * p * r / (p + r) if p + r else 0.0
    return {"precision": round(p, 6), "recall": round(r, 6), "f1": round(f1, 6)}
