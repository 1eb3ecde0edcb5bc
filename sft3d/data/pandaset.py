"""PandaSet layout (https://pandaset.org; no devkit on the package registry, so read with pandas)::

    <root>/<seq>/lidar/NN.pkl.gz            one pandas DataFrame per frame (NN = 00, 01, …), a row per
                                            point: x, y, z (metres, WORLD frame), i (intensity 0–255),
                                            t (seconds), d (sensor: 0 = Pandar64, 1 = PandarGT)
    <root>/<seq>/lidar/poses.json           per frame {"position": {x, y, z}, "heading": {w, x, y, z}}:
                                            the LiDAR's pose in the world
    <root>/<seq>/lidar/timestamps.json      per frame, seconds
    <root>/<seq>/annotations/semseg/NN.pkl.gz    DataFrame ``class`` per point, rows as in lidar/NN
                                                 (only some sequences have it)
    <root>/<seq>/annotations/cuboids/NN.pkl.gz   DataFrame, a row per cuboid: uuid (stable over the
                                                 sequence), label, yaw, position.{x,y,z} (world),
                                                 dimensions.{x,y,z}, cuboids.sensor_id, cuboids.sibling_id

**Pickles run code when they are loaded.** Only the files above are ever unpickled (``pandas.read_pickle``,
nothing else in the dataset), and what comes out must be a DataFrame with the expected columns; never
point ``--root`` at PandaSet files from a source you do not trust.

Points go into the sensor frame with the inverse of the frame's pose, and their axes are turned from
PandaSet's (y forward, x right: its cuboids' yaw 0 points along +y) to the pipeline's (x forward, y
left). ``--set dataset.sensor=64`` (default) keeps the Pandar64's points, ``gt`` the PandarGT's,
``both`` all; every sensor's points are in the frame of ``lidar/poses.json``.

Labels (where cuboids exist), as the reference builds its instances: a point inside a cuboid gets the
cuboid's track (``uuid`` → 1, 2, … in order of first appearance; a PandarGT-side duplicate of a moving
object's cuboid, ``cuboids.sensor_id`` 1, gets its sibling's track) and the cuboid's class, so that a
cuboid is one ground-truth instance; every other point keeps its semseg class (0 without semseg) and
no instance. A point inside several cuboids takes the smallest.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import InputError
from ..ops.boxes import cuboid_members
from ..ops.frames import pose_matrix
from ..params import StageParams
from .base import Dataset, EvalRules, Sequence, check_non_decreasing, check_points
from .registry import Adapter

# PandaSet's semantic classes (annotations/semseg/classes.json), id → name
CLASSES = (
    "Smoke", "Exhaust", "Spray or rain", "Reflection", "Vegetation", "Ground", "Road", "Lane Line Marking",
    "Stop Line Marking", "Other Road Marking", "Sidewalk", "Driveway", "Car", "Pickup Truck", "Medium-sized Truck",
    "Semi-truck", "Towed Object", "Motorcycle", "Other Vehicle - Construction Vehicle", "Other Vehicle - Uncommon",
    "Other Vehicle - Pedicab", "Emergency Vehicle", "Bus", "Personal Mobility Device", "Motorized Scooter", "Bicycle",
    "Train", "Trolley", "Tram / Subway", "Pedestrian", "Pedestrian with Object", "Animals - Bird", "Animals - Other",
    "Pylons", "Road Barriers", "Signs", "Cones", "Construction Signs", "Temporary Construction Barriers",
    "Rolling Containers", "Building", "Other Static Object",
)  # fmt: skip
CLASS_ID = {name: i + 1 for i, name in enumerate(CLASSES)}
GROUND_CLASSES = tuple(CLASS_ID[c] for c in CLASSES[5:12])  # Ground … Driveway
# not surfaces: no ground truth for the ground score (0: no semseg)
UNSCORED_CLASSES = (0, *(CLASS_ID[c] for c in ("Smoke", "Exhaust", "Spray or rain", "Reflection")))
SENSORS = {"64": (0,), "gt": (1,), "both": (0, 1)}
# pipeline axes (x forward, y left, z up) from PandaSet's LiDAR axes (y forward, x right, z up)
AXES = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
LIDAR_COLUMNS = ("x", "y", "z", "i", "d")
CUBOID_COLUMNS = ("uuid", "label", "yaw", "position.x", "position.y", "position.z") + tuple(
    f"dimensions.{a}" for a in "xyz"
)
FRAME = re.compile(r"^(\d+)\.pkl\.gz$")


class PandaSetOptions(StageParams):
    """``--set dataset.sensor=gt``: whose points to read (Pandar64, PandarGT, or both)."""

    sensor: Literal["64", "gt", "both"] = "64"


def read_frame(path: Path, columns: tuple[str, ...]):
    """A pandas DataFrame from one of PandaSet's ``.pkl.gz`` files, checked to be a DataFrame with
    ``columns``: anything else is an error naming the file (and is never used)."""
    import pandas as pd  # the pandaset extra; imported only where PandaSet is read

    try:
        df = pd.read_pickle(path, compression="gzip")
    except Exception as e:  # unpickling can fail in any way a damaged or foreign file makes it
        raise InputError(path, f"not a readable pandas pickle ({type(e).__name__}: {e})") from None
    if not isinstance(df, pd.DataFrame):
        raise InputError(path, f"holds a {type(df).__name__}, expected a pandas DataFrame")
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise InputError(path, f"missing columns {missing} (has {list(df.columns)[:8]})")
    return df


def pose_from_json(entry, path: Path, row: int) -> np.ndarray:
    """(4, 4) float64 LiDAR → world of one ``poses.json`` entry, checked."""
    try:
        t = [float(entry["position"][k]) for k in "xyz"]
        q = np.array([float(entry["heading"][k]) for k in "wxyz"])
    except (KeyError, TypeError, ValueError):
        raise InputError(path, f"entry {row}: needs position {{x, y, z}} and heading {{w, x, y, z}}") from None
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise InputError(path, f"entry {row}: the pose holds a non-finite value (nan or inf)")
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise InputError(path, f"entry {row}: heading is not a unit quaternion")
    return pose_matrix(np.array(t), q / np.linalg.norm(q))


def read_json_list(path: Path, what: str) -> list:
    if not path.is_file():
        raise InputError(path, f"missing {path.name} ({what})")
    try:
        doc = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(path, f"not valid JSON ({e})") from None
    if not isinstance(doc, list):
        raise InputError(path, f"expected a JSON list ({what})")
    return doc


def read_times(path: Path) -> np.ndarray:
    """(S,) float64 seconds of ``timestamps.json``: numbers, finite, never decreasing."""
    t = np.array([_seconds(v, path, i) for i, v in enumerate(read_json_list(path, "one time per frame"))])
    return check_non_decreasing(t, path, lambda i: f"entry {i}", "frame", fmt=".6f")


def _seconds(v, path: Path, i: int) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(path, f"entry {i}: {json.dumps(v)[:40]} is not a time in seconds")
    try:
        t = float(v)
    except OverflowError:  # an integer beyond float64
        t = math.inf
    if not math.isfinite(t):
        raise InputError(path, f"entry {i}: the time is not finite ({json.dumps(v)[:40]})")
    return t


class PandaSetSequence(Sequence):
    def __init__(self, root: Path, seq_id: str, on_bad_scan: str = "fail", sensor: str = "64"):
        super().__init__()
        self.id = seq_id
        self.on_bad_scan = on_bad_scan
        self.sensors = SENSORS[sensor]
        self.dir = root / seq_id
        self.lidar = self.dir / "lidar"
        if not self.lidar.is_dir():
            raise InputError(self.lidar, "missing lidar/ folder")
        poses_file = self.lidar / "poses.json"
        world = [
            pose_from_json(e, poses_file, i) for i, e in enumerate(read_json_list(poses_file, "one pose per frame"))
        ]
        times = read_times(self.lidar / "timestamps.json")
        if len(times) != len(world):
            raise InputError(self.lidar / "timestamps.json", f"{len(times)} times for {len(world)} poses in poses.json")
        frames = self._frame_files(len(world), poses_file)
        ann = self.dir / "annotations"
        self.semseg_dir = ann / "semseg" if (ann / "semseg").is_dir() else None
        self.cuboids_dir = ann / "cuboids" if (ann / "cuboids").is_dir() else None
        self.has_labels = self.cuboids_dir is not None
        sensor_world = [P @ np.linalg.inv(AXES) for P in world]  # pipeline sensor axes → world
        self._world = dict(zip([f.name.split(".")[0] for f in frames], sensor_world))
        first = np.linalg.inv(sensor_world[0])
        self._poses = {s: first @ P for s, P in self._world.items()}
        self._times = {s: float(t - times[0]) for s, t in zip(self._world, times)}
        self._files = {f.name.split(".")[0]: f for f in frames}
        self._frame: tuple[str, dict] | None = None  # the last frame read (points, then labels, read it)
        self._tracks: dict[str, int] | None = None
        self._n_points: dict[str, int] = {}
        self.scan_ids = []
        for scan in self._files:
            try:
                self._check_files(scan)
            except InputError as err:
                self.skip_or_raise(err)
                continue
            self.scan_ids.append(scan)

    def metadata_files(self) -> list[Path]:
        return [self.lidar / "poses.json", self.lidar / "timestamps.json"]

    def _frame_files(self, n: int, poses_file: Path) -> list[Path]:
        """lidar/00.pkl.gz … for the n poses; any other frame file is an error naming it."""
        named = {}
        for p in sorted(self.lidar.glob("*.pkl.gz")):
            m = FRAME.match(p.name)
            if not m or int(m.group(1)) >= n:
                raise InputError(
                    p, f"not one of the {n} frames of poses.json (frames are 00.pkl.gz … {n - 1:02d}.pkl.gz)"
                )
            named[int(m.group(1))] = p
        width = len(next(iter(named.values())).name.split(".")[0]) if named else 2
        return [named.get(i, self.lidar / f"{i:0{width}d}.pkl.gz") for i in range(n)]

    def _check_files(self, scan: str) -> None:
        if not self._files[scan].is_file():
            raise InputError(self._files[scan], f"frame file missing (poses.json has {len(self._files)} frames)")
        for d, what in ((self.semseg_dir, "semseg"), (self.cuboids_dir, "cuboids")):
            if d is not None and not (d / f"{scan}.pkl.gz").is_file():
                raise InputError(d / f"{scan}.pkl.gz", f"{what} file missing for lidar/{scan}.pkl.gz")

    def _read(self, scan: str) -> dict:
        """World xyz (N, 3) float64, intensity (N,), sensor (N,) of the whole frame; kept for the next call."""
        if self._frame is None or self._frame[0] != scan:
            df = read_frame(self._files[scan], LIDAR_COLUMNS)
            xyz = df[["x", "y", "z"]].to_numpy(dtype=np.float64)
            frame = {"xyz": xyz, "i": df["i"].to_numpy(dtype=np.float64), "d": df["d"].to_numpy()}
            frame["keep"] = np.isin(frame["d"], self.sensors)
            self._frame = (scan, frame)
            self._n_points[scan] = int(frame["keep"].sum())
        return self._frame[1]

    def scan_file(self, scan: str) -> Path:
        return self._files[scan]

    def label_file(self, scan: str) -> Path:
        return (self.semseg_dir or self.cuboids_dir or self.lidar) / f"{scan}.pkl.gz"

    def n_points(self, scan: str) -> int:
        if scan not in self._n_points:
            self._read(scan)
        return self._n_points[scan]

    def points(self, scan: str) -> np.ndarray:
        f = self._read(scan)
        T = np.linalg.inv(self._world[scan])  # world → the pipeline's sensor frame
        xyz = f["xyz"][f["keep"]]
        sensor = xyz @ T[:3, :3].T + T[:3, 3]
        # A point that lay on a plane of the sensor frame comes back ~1e-14 m off it, on either side:
        # at y = 0 that is either end of Patchwork++'s sector ring (atan2 jumps from 0 to 2π), which
        # its adaptive thresholds carry into later scans. Within a nanometre of 0 is 0.
        sensor[np.abs(sensor) < 1e-9] = 0.0
        pts = np.empty((len(xyz), 4), dtype=np.float32)
        pts[:, :3] = sensor
        pts[:, 3] = f["i"][f["keep"]] / 255.0
        return check_points(pts, self._files[scan])

    def labels(self, scan: str) -> np.ndarray | None:
        if not self.has_labels:
            return None
        f = self._read(scan)
        n_all = len(f["xyz"])
        sem = np.zeros(n_all, dtype=np.uint32)
        if self.semseg_dir is not None:
            path = self.semseg_dir / f"{scan}.pkl.gz"
            cls = read_frame(path, ("class",))["class"]
            if len(cls) != n_all:
                raise InputError(path, f"label count {len(cls)} ≠ point count {n_all} of lidar/{scan}.pkl.gz")
            sem = _class_ids(cls, path)
        out = sem.copy()
        boxes, track, klass, sensor = self._cuboids(scan)
        for d in self.sensors:  # a cuboid of sensor −1 holds every sensor's points, else only its own
            pts = np.flatnonzero(f["d"] == d)
            use = np.flatnonzero((sensor == -1) | (sensor == d))
            member = cuboid_members(f["xyz"][pts], boxes[use])
            hit = member >= 0
            m = use[member[hit]]
            out[pts[hit]] = klass[m] | (track[m] << np.uint32(16))
        return out[f["keep"]]

    def _cuboids(self, scan: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(M, 7) boxes (x, y, z, dx, dy, dz, yaw; world), (M,) uint32 tracks and classes, (M,) sensor ids."""
        path = self.cuboids_dir / f"{scan}.pkl.gz"
        df = read_frame(path, CUBOID_COLUMNS)
        tracks = self.tracks()
        cols = ["position.x", "position.y", "position.z", "dimensions.x", "dimensions.y", "dimensions.z", "yaw"]
        boxes = df[cols].to_numpy(dtype=np.float64)
        if not np.isfinite(boxes).all():
            raise InputError(path, "a cuboid holds a non-finite value (nan or inf)")
        keys = _track_keys(df)
        track = np.array([tracks[k] for k in keys], dtype=np.uint32)
        klass = np.array([CLASS_ID.get(str(c), 0) for c in df["label"]], dtype=np.uint32)
        return boxes, track, klass, _sensor_ids(df)

    def tracks(self) -> dict[str, int]:
        """Cuboid track key (uuid) → instance id 1, 2, … over the sequence, by first appearance."""
        if self._tracks is None:
            tracks: dict[str, int] = {}
            for scan in self._files:
                path = self.cuboids_dir / f"{scan}.pkl.gz"
                if not path.is_file():
                    continue
                for key in sorted(set(_track_keys(read_frame(path, CUBOID_COLUMNS)))):
                    tracks.setdefault(key, len(tracks) + 1)
            if len(tracks) >= 1 << 16:
                raise InputError(self.cuboids_dir, f"{len(tracks)} cuboid tracks: more than 65535 do not fit a label")
            self._tracks = tracks
        return self._tracks

    def pose(self, scan: str) -> np.ndarray:
        return self._poses[scan]

    def time(self, scan: str) -> float:
        return self._times[scan]


