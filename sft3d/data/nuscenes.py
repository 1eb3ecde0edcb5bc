"""nuScenes layout (https://www.nuscenes.org), read from its JSON tables::

    <root>/<version>/scene.json sample.json sample_data.json ego_pose.json calibrated_sensor.json
                     sensor.json [panoptic.json]            (version: v1.0-mini, v1.0-trainval, …)
    <root>/samples/LIDAR_TOP/*.pcd.bin    key frames (2 Hz)
    <root>/sweeps/LIDAR_TOP/*.pcd.bin     the sweeps between them (20 Hz in all)
                                          float32 × 5 per point: x, y, z (metres, sensor frame),
                                          intensity 0–255, ring index
    <root>/panoptic/<version>/<token>_panoptic.npz   nuScenes-panoptic, key frames only: array
                                          ``data`` uint16 per point = category index × 1000 + instance
                                          (instance ids 1, 2, … over a scene; 0: stuff / none)

A scene is a sequence; its scans are every LIDAR_TOP sweep from the first sample's key frame along
``sample_data.next`` (scan ids ``000000``, ``000001``, … in that order). Points stay at the LiDAR but
are turned into the ego vehicle's axes (x forward, y left, z up) with calibrated_sensor's rotation:
nuScenes' LIDAR_TOP frame has y forward and x right, the pipeline's sensor frame x forward. Pose of a
sweep: ego_pose (ego → global) × calibrated_sensor's translation (sensor → ego), made relative to the
scene's first sweep; the chain through both records is the devkit's ``ego_pose × calibrated_sensor``.

The tables are plain JSON and read here with the standard library rather than through
``nuscenes-devkit``: the devkit 1.2.0 pins ``numpy<2`` (installing it downgrades the whole
environment) and loads every table of a version, including the annotations this adapter never reads;
``tests/test_nuscenes.py`` checks this reader against the devkit on a simulated ``v1.0-mini`` when the
devkit is installed (``make setup`` installs it without its numpy pin). Only the LIDAR_TOP records are
kept while parsing (a JSON object hook), and one index per version folder is built per process.

Labels: ``category index | instance << 16`` (nuScenes' own category indices: 0 noise, 24–27 the flat
surfaces, …), on key frames; the sweeps between them have none (used for aggregation, never scored).
"""

from __future__ import annotations

import functools
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from ..errors import InputError
from ..ops.frames import pose_matrix
from ..params import StageParams
from .base import Dataset, EvalRules, Sequence, check_points
from .registry import Adapter

LIDAR = "LIDAR_TOP"
POINT_FIELDS = 5  # x, y, z, intensity, ring
POINT_BYTES = 4 * POINT_FIELDS
PANOPTIC_DIVISOR = 1000  # panoptic label = category index × 1000 + instance id
# nuScenes-lidarseg's categories by their index (category.json "index"); 1–23 are things, 24– stuff
CATEGORIES = (
    "noise", "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack", "vehicle.bicycle",
    "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck", "flat.driveable_surface",
    "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade", "static.other", "static.vegetation", "vehicle.ego",
)  # fmt: skip
CATEGORY_INDEX = {name: i for i, name in enumerate(CATEGORIES)}
FLAT_CLASSES = tuple(CATEGORY_INDEX[c] for c in CATEGORIES[24:28])  # driveable_surface, other, sidewalk, terrain
NOISE = CATEGORY_INDEX["noise"]


class NuScenesOptions(StageParams):
    """``--set dataset.version=v1.0-trainval``: the table folder to read (default: the only one)."""

    version: str = Field("", pattern=r"^[A-Za-z0-9._-]*$")


def read_pcd_bin(path: Path) -> np.ndarray:
    """(N, 5) float32 of a nuScenes ``.pcd.bin``: x, y, z (metres, sensor frame), intensity (0–255),
    ring index; a size that is not a whole number of points is an error naming the file."""
    raw = np.fromfile(path, dtype="<f4")
    if raw.size == 0:
        raise InputError(path, "empty sweep (0 bytes)")
    if raw.size % POINT_FIELDS:
        raise InputError(path, f"size {raw.nbytes} bytes is not a multiple of {POINT_BYTES} (float32 × 5)")
    return raw.reshape(-1, POINT_FIELDS)


