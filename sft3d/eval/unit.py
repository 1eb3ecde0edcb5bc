"""Folders of predictions in valeoai/UNIT's layouts, read for ``sft3d eval --pred-dir``.

Two kinds of files, placed by ``io.export.unit_place`` (``<folder>`` per dataset: SemanticKITTI the
sequence, nuScenes ``samples/LIDAR_TOP`` or ``sweeps/LIDAR_TOP``, PandaSet ``<scene>/lidar``):

- ``unit-pred``: what UNIT's inference writes (``ROOT/assets/<experiment>/``): ``<folder>/<stem>.seg``,
  little-endian int32 per point, ids sequence-long (0 ground).
- ``unit-segments``: UNIT's training targets (``ROOT/assets/segments_gridsample/``, what
  ``sft3d export link --format unit`` writes): ``<folder>/<stem>_<w>.seg``, little-endian int16 per
  point, −1 noise, 0 ground, 1..K ids that mean something only inside window ``w``; read as
  ``id + w · 2^16`` so that the ids of two windows never collide.

``sft3d`` is sft3d's own export (``<sequence>/<scan>.seg`` int32 or ``.label``: ``rules.predictions_from_dir``);
on SemanticKITTI it is the same files as ``unit-pred``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import ConfigError, InputError
from ..io.export import unit_place
from .rules import predictions_from_dir

PRED_FORMATS = ("auto", "sft3d", "unit-pred", "unit-segments")
UNIT_ADAPTERS = ("semantickitti", "nuscenes", "pandaset")
WINDOW_OFFSET = 1 << 16  # a window's ids (1..32,767, int16) are read as id + w · WINDOW_OFFSET


def predictions(
    pred_dir: Path, dataset, adapter: str, fmt: str = "auto"
) -> tuple[str, Iterator[tuple[str, str, np.ndarray]]]:
    """(the format read, ``(sequence, scan, (N,) int64 ids)`` for every scored scan). ``fmt`` "auto"
    tells the format from the file names of the first scored scan and refuses, in one line, a folder
    where two formats fit or none does."""
    pred_dir = Path(pred_dir)
    if fmt not in PRED_FORMATS:
        raise ConfigError(f"--pred-format {fmt!r}: choose from {', '.join(PRED_FORMATS)}")
    if not pred_dir.is_dir():
        raise InputError(pred_dir, "prediction folder not found")
    if fmt.startswith("unit") and adapter not in UNIT_ADAPTERS:
        raise ConfigError(f"--pred-format {fmt}: UNIT's layouts exist for {', '.join(UNIT_ADAPTERS)}, not {adapter}")
    if fmt == "auto":
        fmt = detect_format(pred_dir, dataset, adapter)
    if fmt == "sft3d":
        return fmt, predictions_from_dir(pred_dir, dataset)
    return fmt, unit_predictions(pred_dir, dataset, adapter, fmt)


def _scored_scans(seq) -> list[str]:
    """The scans evaluation scores: nuScenes' key frames only (its sweeps between them have no labels,
    and a prediction folder may hold key frames only), every scan elsewhere."""
    key = getattr(seq, "is_key_frame", None)
    return [s for s in seq.scan_ids if key is None or key(s)]


def detect_format(pred_dir: Path, dataset, adapter: str) -> str:
    """The one format whose file exists for the first scored scan of the dataset."""
    for seq_id in dataset.sequence_ids:
        seq = dataset.sequence(seq_id)
        scans = _scored_scans(seq)
        if scans:
            break
    else:
        raise InputError(pred_dir, "the dataset has no scans to score")
    scan = scans[0]
    own = [pred_dir / seq_id / f"{scan}.{ext}" for ext in ("seg", "label")]
    found = {"sft3d": next((p for p in own if p.is_file()), None)}
    looked = [f"{seq_id}/{scan}.seg or .label (sft3d export)"]
    if adapter in UNIT_ADAPTERS:
        folder, stem = unit_place(adapter, seq_id, scan, seq.scan_file(scan))
        pred = pred_dir / folder / f"{stem}.seg"
        if folder != seq_id:  # SemanticKITTI: UNIT's predictions are sft3d's own layout
            found["unit-pred"] = pred if pred.is_file() else None
            looked.append(f"{folder}/{stem}.seg (UNIT's predictions)")
        hit = SegmentIndex(pred_dir / folder).find(stem)
        found["unit-segments"] = pred_dir / folder / hit[1] if hit else None
        looked.append(f"{folder}/{stem}_<w>.seg (UNIT's segments)")
    fits = {k: p for k, p in found.items() if p is not None}
    if not fits:
        raise InputError(
            pred_dir, f"no predictions found for scan {scan} of sequence {seq_id}: looked for {'; '.join(looked)}"
        )
    if len(fits) > 1:
        what = ", ".join(f"{k} ({p.relative_to(pred_dir)})" for k, p in fits.items())
        pick = " or ".join(fits)
        raise InputError(
            pred_dir, f"holds files of two formats for scan {scan}: {what}; choose with --pred-format {pick}"
        )
    return next(iter(fits))


class SegmentIndex:
    """The ``<stem>_<w>.seg`` files of one folder by stem, from one listing (a nuScenes folder holds
    every scene's sweeps). Names of another form are ignored."""

    def __init__(self, folder: Path):
        self.folder = folder
        self._by_stem: dict[str, list[tuple[int, str]]] | None = None

    def _index(self) -> dict[str, list[tuple[int, str]]]:
        if self._by_stem is None:
            self._by_stem = {}
            names = os.listdir(self.folder) if self.folder.is_dir() else []
            for name in names:
                stem, sep, tail = name.rpartition("_")
                w = tail[: -len(".seg")] if tail.endswith(".seg") else ""
                if sep and stem and w.isdigit():
                    self._by_stem.setdefault(stem, []).append((int(w), name))
        return self._by_stem

    def find(self, stem: str) -> tuple[int, str] | None:
        """(w, file name) of the stem's one file; None when there is none. Two files (two windows)
        for one scan are refused: which one UNIT trained on is unknowable."""
        hits = self._index().get(stem, [])
        if len(hits) > 1:
            names = ", ".join(sorted(n for _, n in hits))
            raise InputError(self.folder / hits[0][1], f"{len(hits)} segment files for one scan ({names})")
        return hits[0] if hits else None


def unit_predictions(pred_dir: Path, dataset, adapter: str, fmt: str) -> Iterator[tuple[str, str, np.ndarray]]:
    """``(sequence, scan, (N,) int64 ids)`` of every scored scan, from ``unit-pred`` or ``unit-segments``
    files (see the module's docstring); a missing file or a wrong length is one line naming the file."""
    indexes: dict[Path, SegmentIndex] = {}
    for seq_id in dataset.sequence_ids:
        seq = dataset.sequence(seq_id)
        for scan in _scored_scans(seq):
            folder, stem = unit_place(adapter, seq_id, scan, seq.scan_file(scan))
            d = pred_dir / folder
            n = seq.n_points(scan)
            if fmt == "unit-pred":
                f = d / f"{stem}.seg"
                if not f.is_file() and indexes.setdefault(d, SegmentIndex(d)).find(stem):
                    raise InputError(
                        f, "missing, but a <scan>_<w>.seg file is there: UNIT's segments, --pred-format unit-segments"
                    )
                yield seq_id, scan, _read(f, n, "<i4").astype(np.int64)
                continue
            hit = indexes.setdefault(d, SegmentIndex(d)).find(stem)
            if hit is None:
                raise InputError(d / f"{stem}_<w>.seg", f"segment file missing for scan {scan} of sequence {seq_id}")
            w, name = hit
            v = _read(d / name, n, "<i2").astype(np.int64)
            if len(v) and v.min() < -1:
                raise InputError(d / name, f"value {int(v.min())}: UNIT's segments hold −1 (noise), 0 (ground), 1..K")
            yield seq_id, scan, np.where(v > 0, v + w * WINDOW_OFFSET, v)


def _read(path: Path, n_points: int, dtype: str) -> np.ndarray:
    """(n_points,) values of a raw file, its size checked first (with a hint at the other format)."""
    if not path.is_file():
        raise InputError(path, "prediction file missing for this scan")
    size = path.stat().st_size
    width = np.dtype(dtype).itemsize
    if size != n_points * width:
        other = {2: "unit-segments (int16)", 4: "unit-pred (int32)"}
        hint = (
            f"; {size // n_points} bytes a point is --pred-format {other[size // n_points]}"
            if (n_points and size % n_points == 0 and size // n_points in other and size // n_points != width)
            else ""
        )
        raise InputError(path, f"{size} bytes for {n_points} points ({width} bytes a point expected){hint}")
    return np.fromfile(path, dtype=dtype)
