"""SemanticKITTI / KITTI odometry layout::

    <root>/sequences/<seq>/velodyne/NNNNNN.bin   float32 x, y, z, remission (N x 4), sensor frame
    <root>/sequences/<seq>/labels/NNNNNN.label   uint32 per point: semantic (low 16 bits), instance (high 16)
    <root>/sequences/<seq>/calib.txt             P0..P3 and Tr (velodyne → camera 0), 3x4 row-major
    <root>/sequences/<seq>/poses.txt             one 3x4 row-major camera pose per scan (camera i → camera 0)
    <root>/sequences/<seq>/times.txt             seconds per scan (optional)

Velodyne-frame pose: ``inv(Tr) · P · Tr`` (scan sensor frame → first scan's sensor frame).
Cheap checks (file sizes, pose rows, calib) happen when a sequence is opened, so a bad dataset stops
before any work; the check for non-finite values happens when a scan is read.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..errors import InputError
from .base import Dataset, EvalRules, Sequence, check_non_decreasing, check_points, check_rigid
from .registry import Adapter

POINT_BYTES = 16  # 4 × float32


def read_calib_tr(path: Path) -> np.ndarray:
    """(4, 4) float64 velodyne → camera-0 transform from a KITTI ``calib.txt``."""
    if not path.is_file():
        raise InputError(path, "missing calib.txt (needs the Tr velodyne → camera entry)")
    for n, line in enumerate(path.read_text().splitlines(), 1):
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                vals = [float(v) for v in rest.split()]
            except ValueError:
                raise InputError(path, f"line {n}: Tr is not numeric") from None
            if len(vals) != 12:
                raise InputError(path, f"line {n}: Tr needs 12 numbers, got {len(vals)}")
            if not np.isfinite(vals).all():
                raise InputError(path, f"line {n}: Tr holds a non-finite value (nan or inf)")
            return _rigid_tr(vals, path, n)
    raise InputError(path, "no Tr entry (velodyne → camera 3x4 transform)")


def _rigid_tr(vals: list[float], path: Path, line: int) -> np.ndarray:
    """(4, 4) of Tr's 12 numbers, checked to be a rotation and a translation: a scaled, sheared or
    mirrored Tr (or all zeros) would silently distort every pose made from it."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(vals).reshape(3, 4)
    try:
        check_rigid(T, path, line - 1)
    except InputError:
        raise InputError(
            path,
            f"line {line}: Tr is not a rigid transform (its rotation part must be orthonormal with determinant +1)",
        ) from None
    return T


def read_poses(path: Path) -> np.ndarray:
    """(S, 4, 4) float64 poses from a KITTI ``poses.txt`` (one 3x4 row-major matrix per line)."""
    if not path.is_file():
        raise InputError(path, "missing poses.txt (one 3x4 pose per scan)")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise InputError(path, f"line {n}: not numeric") from None
        if len(vals) != 12:
            raise InputError(path, f"line {n}: expected 12 numbers (a 3x4 pose), got {len(vals)}")
        if not np.isfinite(vals).all():
            raise InputError(path, f"line {n}: the pose holds a non-finite value (nan or inf)")
        rows.append(vals)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        poses[:, :3, :4] = np.asarray(rows).reshape(-1, 3, 4)
    for i, T in enumerate(poses):
        check_rigid(T, path, i)
    return poses


def read_times(path: Path, n: int) -> np.ndarray:
    """(S,) float64 seconds, finite and never decreasing; 0.1 s steps (10 Hz) when ``times.txt`` is absent."""
    if not path.is_file():
        return np.arange(n, dtype=np.float64) * 0.1
    lines, values = [], []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        for v in line.split():
            lines.append(k)
            values.append(_time_value(v, path, k))
    if len(values) != n:
        raise InputError(path, f"{len(values)} time rows for {n} scans")
    t = np.array(values, dtype=np.float64)
    return check_non_decreasing(t, path, lambda i: f"line {lines[i]}", "scan")