def sensor_points(raw: np.ndarray, path: Path) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity ∈ [0, 1] from (N, 5) ``.pcd.bin`` rows (checked: finite)."""
    pts = np.empty((len(raw), 4), dtype=np.float32)
    pts[:, :3] = raw[:, :3]
    pts[:, 3] = raw[:, 3] / np.float32(255.0)
    return check_points(pts, path)


def panoptic_to_labels(panoptic: np.ndarray) -> np.ndarray:
    """(N,) uint32 ``category | instance << 16`` from nuScenes-panoptic (N,) values."""
    p = np.asarray(panoptic).astype(np.uint32)
    return (p // PANOPTIC_DIVISOR) | ((p % PANOPTIC_DIVISOR) << np.uint32(16))


def npz_length(path: Path, key: str = "data") -> int:
    """Length of the 1-D array ``key`` of an ``.npz`` from its header alone (nothing decompressed
    beyond it), so a label/point count mismatch is found when a sequence is opened."""
    headers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    try:
        with zipfile.ZipFile(path) as z, z.open(f"{key}.npy") as f:
            read_header = headers.get(np.lib.format.read_magic(f))
            if read_header is None:  # a newer header version: read the array itself
                return len(np.load(path)[key])
            shape, _, _ = read_header(f)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
        raise InputError(path, f"not a readable panoptic .npz with a '{key}' array ({e})") from None
    if len(shape) != 1:
        raise InputError(path, f"'{key}' has shape {shape}, expected one value per point")
    return int(shape[0])


@dataclass(frozen=True)
class Sweep:
    token: str
    file: Path
    timestamp: int  # microseconds
    pose: np.ndarray  # (4, 4) float64, sensor (ego axes) → global
    axes: np.ndarray  # (3, 3) float64, LIDAR_TOP axes → ego axes (calibrated_sensor's rotation)
    key_frame: bool
    label_file: Path | None  # panoptic .npz of a key frame, where nuScenes-panoptic is installed


class _Tables:
    """The JSON tables of one version folder: loading, and references that must resolve."""

    def __init__(self, version_dir: Path):
        self.dir = version_dir

    def path(self, table: str) -> Path:
        return self.dir / f"{table}.json"

    def load(self, table: str, keep=None) -> list:
        """The table's records (only those ``keep(record)`` accepts, decided while parsing)."""
        path = self.path(table)
        if not path.is_file():
            raise InputError(path, f"missing table {table}.json")

        def hook(obj: dict):
            if keep is None or "token" not in obj:
                return obj
            return obj if keep(obj) else None

        try:
            with open(path, encoding="utf-8") as f:
                records = json.load(f, object_hook=hook if keep is not None else None)
        except (ValueError, UnicodeDecodeError) as e:
            raise InputError(path, f"not valid JSON ({e})") from None
        if not isinstance(records, list):
            raise InputError(path, "expected a JSON list of records")
        return [r for r in records if r is not None]

    def by_token(self, table: str, keep=None) -> dict[str, dict]:
        out = {}
        for r in self.load(table, keep):
            if not isinstance(r, dict) or "token" not in r:
                raise InputError(self.path(table), "a record without a token")
            out[r["token"]] = r
        return out

    def field(self, rec: dict, key: str, table: str, kind: type):
        """``kind(rec[key])``, or the one-line error naming the table and the record."""
        try:
            return kind(rec[key])
        except (KeyError, TypeError, ValueError, OverflowError):  # int(inf) overflows
            raise InputError(self.path(table), f"record {rec.get('token')!r}: no valid {key!r}") from None

    def ref(self, records: dict, token: str, table: str, referrer: str, what: str) -> dict:
        """``records[token]``, or the one-line error naming the table that holds the broken reference."""
        rec = records.get(token)
        if rec is None:
            raise InputError(self.path(referrer), f"{what}: {table} token {token!r} not found in {table}.json")
        return rec


