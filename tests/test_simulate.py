"""The simulator: geometry it can be checked against, realism targets, determinism, and the pipeline on it."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from sft3d.cli import main
from sft3d.data.semantickitti import SemanticKitti
from sft3d.sim.ground import GroundRaster
from sft3d.sim.render import GROUND_ID, OUTLIER_ID, Renderer
from sft3d.sim.scene import BOX, CAR, CYLINDER, ELLIPSOID, Agent, Motion, Scene, Shape, car_shapes
from sft3d.sim.sensor import SensorModel
from sft3d.sim.street import street_scene
from sft3d.sim.writer import render_sequence, simulate

GROUND_CLASSES = [40, 44, 48, 49, 60, 72]


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    simulate(root, n_sequences=1, n_scans=6, seed=0)
    return root


def test_same_seed_same_bytes_other_seed_other_bytes(sim_root, tmp_path):
    again = tmp_path / "again"
    simulate(again, n_sequences=1, n_scans=6, seed=0)
    files = sorted(p.relative_to(sim_root) for p in sim_root.rglob("*") if p.is_file())
    assert len(files) == 6 * 2 + 3
    for rel in files:
        assert (sim_root / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = tmp_path / "other"
    simulate(other, n_sequences=1, n_scans=1, seed=1)
    assert (other / "sequences/00/velodyne/000000.bin").read_bytes() != (
        sim_root / "sequences/00/velodyne/000000.bin"
    ).read_bytes()


def test_adapter_reads_it_and_ground_runs_with_patchwork_f1_above_0_9(sim_root, tmp_path):
    seq = SemanticKitti(sim_root).sequence("00")
    assert seq.scan_ids == [f"{i:06d}" for i in range(6)] and seq.has_labels
    # poses: the ego drives forward, starting at the identity
    np.testing.assert_allclose(seq.pose("000000"), np.eye(4), atol=1e-9)
    assert seq.pose("000005")[:3, 3] @ seq.pose("000005")[:3, 3] > 1.0
    r = CliRunner().invoke(main, ["run", "ground", "--root", str(sim_root), "--store", str(tmp_path / "s"), "-q"])
    assert r.exit_code == 0, r.output
    import json

    (manifest,) = (tmp_path / "s").rglob("manifest.json")
    q = json.loads(manifest.read_text())["summary"]["ground_vs_labels"]
    assert q["f1"] >= 0.9


def test_realism_targets_over_seeds():
    """KITTI-like scans: 100–130k points, ground 40–60 %, 10–40 visible things, several moving."""
    shares, stats = [], []
    for seed in range(3):
        scene = street_scene(np.random.default_rng([seed, 0, 0]), 8)

        def check(i, scan):
            sem = scan.labels & 0xFFFF
            inst = scan.labels >> 16
            ids, counts = np.unique(inst[inst > 0], return_counts=True)
            visible = ids[counts >= 10]
            moving = np.unique(inst[np.isin(sem, [252, 253, 254]) & np.isin(inst, visible)])
            shares.append(np.isin(sem, GROUND_CLASSES).mean())
            stats.append((len(scan.points), len(visible), len(moving)))

        render_sequence(scene, SensorModel(), seed, 0, check)
    n_points, n_visible, n_moving = np.array(stats).T
    assert n_points.min() >= 100_000 and n_points.max() <= 130_000
    assert 0.40 <= np.mean(shares) <= 0.60 and min(shares) > 0.25 and max(shares) < 0.75
    assert n_visible.min() >= 10 and n_visible.max() <= 40
    assert n_moving.min() >= 3


def _render_one(scene, origin=(0.0, 0.0, 1.73), yaw=0.0, t=0.0, seed=0, sensor=None):
    sensor = sensor or SensorModel(spurious_per_scan=0, dropout=0.0)
    return Renderer(sensor).render(scene, t, np.array(origin), yaw, np.random.default_rng(seed)), sensor


def test_points_lie_on_the_surfaces_that_produced_them():
    scene = street_scene(np.random.default_rng([4, 0, 0]), 2)
    sensor = SensorModel()
    renderer = Renderer(sensor)
    origin = np.array(
        [*scene.ego.xy[0], scene.ground.height_at(scene.ego.xy[:1, 0], scene.ego.xy[:1, 1])[0] + sensor.height]
    )
    yaw = float(scene.ego.yaw[0])
    scan = renderer.render(scene, 0.0, origin, yaw, np.random.default_rng(0))
    dirs = renderer.rays.reshape(-1, 3)[scan.ray]
    clean = scan.clean_range[:, None] * dirs
    noisy = scan.points[:, :3].astype(np.float64)
    # every return is its noiseless point moved along its own ray only
    along = np.linalg.norm(noisy, axis=1) - scan.clean_range
    off_ray = np.linalg.norm(np.cross(noisy, dirs), axis=1)
    assert (off_ray < 1e-6 * np.linalg.norm(noisy, axis=1) + 2e-5).all()  # float32 rounding only
    veg = (scan.labels & 0xFFFF) == 70
    assert np.abs(along[~veg]).max() < 6 * sensor.range_noise + 1e-3
    # ground: on the raster surface (in the world frame)
    c, s = np.cos(yaw), np.sin(yaw)
    g = scan.source == GROUND_ID
    wx = origin[0] + c * clean[g, 0] - s * clean[g, 1]
    wy = origin[1] + s * clean[g, 0] + c * clean[g, 1]
    wz = origin[2] + clean[g, 2]
    assert np.nanmax(np.abs(wz - scene.ground.height_at(wx, wy))) < 0.01
    # shapes: on the primitive's surface (implicit equation), in the sensor frame
    checked = set()
    for k in np.unique(scan.source[scan.source >= 0]):
        sh = scan.shapes[k]
        p = clean[scan.source == k] - sh.center
        if sh.kind == BOX:
            cy, sy = np.cos(sh.yaw), np.sin(sh.yaw)
            q = np.stack([cy * p[:, 0] + sy * p[:, 1], -sy * p[:, 0] + cy * p[:, 1], p[:, 2]], 1) / (sh.size / 2)
            resid = np.abs(np.abs(q).max(axis=1) - 1)
        elif sh.kind == CYLINDER:
            resid = np.abs(np.hypot(p[:, 0], p[:, 1]) - sh.size[0])
        else:
            resid = np.abs(np.linalg.norm(p / sh.size, axis=1) - 1)
        assert resid.max() < 1e-6, (sh.kind, resid.max())
        checked.add(sh.kind)
    assert checked == {BOX, CYLINDER, ELLIPSOID}
    assert (scan.source == OUTLIER_ID).sum() <= sensor.spurious_per_scan


def test_points_lie_on_the_configured_elevation_rings(sim_root):
    pts = SemanticKitti(sim_root).sequence("00").points("000003").astype(np.float64)
    elev = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    beams = np.asarray(SensorModel().elevations_deg)
    nearest = np.abs(elev[:, None] - beams[None, :]).min(axis=1)
    assert nearest.max() < 0.01
    assert len(np.unique(np.abs(elev[:, None] - beams[None, :]).argmin(axis=1))) == 64


def _car_agent(instance, x, y, speed, heading=0.0):
    rng = np.random.default_rng(instance)
    return Agent(instance, CAR, car_shapes(rng), Motion(None, speed=speed, start=(x, y), heading=heading))


def test_instance_ids_are_stable_and_a_moving_car_advances_by_velocity_times_dt():
    ground = GroundRaster.flat(z=0.0)
    car = _car_agent(7, x=6.0, y=12.0, speed=10.0)
    scene = Scene(ground, [], [car])
    centroids = []
    for t in (0.0, 0.1, 0.2):
        scan, _ = _render_one(scene, t=t)
        mine = (scan.labels >> 16) == 7
        assert mine.sum() > 200
        assert set(np.unique(scan.labels[mine] & 0xFFFF)) == {252}  # moving-car, same id every scan
        centroids.append(scan.points[mine, :3].mean(axis=0))
    steps = np.diff(np.array(centroids), axis=0)
    np.testing.assert_allclose(steps[:, 0], 10.0 * 0.1, atol=0.1)
    assert np.abs(steps[:, 1:]).max() < 0.1
    x0, y0, _ = car.motion.pose(0.0)
    x1, y1, _ = car.motion.pose(0.1)
    assert (x1 - x0, y1 - y0) == pytest.approx((1.0, 0.0))


def test_a_fully_occluded_object_has_no_points():
    ground = GroundRaster.flat(z=0.0)
    car = _car_agent(3, x=25.0, y=0.0, speed=0.0)
    wall = Shape(BOX, np.array([10.0, 0.0, 3.0]), np.array([0.3, 12.0, 6.0]), 0.0, 50, 0, 0.3)
    seen, _ = _render_one(Scene(ground, [], [car]))
    assert ((seen.labels >> 16) == 3).sum() > 100
    hidden, _ = _render_one(Scene(ground, [wall], [car]))
    assert ((hidden.labels >> 16) == 3).sum() == 0
    assert ((hidden.labels & 0xFFFF) == 50).sum() > 100


def test_simulate_command(tmp_path):
    r = CliRunner().invoke(main, ["simulate", "--out", str(tmp_path / "d"), "--n-sequences", "2", "--scans", "2", "-q"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "d" / "sequences").iterdir()) == ["00", "01"]
    r = CliRunner().invoke(main, ["simulate", "--out", str(tmp_path / "e"), "--scans", "0"])
    assert r.exit_code == 2 and "at least 1" in r.output


def test_follows_a_given_kitti_trajectory(real_kitti, tmp_path):
    seq_dir = real_kitti / "sequences" / "00"
    r = CliRunner().invoke(
        main,
        [
            "simulate",
            "--out",
            str(tmp_path / "d"),
            "--scans",
            "3",
            "--trajectory",
            str(seq_dir / "poses.txt"),
            "--calib",
            str(seq_dir / "calib.txt"),
            "-q",
        ],
    )
    assert r.exit_code == 0, r.output
    sim = SemanticKitti(tmp_path / "d").sequence("00")
    real = SemanticKitti(real_kitti).sequence("00")
    for scan in ("000001", "000002"):
        # same horizontal motion as the real drive (the simulated sensor stays upright on its own ground)
        np.testing.assert_allclose(sim.pose(scan)[:2, 3], real.pose(scan)[:2, 3], atol=0.02)


def test_a_trajectory_that_stops_jitters_and_reverses_keeps_every_car_out_of_the_ego():
    """KITTI 00's own poses stop, jitter and back up: the street is still built (414ea7b: 'high - low
    < 0' from a negative slowest speed, and a centre line through every jittering point folded back
    on itself, giving cars in the ego's lane 250 m/s), no car in the ego's lane comes within a car's
    gap of the ego at any scan, and every car drives at a street's speeds."""
    from sft3d.sim.street import CAR_GAP, EGO_LATERAL

    rng = np.random.default_rng(4)
    forward = np.arange(300) * 0.5  # 5 m/s
    stopped = forward[-1] + rng.normal(0, 0.01, 60)  # standing still, GPS jitter
    backing = stopped[-1] - np.arange(1, 61) * 0.2  # reversing at 2 m/s
    x = np.concatenate([forward, stopped, backing])
    track = np.stack([x, np.zeros_like(x)], axis=1)
    checked = 0
    for seed in range(3):
        scene = street_scene(np.random.default_rng(seed), len(x), 0.1, track, np.zeros(len(x)))
        s_ego = scene.path.project(scene.ego.xy)[0]
        # the ego follows the path at the lane centre: its lane is lateral EGO_LATERAL - EGO_LATERAL = 0
        in_lane = [a for a in scene.agents if a.semantic == CAR and a.motion.path is not None and a.motion.lateral == 0]
        for a in in_lane:
            s_car = np.array([a.motion.s0 + a.motion._travel(t) for t in scene.ego.times])
            assert np.min(np.abs(s_car - s_ego)) >= CAR_GAP - 1e-6, (seed, a.instance)
        checked += len(in_lane)
        assert all(abs(a.motion.speed) < 20 for a in scene.agents), seed
        oncoming = [a for a in scene.agents if a.semantic == CAR and a.motion.speed < 0]
        assert oncoming and all(a.motion.lateral == 2 * EGO_LATERAL for a in oncoming)
    assert checked >= 3, "too few cars in the ego's lane: the test would prove little"