def _time_value(text: str, path: Path, line: int) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(path, f"line {line}: not numeric") from None
    if not np.isfinite(v):
        raise InputError(path, f"line {line}: the time is not finite ({text})")
    return v


def metadata_files(
    sensor_poses: np.ndarray, times: np.ndarray, tr: np.ndarray, calib_lines: tuple[str, ...] = ()
) -> dict[str, bytes]:
    """The bytes of a sequence's poses.txt (camera frame, relative to the first scan), times.txt
    (seconds from the first scan) and calib.txt, by file name.

    sensor_poses: (S, 4, 4) sensor → any common frame; times: (S,) seconds; tr: (4, 4) velodyne → camera 0."""
    rel = np.linalg.inv(sensor_poses[0]) @ sensor_poses
    cam = tr @ rel @ np.linalg.inv(tr)
    poses = io.BytesIO()
    np.savetxt(poses, cam[:, :3, :].reshape(len(cam), 12), fmt="%.12e")
    tr_line = "Tr: " + " ".join(f"{v:.12e}" for v in tr[:3].reshape(-1))
    return {
        "poses.txt": poses.getvalue(),
        "times.txt": "".join(f"{t - times[0]:.6e}\n" for t in times).encode(),
        "calib.txt": "".join(f"{line}\n" for line in (*calib_lines, tr_line)).encode(),
    }


def write_metadata(
    seq_dir: Path, sensor_poses: np.ndarray, times: np.ndarray, tr: np.ndarray, calib_lines: tuple[str, ...] = ()
) -> None:
    """poses.txt, times.txt and calib.txt of a sequence into ``seq_dir`` (see ``metadata_files``)."""
    for name, data in metadata_files(sensor_poses, times, tr, calib_lines).items():
        (seq_dir / name).write_bytes(data)


class SemanticKittiSequence(Sequence):
    def __init__(self, root: Path, seq_id: str, on_bad_scan: str = "fail"):
        super().__init__()
        self.id = seq_id
        self.on_bad_scan = on_bad_scan
        self.dir = root / "sequences" / seq_id
        velo = self.dir / "velodyne"
        if not velo.is_dir():
            raise InputError(velo, "missing velodyne/ folder")
        bins = self._scan_files(velo)
        if not bins:
            raise InputError(velo, "no .bin scans")
        self._bins = {p.stem: p for p in bins}
        all_ids = [p.stem for p in bins]
        self._frame = {s: i for i, s in enumerate(all_ids)}

        tr = read_calib_tr(self.dir / "calib.txt")
        cam_poses = read_poses(self.dir / "poses.txt")
        if len(cam_poses) != len(bins):
            raise InputError(self.dir / "poses.txt", f"{len(cam_poses)} pose rows for {len(bins)} scans in velodyne/")
        tr_inv = np.linalg.inv(tr)
        self._poses = tr_inv @ cam_poses @ tr
        self._times = read_times(self.dir / "times.txt", len(bins))

        self.labels_dir = self.dir / "labels"
        self.has_labels = self.labels_dir.is_dir()
        self._n_points: dict[str, int] = {}
        self.scan_ids = []
        for s in all_ids:
            try:
                self._check_sizes(s)
            except InputError as err:
                self.skip_or_raise(err)
                continue
            self.scan_ids.append(s)

    def _check_sizes(self, scan: str) -> None:
        path = self._bins[scan]
        size = path.stat().st_size
        if size == 0:
            raise InputError(path, "empty scan (0 bytes)")
        if size % POINT_BYTES:
            raise InputError(path, f"size {size} bytes is not a multiple of {POINT_BYTES} (float32 x, y, z, remission)")
        n = size // POINT_BYTES
        self._n_points[scan] = n
        if self.has_labels:
            lp = self.label_file(scan)
            if not lp.is_file():
                raise InputError(lp, "label file missing for this scan")
            lsize = lp.stat().st_size
            if lsize % 4 or lsize // 4 != n:
                raise InputError(lp, f"label count {lsize / 4:g} ≠ point count {n} of {path.name}")

    def label_file(self, scan: str) -> Path:
        return self.labels_dir / f"{scan}.label"

    def scan_file(self, scan: str) -> Path:
        return self._bins[scan]

    def n_points(self, scan: str) -> int:
        return self._n_points[scan]

    def points(self, scan: str) -> np.ndarray:
        path = self._bins[scan]
        pts = np.fromfile(path, dtype=np.float32)
        if pts.size % 4:
            raise InputError(path, f"size {pts.nbytes} bytes is not a multiple of {POINT_BYTES}")
        return check_points(pts.reshape(-1, 4), path)

    def labels(self, scan: str) -> np.ndarray | None:
        if not self.has_labels:
            return None
        lp = self.label_file(scan)
        lab = np.fromfile(lp, dtype=np.uint32)
        if len(lab) != self._n_points[scan]:
            raise InputError(lp, f"label count {len(lab)} ≠ point count {self._n_points[scan]}")
        return lab

    def _scan_files(self, velo: Path) -> list[Path]:
        """The scans of ``velodyne/``: files named by their index (``000000.bin``); any other .bin is a
        bad scan (an error, or skipped and listed with ``--on-bad-scan skip``), never counted."""
        bins = []
        for p in sorted(velo.glob("*.bin")):
            if p.stem.isdigit():
                bins.append(p)
            else:
                self.skip_or_raise(
                    InputError(p, "not a scan: scans in velodyne/ are named by their index, e.g. 000000.bin")
                )
        return bins

    def metadata_files(self) -> list[Path]:
        return [self.dir / name for name in ("calib.txt", "poses.txt", "times.txt")]

    def pose(self, scan: str) -> np.ndarray:
        return self._poses[self._frame[scan]]

    def time(self, scan: str) -> float:
        return float(self._times[self._frame[scan]])