def _class_ids(column, path: Path) -> np.ndarray:
    """(N,) uint32 of semseg's ``class`` column (integers, or their digits as strings as the devkit
    documents it); anything else is an error naming the file."""
    import pandas as pd

    try:
        ids = pd.to_numeric(column, errors="raise").to_numpy()
    except (ValueError, TypeError):
        raise InputError(path, "'class' holds values that are not class ids") from None
    if len(ids) and (ids.min() < 0 or ids.max() >= 1 << 16 or not np.array_equal(ids, np.round(ids))):
        raise InputError(path, "'class' holds values that are not class ids (0–65535)")
    return ids.astype(np.uint32)


def _sensor_ids(df) -> np.ndarray:
    if "cuboids.sensor_id" not in df.columns:
        return np.full(len(df), -1, dtype=np.int64)
    return df["cuboids.sensor_id"].fillna(-1).to_numpy(dtype=np.int64)


def _track_keys(df) -> list[str]:
    """Each cuboid's track: its uuid, or for a PandarGT-side duplicate (sensor id 1) its sibling's."""
    sensor = _sensor_ids(df)
    sibling = df["cuboids.sibling_id"] if "cuboids.sibling_id" in df.columns else [None] * len(df)
    return [
        str(sib) if s == 1 and isinstance(sib, str) and sib else str(u)
        for u, s, sib in zip(df["uuid"], sensor, sibling)
    ]


