"""HDL-32E ray casting: returns lie on the surfaces they hit, motion distortion, the truth map."""

from __future__ import annotations

import numpy as np
import pytest

from sim.config import LidarModel
from sim.forest import PRESETS, STEM, Forest, make_scene, tube_mesh
from sim.lidar import N_LASERS, Hdl32
from treeslam.geometry import se3_from_xyz_rpy

CYLINDER_XY, CYLINDER_R = np.array([4.0, 1.0]), 0.25


class StraightDrive:
    """Sensor moving at 1 m/s along +x while yawing at 0.5 rad/s (the distortion a real sweep sees)."""

    def sensor_poses(self, t, T_base_sensor=None):
        t = np.atleast_1d(t)
        T = np.stack([se3_from_xyz_rpy((1.0 * ti, 0.0, 1.0), (0.0, 0.0, 0.5 * ti)) for ti in t])
        return T if T_base_sensor is None else T @ T_base_sensor


@pytest.fixture(scope="module")
def cylinder_world():
    segments, rings = 1024, 3
    centers = np.zeros((1, rings, 3))
    centers[0, :, :2] = CYLINDER_XY
    centers[0, :, 2] = np.linspace(-5.0, 10.0, rings)
    v, f = tube_mesh(centers, np.full((1, rings, segments), CYLINDER_R), np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    meshes = {STEM: (v.astype(np.float32), f.astype(np.uint32))}
    return Forest(PRESETS["mature"], 0, None, [], meshes, len(f), make_scene(meshes), {}, np.array([0.5], np.float32))


def _ray_cylinder_range(origins, directions):
    """Analytic first intersection of rays with the vertical cylinder (metres along the unit ray)."""
    o = origins[:, :2] - CYLINDER_XY
    d = directions[:, :2]
    a = np.sum(d * d, axis=1)
    b = 2 * np.sum(o * d, axis=1)
    c = np.sum(o * o, axis=1) - CYLINDER_R**2
    return (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)


def _analytic_residuals(scan, lidar, trajectory, t_start):
    poses = trajectory.sensor_poses(t_start + scan.times.astype(np.float64), lidar.T_base_lidar)
    rng_meas = np.linalg.norm(scan.points.astype(np.float64), axis=1)
    local = scan.points / rng_meas[:, None]
    dirs = np.einsum("nij,nj->ni", poses[:, :3, :3], local)
    return rng_meas - _ray_cylinder_range(poses[:, :3, 3], dirs)


def test_noise_free_returns_lie_on_the_cylinder_with_motion(cylinder_world):
    lidar = Hdl32(LidarModel(range_sigma_m=0.0, dropout_probability=0.0), np.eye(4))
    traj = StraightDrive()
    scan, hits = lidar.sweep(cylinder_world, traj, 0.0, np.random.default_rng(0), 100.0)
    assert len(scan) > 500 and np.all(hits.classes == STEM) and np.all(hits.tree_index == 0)
    res = _analytic_residuals(scan, lidar, traj, 0.0)
    assert np.max(np.abs(res)) < 2e-4  # 1024-gon and float32 only
    # the same points placed with one pose (the sweep start) miss the surface: that is motion distortion
    one_pose = traj.sensor_poses(np.zeros(len(scan)), lidar.T_base_lidar)
    world = np.einsum("nij,nj->ni", one_pose[:, :3, :3], scan.points) + one_pose[:, :3, 3]
    off_surface = np.abs(np.hypot(world[:, 0] - CYLINDER_XY[0], world[:, 1] - CYLINDER_XY[1]) - CYLINDER_R)
    assert np.percentile(off_surface, 90) > 0.02
    # world points of the hits are on the surface
    radial = np.hypot(hits.world_points[:, 0] - CYLINDER_XY[0], hits.world_points[:, 1] - CYLINDER_XY[1])
    assert np.max(np.abs(radial - CYLINDER_R)) < 2e-4


def test_noisy_ranges_match_the_analytic_intersection_within_the_noise(cylinder_world):
    sigma = 0.02
    lidar = Hdl32(LidarModel(range_sigma_m=sigma, dropout_probability=0.0), np.eye(4))
    scan, _ = lidar.sweep(cylinder_world, StraightDrive(), 0.0, np.random.default_rng(1), 100.0)
    res = _analytic_residuals(scan, lidar, StraightDrive(), 0.0)
    assert abs(np.mean(res)) < 4 * sigma / np.sqrt(len(res))
    assert np.std(res) == pytest.approx(sigma, rel=0.1)


def test_beam_pattern_times_and_dropouts(cylinder_world):
    lidar = Hdl32(LidarModel(), np.eye(4))
    assert lidar.n_rays == 2250 * 32
    assert lidar.directions[0, 0, 2] == pytest.approx(np.sin(np.radians(-30.67)))
    assert lidar.directions[0, -1, 2] == pytest.approx(np.sin(np.radians(10.67)))
    no_drop = Hdl32(LidarModel(dropout_probability=0.0), np.eye(4)).sweep(cylinder_world, StraightDrive(), 0.0, np.random.default_rng(2), 5.0)[0]
    drop = Hdl32(LidarModel(dropout_probability=0.3), np.eye(4)).sweep(cylinder_world, StraightDrive(), 0.0, np.random.default_rng(2), 5.0)[0]
    assert 0.55 < len(drop) / len(no_drop) < 0.8
    assert no_drop.stamp == 5.0 and no_drop.times.dtype == np.float32 and no_drop.ring.dtype == np.uint16
    assert 0.0 <= no_drop.times.min() and no_drop.times.max() < 0.1
    assert no_drop.ring.max() < N_LASERS and no_drop.intensity.dtype == np.float32
    # the cylinder is ahead at the start and behind the sensor's own yaw later: times follow the spin
    az = np.arctan2(no_drop.points[:, 1], no_drop.points[:, 0])
    assert np.all(np.diff(no_drop.times) >= 0)
    assert np.all(np.abs(az) < np.pi / 2 + 0.6)


def test_truth_map_is_perfectly_localised_stems_at_their_truth_radius():
    from sim import truth_map

    tm = truth_map("mature", duration=3.0, scan_stride=10, seed=2)
    assert tm.points.dtype == np.float32 and tm.points.shape[1] == 3
    assert len(tm.stamps) == 3 and tm.poses.shape == (3, 4, 4)
    assert len(tm.points) == len(tm.classes) == len(tm.tree_index) > 100_000
    arr = tm.trees_array()
    assert arr.dtype.names[:7] == ("tree_id", "species", "x", "y", "z_ground", "dbh_m", "lean_deg")
    stem = tm.tree_index >= 0
    k = tm.tree_index[stem]
    rel_z = tm.points[stem, 2] - arr["z_ground"][k]
    band = np.abs(rel_z - 1.3) < 0.05
    radial = np.hypot(tm.points[stem, 0][band] - arr["x_bh"][k[band]], tm.points[stem, 1][band] - arr["y_bh"][k[band]])
    residual = radial - arr["dbh_m"][k[band]] / 2
    assert band.sum() > 300
    slices = tm.breast_height_slices(0.05)
    assert sum(len(v) for v in slices.values()) == band.sum()
    some = max(slices, key=lambda t: len(slices[t]))
    assert np.all(np.abs(slices[some][:, 2] - arr["z_ground"][some] - 1.3) <= 0.05)
    # range noise 2 cm is mostly along the ray; bark relief and ovality add a few mm
    assert abs(np.median(residual)) < 0.006
    assert np.percentile(np.abs(residual), 90) < 0.06


@pytest.mark.slow
def test_full_mature_loop_truth_map_gives_back_the_tape_dbh():
    """A whole lap, every 4th scan: a circle fitted to each well-seen stem at 1.3 m matches its tape DBH."""
    from circle_fit import hyperLSQ

    from sim import truth_map

    tm = truth_map("mature", scan_stride=4, seed=1)
    assert np.linalg.norm(tm.poses[-1, :3, 3] - tm.poses[0, :3, 3]) < 0.2  # the loop closes
    arr = tm.trees_array()
    slices = tm.breast_height_slices(0.1, min_points=200)
    errors = [2 * hyperLSQ(pts[:, :2].astype(float))[2] - arr["dbh_m"][tree] for tree, pts in slices.items() if arr["dbh_m"][tree] >= 0.1]
    errors = np.asarray(errors)
    assert len(errors) > 40
    assert abs(np.median(errors)) < 0.01 and np.sqrt(np.mean(errors**2)) < 0.02


def test_lidar_extrinsic_is_applied_to_the_rays():
    """A lidar mounted turned by 180 degrees sees the same world; its points come out turned in its own frame."""
    from scipy.spatial import cKDTree

    from sim.run import Simulation, make_config

    quiet = {"range_sigma_m": 0.0, "dropout_probability": 0.0}
    straight = Simulation(make_config(site="mature", duration_s=10.0, seed=4, lidar=quiet))  # 2 s ramp: ~0.1 mm in scan 0
    turned_cfg = straight.config.model_copy(deep=True)
    turned_cfg.sensors.lidar.rpy_deg = (0.0, 0.0, 180.0)
    turned = Simulation(turned_cfg, forest=straight.forest)
    clouds, local = [], []
    for sim in (straight, turned):
        scan, _ = sim.scan(0)  # the vehicle is nearly still at the start: the same world from both mounts
        T = sim.base_poses([scan.stamp])[0] @ sim.config.sensors.lidar.matrix()
        clouds.append(scan.points.astype(float) @ T[:3, :3].T + T[:3, 3])
        local.append(scan.points.astype(float))
    dist, _ = cKDTree(clouds[0]).query(clouds[1])
    assert np.percentile(dist, 99) < 0.005
    assert abs(len(clouds[0]) - len(clouds[1])) < 0.01 * len(clouds[0])
    # in the lidar frame the clouds really are turned: what one sees ahead (+x), the other sees behind
    assert np.mean(local[0][:, 0]) == pytest.approx(-np.mean(local[1][:, 0]), abs=0.05)
    assert abs(np.mean(local[0][:, 0])) > 0.1  # the scene is not symmetric fore and aft
