"""Golden digests of every artifact's values, to show that a refactoring changes no result.

``python tests/golden/digests.py [--write]`` runs the small default pipelines (the simulated
6-scan sequence and, when present, the six real SemanticKITTI scans) into a temporary store and
prints (or writes) ``tests/golden/digests.json``: per stage, per file inside the artifact, a sha256 of
each Zarr array's dtype, shape and values and of each Parquet column's type and values (not file bytes,
which hold no timestamps here but may change with a library's encoder), plus the metrics of an
evaluation of ``link``. Fingerprint directory names are left out: a code version may change them.

The test ``tests/test_golden.py`` recomputes and compares.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

HERE = Path(__file__).resolve().parent
GOLDEN = HERE / "digests.json"
REPO = HERE.parents[1]
SHARED_KITTI = REPO.parent / "shared" / "data" / "semkitti-seq00-0to5"

# synth.mode=paper: the digests were recorded in the paper's mode (scene mode is the default since)
SIM_SETS = (
    "aggregate.window=3",
    "aggregate.stride=3",
    "synth.mode=paper",
    "synth.n_objects=150",
    "synth.length=6",
    "synth.n_sequences=2",
)
REAL_SETS = ("synth.mode=paper", "synth.n_objects=150", "synth.length=4", "synth.n_sequences=1")
# Manifest/unit records hold timings, hosts and paths: only these deterministic parts are compared.
RECORD_FILES = ("unit.json", "manifest.json", "fingerprint.json")


def _h(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(len(p).to_bytes(8, "little"))
        h.update(p)
    return h.hexdigest()


def array_digest(arr: np.ndarray) -> str:
    arr = np.ascontiguousarray(arr)
    return _h(str(arr.dtype).encode(), json.dumps(list(arr.shape)).encode(), arr.tobytes())


def zarr_digests(path: Path) -> dict[str, str]:
    group = zarr.open_group(str(path), mode="r")
    out = {}
    for name, arr in sorted(group.arrays()):
        out[name] = array_digest(arr[...])
    for name, sub in sorted(group.groups()):
        for k, v in zarr_digests(path / name).items():
            out[f"{name}/{k}"] = v
    return out


# Float columns are compared to 12 significant digits: a value computed from a convex hull's
# vertices (e.g. the links' BEV IoU) moves in its last bits with the vertex qhull starts from, which
# changed between scipy releases (the iou column of sim6's links at scipy 1.17.1, same code).
FLOAT_DIGITS = 12


def _comparable(values: list) -> list:
    return [float(f"{v:.{FLOAT_DIGITS}g}") if isinstance(v, float) else v for v in values]


def parquet_digests(path: Path) -> dict[str, str]:
    table = pq.read_table(path)
    out = {}
    for name in sorted(table.column_names):
        col = table.column(name)
        values = _comparable(col.to_pylist()) if pa.types.is_floating(col.type) else col.to_pylist()
        out[name] = _h(str(col.type).encode(), json.dumps(values, sort_keys=True, default=repr).encode())
    out["__rows__"] = str(table.num_rows)
    return out


def artifact_digests(art_dir: Path) -> dict[str, dict[str, str]]:
    """``{relative path: {array or column: digest}}`` for every Zarr group and Parquet table."""
    out: dict[str, dict[str, str]] = {}
    for p in sorted(art_dir.rglob("*")):
        rel = p.relative_to(art_dir)
        if rel.parts[0] in (".tmp", ".locks") or any(part.endswith(".zarr") for part in rel.parts[:-1]):
            continue
        if p.is_dir() and p.name.endswith(".zarr"):
            out[str(rel)] = zarr_digests(p)
        elif p.suffix == ".parquet":
            out[str(rel)] = parquet_digests(p)
    return out


def _stats_digest(art_dir: Path) -> dict[str, str]:
    """The deterministic parts of the records: each unit's stats and the stage summary."""
    man = json.loads((art_dir / "manifest.json").read_text())
    stats = {u: r.get("stats", {}) for u, r in sorted(man["units"].items())}
    return {
        "units": _h(json.dumps(stats, sort_keys=True).encode()),
        "summary": _h(json.dumps(man.get("summary", {}), sort_keys=True).encode()),
        "unit_names": ",".join(sorted(man["units"])),
    }


def store_digests(store: Path, stages: list[str], fingerprints: dict[str, str]) -> dict:
    out = {}
    for stage in stages:
        art_dir = store / stage / fingerprints[stage][:12]
        out[stage] = {"files": artifact_digests(art_dir), "records": _stats_digest(art_dir)}
    return out


def _metrics_digest(pipe) -> dict[str, str]:
    """Scores of ``link`` against the labels (the columns that hold values, not time or paths)."""
    from sft3d.io.tables import read_table  # noqa: F401  (imported lazily: works before and after)

    try:
        from sft3d.app.evaluation import run_eval  # after the refactoring
    except ImportError:
        from sft3d.app.evaluation import run_eval  # before
    res = run_eval(pipe, "link", None)
    summary = res.summary()
    keep = {k: v for k, v in summary.items() if k not in ("table", "source")}
    # recorded when the summary rounded to 6 decimals (it now carries full precision)
    keep = {k: round(v, 6) if isinstance(v, float) else v for k, v in keep.items()}
    return {k: json.dumps(v) for k, v in sorted(keep.items())}


def run_case(name: str, root: Path, sets: tuple[str, ...], store: Path) -> dict:
    from sft3d.app.project import Options, open_pipeline

    pipe = open_pipeline(Options(store=str(store), root=str(root), sets=sets))
    pipe.run("synth")
    stages = pipe.closure("synth")
    fps = {s: pipe.fingerprint(s) for s in stages}
    out = store_digests(store, stages, fps)
    out["eval(link)"] = _metrics_digest(pipe)
    return out


def compute(include_real: bool = True) -> dict:
    from sft3d.sim.writer import simulate

    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sim = tmp / "sim6"
        simulate(sim, n_sequences=1, n_scans=6, seed=3)
        result["sim6"] = run_case("sim6", sim, SIM_SETS, tmp / "store-sim")
        if include_real and (SHARED_KITTI / "sequences" / "00" / "velodyne").is_dir():
            result["real6"] = run_case("real6", SHARED_KITTI, REAL_SETS, tmp / "store-real")
    return result


def diff(expected: dict, got: dict, prefix: str = "") -> list[str]:
    lines = []
    for k in sorted(set(expected) | set(got)):
        a, b = expected.get(k, "<missing>"), got.get(k, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            lines += diff(a, b, f"{prefix}{k} / ")
        elif a != b:
            lines.append(f"{prefix}{k}: {str(a)[:16]} → {str(b)[:16]}")
    return lines


if __name__ == "__main__":
    got = compute()
    if "--write" in sys.argv:
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        print(f"wrote {GOLDEN} ({', '.join(got)})")
    else:
        expected = json.loads(GOLDEN.read_text())
        d = diff({k: expected[k] for k in got}, got)
        print("\n".join(d) or "identical")
        sys.exit(1 if d else 0)
