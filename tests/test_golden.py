"""The artifacts of the default small runs are those of the pre-refactor code (issue 10): every Zarr
array's dtype, shape and values, every Parquet column's values, each unit's stats and the scores of
``link``, compared with the digests recorded in ``tests/golden/digests.json`` by the code at
053b2e6 (``python tests/golden/digests.py --write`` re-records them, only on purpose). Re-recorded at
issue 13 for exactly two intended changes, nothing upstream of them: the objects table's new
``origin_x`` / ``origin_y`` columns and the synth stage's new default (paper-mode PCSS). Re-recorded
on 2026-12-21 by deb0b55's code when float columns started being compared to 12 significant digits
(scipy 1.17.1's qhull starts hulls at another vertex, which moved the links' IoU in its last bits);
every other digest stayed as it was. Re-recorded on 2026-12-22 for one intended change: the synth
stage's note when paper mode's N_s exceeds the object database (the synth records' unit stats and
summary; no array, no column changed)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "golden"))
import digests  # noqa: E402


@pytest.fixture(scope="module")
def computed(request):
    return digests.compute(include_real=True)


def test_simulated_run_is_identical_to_the_recorded_one(computed):
    expected = json.loads(digests.GOLDEN.read_text())["sim6"]
    assert digests.diff(expected, computed["sim6"]) == []


def test_real_scans_run_is_identical_to_the_recorded_one(computed):
    if "real6" not in computed:
        pytest.skip(f"real SemanticKITTI scans not found at {digests.SHARED_KITTI} (../shared/data is absent)")
    expected = json.loads(digests.GOLDEN.read_text())["real6"]
    assert digests.diff(expected, computed["real6"]) == []