def _scan_bytes(scene, indices):
    renderer, sensor = Renderer(SensorModel()), SensorModel()
    from sft3d.sim.writer import sensor_poses

    poses = sensor_poses(scene, sensor)
    out = []
    for i in indices:
        scan = renderer.render(
            scene, float(scene.ego.times[i]), poses[i, :3, 3], float(scene.ego.yaw[i]), np.random.default_rng([4, i])
        )
        out.append(scan.points.tobytes() + scan.labels.tobytes())
    return out


def test_the_street_ground_is_the_same_whatever_its_tiles_and_cache(monkeypatch):
    """The ground is built tile by tile as the sensor reaches it: other tile sizes and a cache so small
    that tiles are evicted and built again give the same scans, bit for bit."""
    from sft3d.sim import ground

    def scene():
        return street_scene(np.random.default_rng([5, 0, 0]), 30, 0.1)

    expected = _scan_bytes(scene(), [0, 29])
    monkeypatch.setattr(ground, "TILE", 37)
    monkeypatch.setattr(ground, "CACHED_TILES", 4)
    small = scene()
    assert _scan_bytes(small, [0, 29]) == expected
    assert len(small.ground._tiles) <= 4 and small.ground.tiles_built > 4 * 10  # built, evicted, built again
    block = small.ground.near(float(small.ego.xy[0, 0]), float(small.ego.xy[0, 1]), 30.0)
    x = small.ego.xy[0, 0] + np.linspace(-29, 29, 500)
    y = small.ego.xy[0, 1] + np.linspace(29, -29, 500)
    np.testing.assert_array_equal(block.height_at(x, y), small.ground.height_at(x, y))
    np.testing.assert_array_equal(block.class_at(x, y), small.ground.class_at(x, y))
    with pytest.raises(ValueError, match="does not hold"):
        block.height_at(x + 100, y)


