"""Typed parameters per stage, dataset presets, and how a run's parameters are resolved.

Resolution order (later wins): the stage's defaults → the dataset preset → the ``--config`` TOML file
→ ``--set stage.param=value`` overrides. Every value is checked against the parameter's type.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..ops.labels import GROUND_CLASSES


@dataclass(frozen=True)
class GroundParams:
    """Patchwork++ parameters (names as in ``pypatchworkpp.Parameters``; defaults = the library's).

    Distances in metres, angles in degrees; the zone model is centred on the sensor.
    """

    sensor_height: float = 1.723
    num_iter: int = 3
    num_lpr: int = 20
    num_min_pts: int = 10
    th_seeds: float = 0.125
    th_dist: float = 0.125
    th_seeds_v: float = 0.25
    th_dist_v: float = 0.1
    max_range: float = 80.0
    min_range: float = 2.7
    uprightness_thr: float = 0.707
    adaptive_seed_selection_margin: float = -1.2
    RNR_ver_angle_thr: float = -15.0
    RNR_intensity_thr: float = 0.2
    # Not initialised by the Python binding (reads garbage if left unset), so set explicitly.
    intensity_thr: float = 0.0
    max_flatness_storage: int = 1000
    max_elevation_storage: int = 1000
    enable_RNR: bool = True
    enable_RVPF: bool = True
    enable_TGR: bool = True
    num_zones: int = 4
    num_rings_of_interest: int = 4
    num_sectors_each_zone: tuple[int, ...] = (16, 32, 54, 32)
    num_rings_each_zone: tuple[int, ...] = (2, 4, 4, 4)
    elevation_thr: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    flatness_thr: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    # True: one Patchwork++ object per sequence, scans in order, so its thresholds adapt from scan to
    # scan as in the reference. False: a fresh object per scan (every scan independent of the others).
    stateful: bool = True
    # SemanticKITTI classes counted as ground when scoring against labels.
    ground_classes: tuple[int, ...] = GROUND_CLASSES


@dataclass(frozen=True)
class AggregateParams:
    """Windows of scans in the sequence frame, grouped into 4D cells (the reference's grid_sample).

    Every point (ground included) goes into a cell; a cell's ground flag and ego distance are those
    of its first point, as in the reference."""

    window: int = 40  # scans per window
    stride: int = 40  # scans between window starts (< window: overlapping windows)
    voxel: float = 0.05  # metres, x, y and z
    frames_per_cell: int = 5
    time_scale: float = 0.03  # the 4th coordinate is (mean frame index in the window) × time_scale
    z_scale: float = 1.0  # z is multiplied by this before gridding and clustering (nuScenes: 0.25)
    ego_radius: float = 2.2  # metres of elliptic distance (sensor frame); 0 switches the filter off
    ego_center_x: float = 0.5
    ego_x_scale: float = 0.75
    # False: no grid, every point is its own cell (TARL-Seg's full-resolution clustering)
    grid: bool = True
    # "sequence": the sequence frame (the reference's); "last": the frame of the window's last scan (TARL)
    frame: str = "sequence"


@dataclass(frozen=True)
class ClusterParams:
    """HDBSCAN on a window's non-ground cells.

    method: "sft3d" (exact minimum spanning tree + the library's condensed-tree rules, in numba: the
    same clustering as exact hdbscan, >10× faster), "hdbscan" (the library, exact tree),
    "hdbscan-approx" (the library's default approximate tree, which the original scripts ran) or
    "fast_hdbscan"."""

    method: str = "sft3d"
    min_cluster_size: int = 300  # cells
    min_samples: int = 1
    min_points: int = 50  # segments with fewer points over the window become noise (−1)
    knn: int = 6  # neighbours per cell that resolve most of the spanning tree's searches ("sft3d"; measured fastest)
    max_segments: int = 0  # keep only this many largest clusters (by cells) per window; 0 keeps all (TARL: 50)
    leaf_size: int = 100  # KD-tree leaf size of the hdbscan library methods, as in the reference


@dataclass(frozen=True)
class LinkParams:
    """Window-local segments → sequence-long ids ("++" linking)."""

    iou_threshold: float = 0.5  # BEV convex-hull IoU (or point IoU with overlapping windows) to link
    min_points: int = 5  # a segment needs this many points in the boundary scan to be linked
    # Move each hull of window k by its segment's centroid step between the window's last two scans
    # before comparing it with window k+1's first scan: moving objects then overlap themselves.
    # False: the plain rule (no motion model).
    motion_compensation: bool = True


@dataclass(frozen=True)
class ValidMapParams:
    """BEV grid per scan in the sequence frame; a cell is valid when it holds ground points.

    0.5 m: at 20–30 m a 64-beam scan's ground rings are ~0.5–1 m apart, so finer cells leave the
    road riddled with holes between rings, and coarser ones smear curbs and road edges."""

    cell: float = 0.5  # metres
    min_points: int = 1  # ground points for a cell to be valid


@dataclass(frozen=True)
class ObjectsParams:
    """Which linked tracks become object snippets.

    Defaults measured on 80 simulated scans against their ground truth (README): of 259 tracks with
    ≥ 3 frames, 63 are mostly things; extent ≤ 6 m, height 0.5–2.5 m keeps 97 tracks, 56 % of them
    things and 86 % of all things (extent ≤ 12 m: 45 % / 97 %; height ≤ 4 m: 45 % / 86 %)."""

    min_points: int = 30  # per frame
    min_frames: int = 3  # consecutive frames, each with min_points
    max_extent: float = 6.0  # metres, longest side of the BEV box in any frame (walls, buildings)
    max_height: float = 2.5  # metres above the local ground (trees, facades)
    min_height: float = 0.5  # metres: flatter segments are ground remnants, curbs, road markings


@dataclass(frozen=True)
class SynthParams:
    """Synthetic sequences: database objects pasted into base windows of real (or simulated) scans."""

    n_objects: int = 600  # sampled per synthetic sequence (with replacement beyond the database size)
    n_sequences: int = 1
    length: int = 40  # scans per synthetic sequence
    seed: int = 0
    scale_min: float = 0.9
    scale_max: float = 1.1
    occlusion: bool = True  # range-image line of sight between base and pasted points
    occlusion_margin: float = 0.25  # metres nearer another surface must be to hide a point
    ego_clearance: float = 3.0  # metres kept free around the sensor
    obstacle_cell: float = 0.2  # metres: BEV raster of the base scene's non-ground points


STAGE_PARAMS: dict[str, type] = {
    "ground": GroundParams,
    "aggregate": AggregateParams,
    "cluster": ClusterParams,
    "link": LinkParams,
    "validmap": ValidMapParams,
    "objects": ObjectsParams,
    "synth": SynthParams,
}

def _coerce(value: Any, typ: Any, where: str) -> Any:
    """``value`` (from TOML or a ``--set`` string) as ``typ``, or a ConfigError naming ``where``."""
    origin = typing.get_origin(typ)
    if origin is tuple:
        (item_t, _ellipsis) = typing.get_args(typ)
        if isinstance(value, str):
            text = value.strip().strip("[]()")
            value = [v for v in (p.strip() for p in text.split(",")) if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_coerce(v, item_t, where) for v in value)
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in ("true", "1", "yes", "on", "false", "0", "no", "off"):
            return value.strip().lower() in ("true", "1", "yes", "on")
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if typ is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
    if typ is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if typ is str:
        return str(value)
    raise ConfigError(f"{where}: unsupported parameter type {typ!r}")


def apply_overrides(params: Any, overrides: dict[str, Any], stage: str, source: str) -> Any:
    """A copy of the ``params`` dataclass with ``overrides`` applied and type-checked."""
    hints = typing.get_type_hints(type(params))
    names = [f.name for f in dataclasses.fields(params)]
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            raise ConfigError(f"{source}: unknown parameter {stage}.{key} (known: {', '.join(names)})")
        changes[key] = _coerce(value, hints[key], f"{source}: {stage}.{key}")
    return dataclasses.replace(params, **changes)


def parse_set(items: tuple[str, ...] | list[str]) -> dict[str, dict[str, str]]:
    """``["ground.sensor_height=1.8"]`` → ``{"ground": {"sensor_height": "1.8"}}``."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        stage, dot, param = key.strip().partition(".")
        if not sep or not dot or not stage or not param:
            raise ConfigError(f"--set {item!r}: expected stage.param=value, e.g. ground.sensor_height=1.8")
        out.setdefault(stage, {})[param] = value.strip()
    return out


@dataclass
class FileConfig:
    """What a ``--config`` TOML file holds: ``[dataset]`` (name, root, sequences), ``store``, stage tables."""

    path: Path | None = None
    dataset: dict[str, Any] = dataclasses.field(default_factory=dict)
    store: str | None = None
    stages: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)


def load_config_file(path: str | Path | None) -> FileConfig:
    if path is None:
        return FileConfig()
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None
    cfg = FileConfig(path=p)
    for key, value in doc.items():
        if key == "dataset":
            unknown = set(value) - {"name", "root", "sequences"}
            if unknown:
                raise ConfigError(f"{p}: unknown [dataset] keys {sorted(unknown)} (known: name, root, sequences)")
            cfg.dataset = dict(value)
        elif key == "store":
            cfg.store = str(value)
        elif key in STAGE_PARAMS:
            if not isinstance(value, dict):
                raise ConfigError(f"{p}: [{key}] must be a table of parameters")
            cfg.stages[key] = dict(value)
        else:
            raise ConfigError(f"{p}: unknown section [{key}] (known: dataset, store, {', '.join(STAGE_PARAMS)})")
    return cfg


def resolve_params(dataset: str, file_cfg: FileConfig, overrides: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Every stage's parameters for one run of dataset preset ``dataset`` (declared by its adapter)."""
    from ..data.registry import preset

    preset_params = preset(dataset).params
    for stage in overrides:
        if stage not in STAGE_PARAMS:
            raise ConfigError(f"--set: unknown stage {stage!r} (stages: {', '.join(STAGE_PARAMS)})")
    resolved = {}
    for stage, cls in STAGE_PARAMS.items():
        p = cls()
        p = apply_overrides(p, preset_params.get(stage, {}), stage, f"preset {dataset}")
        p = apply_overrides(p, file_cfg.stages.get(stage, {}), stage, str(file_cfg.path))
        p = apply_overrides(p, overrides.get(stage, {}), stage, "--set")
        resolved[stage] = p
    return resolved