def _rigid(rec: dict, table: _Tables, name: str) -> np.ndarray:
    """(4, 4) of a record's translation and rotation (w, x, y, z), checked."""
    try:
        t = np.asarray(rec["translation"], dtype=np.float64)
        q = np.asarray(rec["rotation"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise InputError(
            table.path(name), f"record {rec.get('token')!r}: needs translation [3] and rotation [4]"
        ) from None
    if t.shape != (3,) or q.shape != (4,) or not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise InputError(
            table.path(name), f"record {rec.get('token')!r}: translation/rotation not 3 + 4 finite numbers"
        )
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise InputError(table.path(name), f"record {rec.get('token')!r}: rotation is not a unit quaternion")
    return pose_matrix(t, q / np.linalg.norm(q))


def _panoptic_files(t: _Tables, root: Path, sample_data: dict) -> dict[str, Path]:
    """sample_data token → panoptic label file (empty where nuScenes-panoptic is not installed)."""
    if not t.path("panoptic").is_file():
        return {}
    out = {}
    for rec in t.load("panoptic"):
        sd = rec.get("sample_data_token")
        if sd not in sample_data:
            raise InputError(
                t.path("panoptic"),
                f"record {rec.get('token')!r}: sample_data token {sd!r} not found in sample_data.json",
            )
        out[sd] = root / t.field(rec, "filename", "panoptic", str)
    return out


@functools.lru_cache(maxsize=4)
def _index(version_dir: str, stamp: tuple) -> dict[str, list[Sweep]]:
    """Scene name → its LIDAR_TOP sweeps in order. Built once per process and version folder
    (``stamp``: the tables' sizes and times, so a changed table is read again)."""
    t = _Tables(Path(version_dir))
    root = Path(version_dir).parent
    lidar = {tok for tok, r in t.by_token("sensor").items() if r.get("channel") == LIDAR}
    calib = {tok: r for tok, r in t.by_token("calibrated_sensor").items() if r.get("sensor_token") in lidar}
    sweeps = t.by_token("sample_data", keep=lambda r: r.get("calibrated_sensor_token") in calib)
    needed = {r.get("ego_pose_token") for r in sweeps.values()}
    ego = t.by_token("ego_pose", keep=lambda r: r["token"] in needed)
    samples = t.by_token("sample")
    labels = _panoptic_files(t, root, sweeps)
    key_of_sample = {r["sample_token"]: tok for tok, r in sweeps.items() if r.get("is_key_frame")}
    out = {}
    for scene in t.load("scene"):
        name = scene.get("name") or scene.get("token")
        first = t.ref(samples, scene.get("first_sample_token"), "sample", "scene", f"scene {name}")
        tok = key_of_sample.get(first["token"])
        if tok is None:
            raise InputError(t.path("sample_data"), f"scene {name}: no {LIDAR} key frame for its first sample")
        chain: list[Sweep] = []
        seen = set()
        while tok:
            rec = t.ref(
                sweeps,
                tok,
                "sample_data",
                "sample_data",
                f"{LIDAR} sweep after {chain[-1].token!r}" if chain else f"scene {name}",
            )
            sample = t.ref(samples, rec.get("sample_token"), "sample", "sample_data", f"sample_data {tok}")
            if sample.get("scene_token") != scene.get("token") or tok in seen:
                break  # the chain has run into the next scene of the log
            seen.add(tok)
            pose_rec = t.ref(ego, rec.get("ego_pose_token"), "ego_pose", "sample_data", f"sample_data {tok}")
            cs_rec = t.ref(
                calib, rec.get("calibrated_sensor_token"), "calibrated_sensor", "sample_data", f"sample_data {tok}"
            )
            mount = _rigid(cs_rec, t, "calibrated_sensor")  # LIDAR_TOP → ego
            # a quaternion of a right-angle turn leaves ~1e-16 where 0 and 1 are meant: make them exact
            # (so that a point at y = 0 stays at 0 instead of landing on either side of a grid line)
            snapped = np.round(mount[:3, :3])
            mount[:3, :3] = np.where(np.abs(mount[:3, :3] - snapped) < 1e-12, snapped, mount[:3, :3])
            at_lidar = np.eye(4)
            at_lidar[:3, 3] = mount[:3, 3]
            pose = _rigid(pose_rec, t, "ego_pose") @ at_lidar
            chain.append(
                Sweep(
                    tok,
                    root / t.field(rec, "filename", "sample_data", str),
                    t.field(rec, "timestamp", "sample_data", int),
                    pose,
                    mount[:3, :3],
                    bool(rec.get("is_key_frame")),
                    labels.get(tok),
                )
            )
            tok = rec.get("next", "")
        out[name] = _in_time_order(chain, t)
    return out


def _in_time_order(chain: list[Sweep], t: _Tables) -> list[Sweep]:
    """``chain``, checked to run forward in time: a sweep stamped before the one it follows (its
    ``prev``) is an error naming both records."""
    for prev, s in zip(chain, chain[1:]):
        if s.timestamp < prev.timestamp:
            raise InputError(
                t.path("sample_data"),
                f"record {s.token!r}: timestamp {s.timestamp} is before that of the sweep it follows "
                f"({prev.token!r}, {prev.timestamp}): times must not decrease",
            )
    return chain


def version_dirs(root: Path) -> list[str]:
    """The table folders under ``root`` (those holding a scene.json)."""
    return sorted(d.name for d in root.iterdir() if d.is_dir() and (d / "scene.json").is_file())


def scene_index(version_dir: Path) -> dict[str, list[Sweep]]:
    stamp = tuple(
        (p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(version_dir.glob("*.json")) if p.is_file()
    )
    return _index(str(version_dir), stamp)


class NuScenesSequence(Sequence):
    def __init__(self, name: str, sweeps: list[Sweep], on_bad_scan: str = "fail", tables: tuple[Path, ...] = ()):
        """``tables``: the JSON tables the sweeps were read from (what an edit of makes it stale)."""
        super().__init__()
        self.id = name
        self.tables = tables
        self.on_bad_scan = on_bad_scan
        self._sweeps = {f"{i:06d}": s for i, s in enumerate(sweeps)}
        origin = np.linalg.inv(sweeps[0].pose)
        self._poses = {scan: origin @ s.pose for scan, s in self._sweeps.items()}
        self._t0 = sweeps[0].timestamp
        self.has_labels = any(s.label_file is not None for s in sweeps)
        self._n_points: dict[str, int] = {}
        self.scan_ids = []
        for scan in self._sweeps:
            try:
                self._check_sizes(scan)
            except InputError as err:
                self.skip_or_raise(err)
                continue
            self.scan_ids.append(scan)

    def metadata_files(self) -> list[Path]:
        return list(self.tables)

    def _check_sizes(self, scan: str) -> None:
        s = self._sweeps[scan]
        if not s.file.is_file():
            raise InputError(s.file, f"sweep file missing (sample_data {s.token} of scene {self.id})")
        size = s.file.stat().st_size
        if size == 0:
            raise InputError(s.file, "empty sweep (0 bytes)")
        if size % POINT_BYTES:
            raise InputError(s.file, f"size {size} bytes is not a multiple of {POINT_BYTES} (float32 × 5)")
        n = size // POINT_BYTES
        self._n_points[scan] = n
        if s.label_file is not None:
            if not s.label_file.is_file():
                raise InputError(s.label_file, f"panoptic label file missing for {s.file.name}")
            k = npz_length(s.label_file)
            if k != n:
                raise InputError(s.label_file, f"label count {k} ≠ point count {n} of {s.file.name}")

    def token(self, scan: str) -> str:
        """The scan's ``sample_data`` token."""
        return self._sweeps[scan].token

    def is_key_frame(self, scan: str) -> bool:
        return self._sweeps[scan].key_frame

    def scan_file(self, scan: str) -> Path:
        return self._sweeps[scan].file

    def label_file(self, scan: str) -> Path:
        s = self._sweeps[scan]
        return s.label_file or s.file.parent

    def n_points(self, scan: str) -> int:
        return self._n_points[scan]

    def points(self, scan: str) -> np.ndarray:
        s = self._sweeps[scan]
        pts = sensor_points(read_pcd_bin(s.file), s.file)
        pts[:, :3] = pts[:, :3].astype(np.float64) @ s.axes.T  # LIDAR_TOP axes → ego axes, at the LiDAR
        return pts

    def rings(self, scan: str) -> np.ndarray:
        """(N,) int16 ring (beam) index of every point."""
        return read_pcd_bin(self._sweeps[scan].file)[:, 4].astype(np.int16)

    def labels(self, scan: str) -> np.ndarray | None:
        s = self._sweeps[scan]
        if s.label_file is None:
            return None
        try:
            with np.load(s.label_file) as z:
                data = z["data"]
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
            raise InputError(s.label_file, f"not a readable panoptic .npz ({e})") from None
        if len(data) != self._n_points[scan]:
            raise InputError(s.label_file, f"label count {len(data)} ≠ point count {self._n_points[scan]}")
        return panoptic_to_labels(data)

    def pose(self, scan: str) -> np.ndarray:
        return self._poses[scan]

    def time(self, scan: str) -> float:
        return (self._sweeps[scan].timestamp - self._t0) * 1e-6


class NuScenes(Dataset):
    name = "nuscenes"

    def __init__(
        self, root: str | Path, sequences: list[str] | None = None, on_bad_scan: str = "fail", version: str = ""
    ):
        self.root = Path(root)
        self.on_bad_scan = on_bad_scan
        if not self.root.is_dir():
            raise InputError(self.root, "dataset root not found")
        found = version_dirs(self.root)
        if not version:
            if len(found) != 1:
                what = (
                    f"several table folders ({', '.join(found)})"
                    if found
                    else "no table folder (v1.0-mini/scene.json …)"
                )
                raise InputError(self.root, f"{what}: pass --set dataset.version=NAME")
            version = found[0]
        self.version_dir = self.root / version
        if version not in found:
            raise InputError(self.version_dir, f"no nuScenes tables here (found: {', '.join(found) or 'none'})")
        self.options = {"version": version}
        # the scene names come from the small scene table; the big ones are read when a scene is opened
        scenes = _Tables(self.version_dir).load("scene")
        available = [s.get("name") or s.get("token") for s in scenes]
        for s in sequences or []:
            if s not in available:
                raise InputError(
                    self.version_dir / "scene.json", f"scene {s!r} not found (e.g. {', '.join(available[:3])})"
                )
        self.sequence_ids = list(sequences) if sequences else available

    def sequence(self, seq_id: str) -> NuScenesSequence:
        sweeps = scene_index(self.version_dir).get(seq_id)
        if not sweeps:
            raise InputError(self.version_dir / "scene.json", f"scene {seq_id!r} has no {LIDAR} sweeps")
        tables = tuple(sorted(p for p in self.version_dir.glob("*.json") if p.is_file()))
        return NuScenesSequence(seq_id, sweeps, self.on_bad_scan, tables)


# From the reference configuration (DESIGN.md): Patchwork++ h = 1.84 m, th_seeds 0.5, th_dist 0.25,
# min_range 2 m, sectors [8, 16, 27, 16]; 80-sweep windows at 20 Hz, z divided by 4 after gridding (in the
# clustering features only), ego filter ‖(x, y)‖ < 2 m (a circle, not SemanticKITTI's ellipse).
ADAPTER = Adapter(
    name="nuscenes",
    dataset=NuScenes,
    presets={
        "nuscenes": {
            "ground": {
                "sensor_height": 1.84,
                "th_seeds": 0.5,
                "th_dist": 0.25,
                "min_range": 2.0,
                "num_sectors_each_zone": (8, 16, 27, 16),
                # scored against nuScenes' own classes (the flat surfaces), noise left out
                "ground_classes": FLAT_CLASSES,
                "unscored_classes": (NOISE,),
            },
            "aggregate": {
                "window": 80,
                "stride": 80,
                "z_scale": 0.25,
                "ego_radius": 2.0,
                "ego_center_x": 0.0,
                "ego_x_scale": 1.0,
            },
            "infer": {"jump": 5.0},  # a query's id is kept while its centroid moves ≤ 5 m (10 m elsewhere)
        }
    },
    rules={"*": EvalRules(ignore_classes=(NOISE,), no_instance=(-1,))},  # only −1 is "no instance"
    description="nuScenes (LIDAR_TOP sweeps at 20 Hz, nuScenes-panoptic labels on key frames)",
    options=NuScenesOptions,
)