def test_a_long_street_keeps_only_the_tiles_near_the_sensor():
    """SemanticKITTI 00's length on a generated street: a grid of ≈ 10⁸ cells of which a bounded cache
    is ever in memory."""
    from sft3d.sim import ground

    scene = street_scene(np.random.default_rng([6, 0, 0]), 4541, 0.1)
    nx, ny = scene.ground.shape
    assert nx * ny > 5e7
    _scan_bytes(scene, [4540])
    assert len(scene.ground._tiles) <= ground.CACHED_TILES
    assert len(scene.ground._tiles) * ground.TILE**2 < 0.3 * nx * ny


def test_agents_near_finds_every_agent_the_sensor_can_see():
    """The array pre-selection of agents never drops one that posing all of them would keep."""
    scene = street_scene(np.random.default_rng([7, 0, 0]), 1000, 0.1)
    assert len(scene.agents) > 150
    for i in (0, 500, 999):
        t, xy = float(scene.ego.times[i]), scene.ego.xy[i]
        everyone = [
            k for k, a in enumerate(scene.agents) if np.linalg.norm(a.posed(t, scene.ground)[0].center[:2] - xy) < 85
        ]
        near = scene.agents_near(t, xy, 85.0)
        assert set(everyone) <= set(near) and len(near) < len(scene.agents) / 2
        for k in near:  # the array positions are the ones Motion.pose gives
            x, y, _ = scene.agents[k].motion.pose(t)
            np.testing.assert_allclose(scene._motion.xy(t)[k], [x, y], atol=1e-9)
