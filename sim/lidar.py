"""Velodyne HDL-32E model: motion-distorted sweeps ray cast against the forest (open3d / Embree).

Each firing (all 32 lasers at one azimuth) has its own time; its ray origin
and directions come from the sensor pose at that time, so a sweep taken while
the vehicle moves is distorted exactly like a real one. The returned points
are in the lidar frame *at each point's own time* (what the driver publishes):
``point = direction_in_lidar_frame * measured_range``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.config import LidarModel
from sim.forest import CLASS_NAMES, STEM, Forest
from slam.types import Scan

N_LASERS = 32
ELEVATION_MIN_DEG, ELEVATION_MAX_DEG = -30.67, 10.67
FIRING_SHARES_TIME = True
"""All 32 lasers of a firing carry the firing's time: the real 1.152 us stagger between lasers moves a
point by under 40 um at 1 m/s, and one time per firing keeps every ray exactly at its pose."""


@dataclass
class ScanHits:
    """World-frame detail of one simulated sweep, aligned with the ``Scan``'s points."""

    world_points: np.ndarray | None
    """Measured points placed with the exact per-point sensor pose (N,3) float64, world frame (None if not asked for)."""
    classes: np.ndarray
    """What each return hit (N,) uint8: index into ``sim.forest.CLASS_NAMES``."""
    tree_index: np.ndarray
    """Index into ``Forest.trees`` for stem hits, -1 otherwise (N,) int32."""


class Hdl32:
    """The HDL-32E beam pattern and noise model, mounted at ``T_base_lidar`` on the vehicle."""

    def __init__(self, model: LidarModel, T_base_lidar: np.ndarray, frame_id: str = "velodyne"):
        self.model = model
        self.frame_id = frame_id
        self.T_base_lidar = np.asarray(T_base_lidar, float)
        self.period = 1.0 / model.rate_hz
        self.n_firings = int(round(360.0 / model.azimuth_step_deg))
        elevation = np.radians(np.linspace(ELEVATION_MIN_DEG, ELEVATION_MAX_DEG, N_LASERS))
        # spins clockwise seen from above, starting behind the vehicle: the seam is at the back
        azimuth = np.pi - 2 * np.pi * np.arange(self.n_firings) / self.n_firings
        ce, se = np.cos(elevation), np.sin(elevation)
        self.directions = np.stack(
            [np.cos(azimuth)[:, None] * ce[None, :], np.sin(azimuth)[:, None] * ce[None, :], np.broadcast_to(se, (self.n_firings, N_LASERS))],
            axis=-1,
        )  # (F, 32, 3) unit vectors in the lidar frame
        self.firing_times = np.arange(self.n_firings) * (self.period / self.n_firings)
        self.point_times = np.repeat(self.firing_times[:, None], N_LASERS, axis=1).astype(np.float32)
        self.rings = np.broadcast_to(np.arange(N_LASERS, dtype=np.uint16), (self.n_firings, N_LASERS))
        self._directions32 = self.directions.astype(np.float32)
        self._flat_directions32 = self._directions32.reshape(-1, 3)
        self._flat_times = self.point_times.reshape(-1)
        self._flat_rings = np.ascontiguousarray(self.rings.reshape(-1))

    @property
    def n_rays(self) -> int:
        return self.n_firings * N_LASERS

    def firing_poses(self, trajectory, t_start: float, knot_every: int = 50) -> np.ndarray:
        """T_world_lidar (F,4,4) of every firing of the sweep starting at ``t_start``.

        The trajectory is evaluated every ``knot_every`` firings (2.2 ms) and
        interpolated linearly in between: at 1 m/s and 0.5 m/s^2 of lateral
        acceleration the error is a*dt^2/8 = 0.3 um, far below the 2 cm range
        noise, and it is 50x cheaper than evaluating every firing.
        """
        knots = np.arange(0, self.n_firings + knot_every, knot_every)
        knot_poses = trajectory.sensor_poses(t_start + knots * (self.period / self.n_firings), self.T_base_lidar)
        i = np.arange(self.n_firings)
        seg = i // knot_every
        w = ((i - seg * knot_every) / knot_every)[:, None, None]
        return knot_poses[seg] * (1 - w) + knot_poses[seg + 1] * w

    def sweep(self, forest: Forest, trajectory, t_start: float, rng: np.random.Generator, stamp: float,
              with_world: bool = True) -> tuple[Scan, ScanHits]:
        """Simulate the sweep starting at run time ``t_start`` (s); ``stamp`` is its ROS time (s).

        ``with_world`` also places every return in the world frame with its exact pose (``ScanHits.world_points``).
        """
        import open3d as o3d

        poses = self.firing_poses(trajectory, t_start)  # (F,4,4) T_world_lidar
        rays = np.empty((self.n_firings, N_LASERS, 6), np.float32)
        rays[..., :3] = poses[:, None, :3, 3]
        np.matmul(self._directions32, np.swapaxes(poses[:, :3, :3], 1, 2).astype(np.float32), out=rays[..., 3:])
        rays = rays.reshape(-1, 6)
        hit = forest.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = hit["t_hit"].numpy()
        geometry = hit["geometry_ids"].numpy()
        primitive = hit["primitive_ids"].numpy()
        normals = hit["primitive_normals"].numpy()

        m = self.model
        valid = np.flatnonzero(np.isfinite(t_hit) & (t_hit >= m.min_range_m) & (t_hit <= m.max_range_m))
        # 1-D selections and np.take: row fancy-indexing of (N,3) arrays is several times slower
        cos_incidence = np.abs(np.einsum("ij,ij->i", normals, rays[:, 3:]))[valid]
        lost = rng.random(len(valid), np.float32) < m.dropout_probability * (1.0 + (cos_incidence < 0.2))
        idx = valid[~lost]
        cos_incidence = cos_incidence[~lost]
        measured = t_hit[idx] + rng.standard_normal(len(idx), np.float32) * np.float32(m.range_sigma_m)
        classes = geometry[idx].astype(np.uint8)
        is_stem = classes == STEM
        tree_index = np.full(len(idx), -1, np.int32)
        tree_index[is_stem] = forest.tree_of_stem_triangle(primitive[idx][is_stem])
        reflect = np.array([forest.reflectivity.get(k, 0.3) for k in range(len(CLASS_NAMES))], np.float32)[classes]
        reflect[is_stem] = forest.stem_reflectivity[tree_index[is_stem]]
        # intensity noise: uniform +-5 (sd 2.9) of 255, five times cheaper to draw than a Gaussian
        intensity = 255.0 * reflect * (0.3 + 0.7 * cos_incidence) + (rng.random(len(idx), np.float32) - 0.5) * np.float32(10.0)
        np.clip(intensity, 0.0, 255.0, out=intensity)

        points = np.take(self._flat_directions32, idx, axis=0)
        points *= measured[:, None]
        world = None
        if with_world:
            firing = idx // N_LASERS
            pose = np.take(poses, firing, axis=0)
            dirs = np.einsum("nij,nj->ni", pose[:, :3, :3], np.take(self.directions.reshape(-1, 3), idx, axis=0))
            world = pose[:, :3, 3] + dirs * measured[:, None].astype(np.float64)
        scan = Scan(
            stamp=float(stamp),
            points=points,
            times=self._flat_times[idx],
            intensity=intensity,
            ring=self._flat_rings[idx],
            frame_id=self.frame_id,
        )
        return scan, ScanHits(world, classes, tree_index)