class PandaSet(Dataset):
    name = "pandaset"

    def __init__(
        self, root: str | Path, sequences: list[str] | None = None, on_bad_scan: str = "fail", sensor: str = "64"
    ):
        self.root = Path(root)
        self.on_bad_scan = on_bad_scan
        self.sensor = sensor
        self.options = {"sensor": sensor}
        if not self.root.is_dir():
            raise InputError(self.root, "dataset root not found")
        available = sorted(d.name for d in self.root.iterdir() if (d / "lidar").is_dir())
        if not available:
            raise InputError(self.root, "no PandaSet sequences here (expected <seq>/lidar/00.pkl.gz …)")
        for s in sequences or []:
            if s not in available:
                raise InputError(self.root / s, f"sequence not found (available: {', '.join(available)})")
        self.sequence_ids = list(sequences) if sequences else available

    def sequence(self, seq_id: str) -> PandaSetSequence:
        return PandaSetSequence(self.root, seq_id, self.on_bad_scan, self.sensor)


ADAPTER = Adapter(
    name="pandaset",
    dataset=PandaSet,
    presets={
        "pandaset": {
            "ground": {"ground_classes": GROUND_CLASSES, "unscored_classes": UNSCORED_CLASSES},
            "aggregate": {"ego_radius": 0.0},  # points are already in the world frame
        }
    },
    rules={"*": EvalRules(ignore_classes=(), no_instance=())},  # every predicted label counts
    description="PandaSet (pandas pickles per frame; instances from the tracked cuboids)",
    options=PandaSetOptions,
)