class SemanticKitti(Dataset):
    name = "semantickitti"

    def __init__(self, root: str | Path, sequences: list[str] | None = None, on_bad_scan: str = "fail"):
        self.root = Path(root)
        self.on_bad_scan = on_bad_scan
        seq_root = self.root / "sequences"
        if not self.root.is_dir():
            raise InputError(self.root, "dataset root not found")
        if not seq_root.is_dir():
            raise InputError(seq_root, "missing sequences/ folder (expected the SemanticKITTI layout)")
        available = sorted(d.name for d in seq_root.iterdir() if (d / "velodyne").is_dir())
        if sequences is None:
            if not available:
                raise InputError(seq_root, "no sequences with a velodyne/ folder")
            self.sequence_ids = available
        else:
            for s in sequences:
                if s not in available:
                    raise InputError(seq_root / s, f"sequence not found (available: {', '.join(available) or 'none'})")
            self.sequence_ids = list(sequences)

    def sequence(self, seq_id: str) -> SemanticKittiSequence:
        return SemanticKittiSequence(self.root, seq_id, self.on_bad_scan)


# learning_map → 0: unlabeled, outlier, other-structure, other-object
RULES = EvalRules(ignore_classes=(0, 1, 52, 99), no_instance=(0, -1))

# "sim": the simulator writes this layout with exact labels; the parameters are SemanticKITTI's, but
# for the units: SemanticKITTI's sequences (271–4,661 scans) run ground, validmap and objects in chunks
# of ≤ 250 scans (00–10: 100 units each; ground's F1 and S_assoc^temp within 0.0003 of whole
# sequences, docs/results/notes/ground_chunks.md; validmap's and objects' values equal to whole
# sequences', docs/results/notes/chunked_units.md), while simulated sequences stay one unit each (a
# chunk_scans in their fingerprints would change every recorded model's fingerprint for sequences
# ≤ 250 scans that no chunk would split).
ADAPTER = Adapter(
    name="semantickitti",
    dataset=SemanticKitti,
    presets={"semantickitti": {stage: {"chunk_scans": 250} for stage in ("ground", "validmap", "objects")}, "sim": {}},
    rules={"*": RULES},
    description="SemanticKITTI / KITTI odometry folders (and the simulator's output)",
)
