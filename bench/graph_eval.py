"""Ablations of the factor-graph back end on simulated loop runs: APE, DBH, stem doubling.

For each site the simulator's sensor stream goes once through the front end
(``slam.pipeline.Pipeline``); the frames it hands its back end, with IMU and
odometry, are recorded and replayed through ``GraphBackend`` in each variant:

    icp (paper)      the front end's poses as they are
    +wheel           ICP between factors + wheel odometry
    +imu             + IMU preintegration
    +landmarks       + trunk landmarks
    +loop closure    + loop closure from trees (the default back end)
    truth poses      the map built from the true poses (the DBH reference)

Each variant's map is rebuilt from its poses (the pipeline's own clouds) and
DBH is run on it (``slam.trees.trees_on_map``), each point weighted by its voxel's hit count as the pipeline's
``finish`` does (``unweighted_*``: the same map with every point counted once; ``--unweighted`` scores only that). Figures: APE RMSE (evo, SE(3)
alignment), DBH RMSE / bias / fail rate (``dbh.evaluate``), and stem doubling
(``doubling_*``): for every true tree with a box on the whole map, the distance
between its breast-height axes fitted (``dbh.estimate.estimate_trees``, the map
DBH's settings, boxes and ground) on the first-pass cloud and on the last-pass
cloud (the first and last 15 % of the scans, each scan's whole detection cloud
thinned to the map voxel). Each pass sees a stem from its own side, so that measure
holds each fit's one-sided bias too (its floor with the true poses is 1.1-1.8 cm): on a one-sided arc a free
radius trades off against the centre's range. ``doubling_given_radius_*`` is the issue's measure with each pass's
axes fitted on that pass alone with the stem's radius given, the map DBH's (``given_radius_doubling``: every scan's
points, not thinned, a 1 m slice, Tukey-weighted; floor with the true poses 0.26-0.50 cm). ``doubling_joint_*`` is the
issue's measure made precise: the same trees' two axes refitted on both passes' points together, every scan's points
(not thinned), a 1 m slice, each pass its own axis and ONE radius per stem (``fit_joint_axes``), so that an arc's
centre no longer trades off against a radius of its own. ``doubling_poses_*`` isolates what the poses
did: per tree, the first-minus-last axis vector fitted on the passes placed with
the variant's poses minus the same vector fitted on the same points placed with
the true poses (same boxes and ground; 0 for the truth poses by construction);
``doubling_shift_*`` is its fit-free form: the mean displacement between the two
placements of the same slice points, first pass minus last.
``doubling_detector_*`` is the earlier measure: the detector's rough centres
(``dbh.segment.detect_trunks``) on the first-pass and last-pass maps of the voxels
new to the map.

The recording keeps each frame's ``detection_cloud_base`` (the scan's 2 cm
voxels within 16 m), as the pipeline hands it to the back end. Recordings made
before 15 Dec 01:27 UTC hold only the voxels new to the map there (and the caches of 14 Dec an older map).

    nice -n 10 .venv/bin/python bench/graph_eval.py --sites mature --speed 1.0
    nice -n 10 .venv/bin/python bench/graph_eval.py --sites maple --trajectory exhaustive --duration 262  # not the loop
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import time
import typing
from dataclasses import dataclass, replace

import numpy as np


DETECTION_RANGE_M = 16.0
"""The recorded per-scan detection clouds are cut at this horizontal range, metres (the landmarks use 15 m)."""
PASS_FRACTION = 0.15
"""Share of the scans at each end of the run that make its first and its last pass (stem doubling)."""


@dataclass
class Recording:
    events: list  # ("imu"|"odom"|"frame", msg)
    stamps: np.ndarray
    front: np.ndarray


class RecordingBackend:
    """Stands in for the pipeline's back end: records what it is given, answers with the front end's poses."""

    def __init__(self, pipeline):
        self.pipeline = pipeline
        self.events: list = []

    def add_imu(self, sample):
        self.events.append(("imu", sample))

    def add_odom(self, sample):
        self.events.append(("odom", sample))

    def add_frame(self, frame):
        from slam.frame import FrameResult

        # the pipeline's own detection cloud (every 2 cm voxel of the scan, not only the voxels new to the map)
        dense = frame.detection_cloud_base
        if dense is not None:
            dense = dense[np.linalg.norm(dense[:, :2], axis=1) <= DETECTION_RANGE_M]
        record = replace(frame, detection_cloud_base=dense)
        self.events.append(("frame", record))
        return FrameResult(T_world_base=frame.T_world_base, is_keyframe=False)

    def trajectory(self):
        frames = [m for k, m in self.events if k == "frame"]
        return np.array([f.stamp for f in frames]), np.stack([f.T_world_base for f in frames])

    def trees(self):
        return []

    def stats(self):
        return {}


def record(site: str, speed: float, seed: int, duration: float | None, trajectory: str = "loop", slam_overrides: dict | None = None):
    """Run the simulation through the front end (``slam`` keys overridden by ``slam_overrides``), recording what the
    back end is given."""
    from sim.run import Simulation, make_config
    from slam.pipeline import Pipeline
    from treeslam.config import config_from_dict

    config = make_config(site=site, trajectory=trajectory, speed_m_s=speed, seed=seed, duration_s=duration)
    data = config.model_dump(mode="json")
    data["slam"] = merge(data["slam"], slam_overrides or {})
    data["slam"]["mode"] = "graph"  # keeps the per-scan clouds for rebuilding maps
    data["slam"]["graph"]["own_process"] = False  # the recorder below takes the back end's place, in this process
    config = config_from_dict(data)
    sim = Simulation(config)
    pipeline = Pipeline(config)
    recorder = RecordingBackend(pipeline)
    pipeline.backend = recorder
    started = time.perf_counter()
    for kind, t, msg in sim.events():
        pipeline.handle(kind, t, msg)
    front_seconds = time.perf_counter() - started
    return config, sim, pipeline, recorder, front_seconds


def merge(base: dict, overrides: dict) -> dict:
    """``base`` with nested ``overrides`` applied."""
    out = dict(base)
    for key, value in overrides.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) else value
    return out


class CachedDetector:
    """The trunk detector memoised by frame stamp and a fingerprint of its input cloud (the front end's local cloud
    does not change between replays of one recording, unless the frame it is given in does), kept in a pickle."""

    def __init__(self, detector, path: str):
        self.detector, self.path = detector, path
        self.memo = pickle.load(open(path, "rb")) if path and os.path.exists(path) else {}

    def __call__(self, cloud, stamp):
        # the stamp and a fingerprint of the cloud: the same submap in another frame is another detection
        key = (float(stamp), len(cloud), round(float(np.sum(np.asarray(cloud, float)[:, :3] @ np.array([1.0, 2.0, 3.0]))), 3))
        if key not in self.memo:
            self.memo[key] = self.detector(cloud, stamp)
        return self.memo[key]

    def save(self) -> None:
        if self.path:
            with open(self.path, "wb") as fh:
                pickle.dump(self.memo, fh)


def recount_hits(clouds, events, voxel: float, revisit_s: float) -> list:
    """Per cloud of ``clouds`` (the pipeline's ``_clouds``), its points' hit counts as the pipeline's map stage counts
    them (``VoxelSet`` with passes, the front end's poses), for a recording made before the map counted hits: each
    frame's points are its cloud's (first) and the other voxels of its recorded detection cloud. An approximation:
    the detection cloud holds one point per voxel (a voxel's returns count once per scan) and stops at
    ``DETECTION_RANGE_M`` (farther returns are not counted, unless a point is new to the map there)."""
    from slam.localmap import VoxelSet, voxel_keys
    from treeslam.geometry import transform_points

    coverage = VoxelSet(voxel, revisit_s=revisit_s)
    fresh = {float(stamp): cloud for stamp, cloud in clouds}
    slots = {}
    for kind, frame in events:
        if kind != "frame" or frame.detection_cloud_base is None:
            continue
        stamp = float(frame.stamp)
        own = transform_points(frame.T_world_base, fresh.get(stamp, np.zeros((0, 3), np.float32)).astype(np.float64))
        dense = transform_points(frame.T_world_base, frame.detection_cloud_base.astype(np.float64))
        dense = dense[~np.isin(voxel_keys(dense, voxel), voxel_keys(own, voxel))]  # the cloud's voxels once
        first, _, slot = coverage.insert(np.concatenate([own, dense]), stamp, with_slots=True)
        slots[stamp] = slot[: len(own)]  # the cloud's points come first, one per voxel: the first of their voxels
    # a point whose block this recount closed (its passes placed apart from the pipeline's) counts itself
    return [np.maximum(coverage.hits(slots[float(stamp)]), 1) if float(stamp) in slots else np.ones(len(cloud), np.uint16)
            for stamp, cloud in clouds]


def known_fields(model, data: dict) -> dict:
    """``data`` without the keys (at any depth) that the pydantic ``model`` does not declare, with a note of them."""
    from pydantic import BaseModel

    out = {}
    for key, value in data.items():
        field = model.model_fields.get(key)
        if field is None:
            print(f"# recording: dropped the config key {model.__name__}.{key} (not in this code)", flush=True)
            continue
        kind = field.annotation
        if value is None and type(None) not in typing.get_args(kind) and kind is not type(None):
            print(f"# recording: {model.__name__}.{key} = None, which this code does not take: its default", flush=True)
            continue
        out[key] = known_fields(kind, value) if isinstance(kind, type) and issubclass(kind, BaseModel) and isinstance(value, dict) else value
    return out


def with_dbh_overrides(config, overrides: str):
    """``config`` with its ``dbh`` section merged with the JSON ``overrides`` (empty: unchanged)."""
    if not overrides:
        return config
    dbh = type(config.dbh).model_validate(merge(config.dbh.model_dump(mode="json"), json.loads(overrides)))
    return config.model_copy(update={"dbh": dbh})


def load_or_record(site: str, speed: float, seed: int, duration: float | None, cache: str = "", recount: bool = False,
                   trajectory: str = "loop", slam_overrides: dict | None = None):
    """``record`` once, or load its result from the pickle ``cache`` (written when missing; a cache of the other
    ``trajectory``, or whose front end differs from ``slam_overrides``, is refused).

    Returns (config, sim, pipeline, events, front_seconds, cloud_hits); a loaded pipeline only serves ``map_points``;
    ``cloud_hits`` per cloud of ``pipeline._clouds``, its points' hit counts (``recount_hits`` for an older cache, or
    with ``recount``).
    """
    from sim.run import Simulation
    from slam.pipeline import Pipeline

    if cache and os.path.exists(cache):
        with open(cache, "rb") as fh:
            config, events, clouds, front_seconds, *hits = pickle.load(fh)
        # fields added since the pickle; keys of a branch's config that this code does not know are dropped
        config = type(config).model_validate(known_fields(type(config), config.model_dump(mode="json")))
        if config.sim.trajectory != trajectory:
            raise ValueError(f"cache {cache} holds a {config.sim.trajectory} run, not {trajectory}")
        recorded = config.slam.model_dump(mode="json")
        if merge(recorded, slam_overrides or {}) != recorded:
            raise ValueError(f"cache {cache} was recorded with another front end than --slam {json.dumps(slam_overrides)}")
        pipeline = Pipeline(config)
        pipeline._clouds = clouds
        hits = hits[0] if hits and not recount else recount_hits(clouds, events, config.slam.map_voxel, config.slam.map_revisit_s)
        return config, Simulation(config), pipeline, events, front_seconds, hits
    config, sim, pipeline, recorder, front_seconds = record(site, speed, seed, duration, trajectory, slam_overrides)
    hits = [pipeline.map.hits(slots) for slots in pipeline._cloud_slots]
    if cache:
        with open(cache, "wb") as fh:
            pickle.dump((config, recorder.events, pipeline._clouds, front_seconds, hits), fh)
    return config, sim, pipeline, recorder.events, front_seconds, hits


def replay(events, graph_config, extrinsics, detector):
    from slam.graph import GraphBackend

    backend = GraphBackend(graph_config, extrinsics, trunk_detector=detector)
    started = time.perf_counter()
    for kind, msg in events:
        if kind == "imu":
            backend.add_imu(msg)
        elif kind == "odom":
            backend.add_odom(msg)
        else:
            backend.add_frame(msg)
    seconds = time.perf_counter() - started
    backend.smooth()  # the final batch over the whole graph when states left the window, as Pipeline.finish runs it
    return backend, seconds


def axes_of_pass(pipeline, poses_by_stamp, stamps, config):
    """Detector axes (K,2) at breast height on the map of the given scans only (``dbh.segment.detect_trunks``:
    the rough centres, the old doubling measure)."""
    from dbh.segment import detect_trunks

    subset = {s: poses_by_stamp[s] for s in stamps if s in poses_by_stamp}
    points = pipeline.map_points(subset)
    if len(points) < 1000:
        return np.zeros((0, 2))
    found = detect_trunks(np.asarray(points, float), config=config.dbh)
    return np.array([d.center[:2] for d in found]) if found else np.zeros((0, 2))


def pass_stamps(stamps, pass_fraction=PASS_FRACTION):
    """The stamps of the first pass and of the last pass: the first and last ``pass_fraction`` of the scans."""
    k = max(int(pass_fraction * len(stamps)), 1)
    return stamps[:k], stamps[-k:]


def detector_doubling(pipeline, stamps, poses, truth_xy, config, pass_fraction=PASS_FRACTION):
    """Per tree seen on both passes: distance (m) between its first-pass and last-pass detector axes (old measure)."""
    by_stamp = dict(zip(stamps.tolist(), poses))
    first, last = (axes_of_pass(pipeline, by_stamp, chosen.tolist(), config) for chosen in pass_stamps(stamps, pass_fraction))
    if len(first) == 0 or len(last) == 0:
        return np.zeros(0)
    out = []
    for xy in truth_xy:
        d1 = np.linalg.norm(first - xy, axis=1)
        d2 = np.linalg.norm(last - xy, axis=1)
        if d1.min() < 1.0 and d2.min() < 1.0:
            out.append(np.linalg.norm(first[d1.argmin()] - last[d2.argmin()]))
    return np.asarray(out)


def placed_clouds(clouds, poses_by_stamp, T_base_lidar, hits=None):
    """Clouds ``[(stamp, points_base (M,3))]`` moved by their poses: points (N,3) float32 and each point's lidar
    position (N,3) float32 (the scan pose's; within 10 cm of the point's own at 1 m/s), metres; with ``hits`` (per
    cloud, (M,) counts) also the placed points' hits (N,)."""
    from treeslam.geometry import transform_points

    points, views, counts = [], [], []
    for i, (stamp, cloud) in enumerate(clouds):
        T = poses_by_stamp.get(stamp)
        if T is None or cloud is None or not len(cloud):
            continue
        points.append(transform_points(T, np.asarray(cloud, np.float64)).astype(np.float32))
        views.append(np.broadcast_to((T @ T_base_lidar[:, 3])[:3].astype(np.float32), (len(cloud), 3)))
        if hits is not None:
            counts.append(hits[i])
    if not points:
        points, views, counts = [np.zeros((0, 3), np.float32)], [np.zeros((0, 3), np.float32)], [np.zeros(0, np.uint16)]
    out = np.concatenate(points), np.concatenate(views)
    return out if hits is None else (*out, np.concatenate(counts) if counts else np.zeros(0, np.uint16))


def thinned(points, views, voxel):
    """The first point of every ``voxel`` (m) and its viewpoint, as the map keeps them."""
    if not len(points):
        return points, views
    first = first_of_voxels(points, voxel)
    return points[first], views[first]


def first_of_voxels(points, voxel):
    """Indices (sorted) of the first of ``points (N,3)`` in every ``voxel`` (m)."""
    from slam.localmap import voxel_keys

    _, first = np.unique(voxel_keys(points, voxel), return_index=True)
    first.sort()
    return first


def pass_fits(pass_clouds, ground, boxes, config, use_viewpoints=False):
    """Per pass cloud, ``{tree_id: TreeDbh}``: the ``ok`` fits on it; None when a pass has fewer than 1000 points.

    ``pass_clouds`` (points, viewpoints) pairs placed in the map frame; the fits are the map DBH's
    (``dbh.estimate.estimate_trees`` with ``config.dbh``, the map's ``ground`` and ``boxes``).
    """
    from dbh.estimate import estimate_trees

    fits = []
    for points, views in pass_clouds:
        if len(points) < 1000:
            return None
        found = estimate_trees(points, boxes, ground, config.dbh, viewpoints=views if use_viewpoints else None)
        fits.append({e.tree_id: e for e in found if e.status == "ok"})
    return fits


def axes_of_fits(fits):
    """``pass_fits``' result as per pass ``{tree_id: (2,) m}``, the breast-height axes; None stays None."""
    return None if fits is None else [{i: np.array([e.x, e.y]) for i, e in one.items()} for one in fits]


def pass_axes(pass_clouds, ground, boxes, config, use_viewpoints=False):
    """Per pass cloud, ``{tree_id: (2,) m}``: the breast-height axes of the ``ok`` fits on it (``pass_fits``); None
    when a pass has fewer than 1000 points."""
    return axes_of_fits(pass_fits(pass_clouds, ground, boxes, config, use_viewpoints))


def _per_true_tree(boxes, truth_xy, fits, measure):
    """``measure(tree_id)`` (m) for every box matched to a true tree whose id every pass of every ``fits`` holds:
    the values and the truth index of each."""
    from dbh.evaluate import match_trees

    if not boxes or any(f is None for f in fits):
        return np.zeros(0), np.zeros(0, np.int64)
    t_idx, b_idx = match_trees(np.array([b.center_xy for b in boxes]), np.asarray(truth_xy, float).reshape(-1, 2))
    out, which = [], []
    for t, b in zip(t_idx, b_idx):
        tree_id = boxes[b].tree_id
        if all(tree_id in one for f in fits for one in f):
            out.append(measure(tree_id))
            which.append(t)
    return np.asarray(out, float), np.asarray(which, np.int64)


def fitted_doubling(pass_clouds, ground, boxes, truth_xy, config, use_viewpoints=False, fits=None):
    """Stem doubling as the issue defines it: per true tree with a map box and an ``ok`` fit on both passes, the
    distance (m) between the breast-height axes fitted on the first-pass and on the last-pass cloud, each on its own
    (``pass_axes``; or the given ``pass_fits``). Returns the distances and the truth index of each."""
    if fits is not None:
        fits = axes_of_fits(fits)
    elif boxes:
        fits = pass_axes(pass_clouds, ground, boxes, config, use_viewpoints)
    return _per_true_tree(boxes, truth_xy, [fits],
                          lambda i: float(np.linalg.norm(fits[0][i] - fits[1][i])))


JOINT_SLICE_M = 1.0
"""Height of the slice around breast height (over the map's ground at the box centre) that the joint fit of the two
passes takes, metres: 0.8-1.8 m, taller than the map DBH's 0.6 m (more points; the fit models each pass's tilt)."""
JOINT_BAND_MARGIN_M = 0.5
"""The unthinned pass clouds keep the points within the joint slice's half height plus this of breast height over the
map's ground, metres (the slice is cut over the ground at each box's centre, which differs across a box on a slope)."""
JOINT_MAX_POINTS = 1500
"""Most slice points per tree and pass in the joint fit (a seeded random subset of larger slices)."""
JOINT_MIN_INLIERS = 30
"""Fewest points per pass that the joint fit's robust weights keep (weight > 0) for an ``ok`` fit."""
JOINT_TUKEY_C = 3.0
"""Tukey biweight cut of the joint fit, in robust scales (1.4826 median |residual|) of the tree's residuals."""
JOINT_MIN_SCALE_M = 0.003
"""Smallest robust scale of the residuals the biweight cut is taken from, metres."""
JOINT_ITERATIONS = 25
"""Reweighted Gauss-Newton iterations of the joint fit."""
JOINT_MAX_MOVE_M = 0.06
"""A joint fit whose centre moved farther than this from its pass's library fit is not ``ok`` (slid along an arc too
narrow to hold it), metres; on the three loops the largest move is 4.5 cm."""
JOINT_MAX_RADIUS_CHANGE = 0.25
"""Likewise for a radius that moved by more than this share of the library fits' mean (largest on the loops: 15 %)."""


@dataclass(frozen=True)
class JointAxes:
    """Two passes' breast-height axes of B stems fitted with one shared radius (``fit_joint_axes``), metres:
    ``centers (B, 2, 2)`` each pass's axis at breast height (dz = 0), ``tilts (B, 2, 2)`` each pass's axis slope
    (horizontal m per m of height), ``radius (B,)`` shared, ``inliers (B, 2)`` points kept (weight > 0) per pass,
    ``rms (B,)`` the kept points' weighted RMS residual, ``ok (B,)``."""

    centers: np.ndarray
    tilts: np.ndarray
    radius: np.ndarray
    inliers: np.ndarray
    rms: np.ndarray
    ok: np.ndarray


def tukey_weights(res, mask):
    """Tukey biweights (B, M) of residuals ``res (B, M)`` (m) where ``mask``: cut at ``JOINT_TUKEY_C`` robust scales
    (1.4826 median |residual|, at least ``JOINT_MIN_SCALE_M``) of each row's residuals; 0 off the mask."""
    scale = 1.4826 * np.nanmedian(np.where(mask, np.abs(res), np.nan), axis=1)
    cut = JOINT_TUKEY_C * np.maximum(np.nan_to_num(scale, nan=1.0), JOINT_MIN_SCALE_M)
    return np.where(mask, np.clip(1.0 - (res / cut[:, None]) ** 2, 0.0, None) ** 2, 0.0)


def gauss_newton_step(w, J, res):
    """Per row b, the weighted Gauss-Newton step (B, P) of residuals ``res (B, M)`` with weights ``w (B, M)`` and
    Jacobian ``J (B, M, P)`` (lightly damped, so that a parameter no point holds stays put); 0 where not finite."""
    n = J.shape[-1]
    H = np.einsum("bm,bmi,bmj->bij", w, J, J)
    H += 1e-6 * np.einsum("bii->bi", H)[:, :, None] * np.eye(n) + 1e-12 * np.eye(n)
    step = np.linalg.solve(H, -np.einsum("bm,bmi,bm->bi", w, J, res)[..., None])[..., 0]
    return np.where(np.isfinite(step), step, 0.0)


def fit_joint_axes(xy, dz, side, mask, centers, tilts, radius, max_radius=1.0, iterations=JOINT_ITERATIONS,
                   min_inliers=JOINT_MIN_INLIERS):
    """Robust joint fit of B stems seen on two passes: padded slice points ``xy (B, M, 2)`` with their height above
    breast height ``dz (B, M)`` and pass ``side (B, M)`` (0 or 1), real where ``mask (B, M)``; per pass an axis (its
    centre c_k at dz = 0 and its tilt t_k), and ONE radius r for both, so that a one-sided arc's centre no longer
    trades off against a radius of its own. Minimises sum w (|xy - c_k - t_k dz| - r)^2 by Gauss-Newton with Tukey
    weights re-taken every iteration, from ``centers (B, 2, 2)``, ``tilts (B, 2, 2)`` and ``radius (B,)`` (the
    per-pass fits), not ``ok`` when it moved far from them (``JOINT_MAX_MOVE_M``, ``JOINT_MAX_RADIUS_CHANGE``).
    No taper: over a 1 m slice it changes the radius by a few mm, symmetrically in dz, and a free taper trades off
    against the tilt towards the viewer on a one-sided arc. Metres."""
    xy, dz, mask = np.asarray(xy, float), np.asarray(dz, float), np.asarray(mask, bool)
    on = [(np.asarray(side) == k) & mask for k in (0, 1)]
    theta = np.concatenate([centers[:, 0], tilts[:, 0], centers[:, 1], tilts[:, 1], radius[:, None]], axis=1)
    for _ in range(max(iterations, 1)):
        c = np.where(on[0][..., None], theta[:, None, 0:2], theta[:, None, 4:6])
        t = np.where(on[0][..., None], theta[:, None, 2:4], theta[:, None, 6:8])
        diff = xy - c - t * dz[..., None]
        rho = np.maximum(np.linalg.norm(diff, axis=-1), 1e-9)
        res = rho - theta[:, None, 8]
        w = tukey_weights(res, mask)
        u = -diff / rho[..., None]  # d res / d c_k
        J = np.zeros(xy.shape[:2] + (9,))
        for k in (0, 1):
            J[..., 4 * k:4 * k + 2] = u * on[k][..., None]
            J[..., 4 * k + 2:4 * k + 4] = u * (dz * on[k])[..., None]
        J[..., 8] = -1.0
        theta = theta + gauss_newton_step(w, J, res)
    kept = np.stack([((w > 0) & one).sum(axis=1) for one in on], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt((w * res ** 2).sum(axis=1) / w.sum(axis=1))
    moved = np.linalg.norm(np.stack([theta[:, 0:2], theta[:, 4:6]], axis=1) - centers, axis=2).max(axis=1)
    ok = (np.all(np.isfinite(theta), axis=1) & (kept.min(axis=1) >= min_inliers) & (theta[:, 8] > 0)
          & (theta[:, 8] < max_radius) & (moved <= JOINT_MAX_MOVE_M)
          & (np.abs(theta[:, 8] - radius) <= JOINT_MAX_RADIUS_CHANGE * radius))
    return JointAxes(np.stack([theta[:, 0:2], theta[:, 4:6]], axis=1), np.stack([theta[:, 2:4], theta[:, 6:8]], axis=1),
                     theta[:, 8], kept, rms, ok)


def joint_pass_axes(pass_clouds, ground, boxes, config, fits=None, thickness_m=JOINT_SLICE_M):
    """``{tree_id: (2, 2)}``: the first-pass and last-pass breast-height axes (m) of every tree with an ``ok`` fit on
    both passes, refitted on both passes' slice points together with one shared radius (``fit_joint_axes``; started
    from the per-pass fits ``fits``, from ``pass_fits`` when not given). None when a pass has too few points."""
    from dbh.estimate import select_slices
    from dbh.fit import pad_groups

    fits = pass_fits(pass_clouds, ground, boxes, config) if fits is None else fits
    if fits is None:
        return None
    both = [b for b in boxes if all(b.tree_id in one for one in fits)]
    if not both:
        return {}
    cuts = [select_slices(points, both, ground, config.dbh, thickness_m=thickness_m) for points, _ in pass_clouds]
    # one group per (tree, pass): groups 2t and 2t+1 side by side make tree t's row of the joint fit
    values = np.concatenate([np.column_stack([cut.points[:, :2], cut.points[:, 2] - cut.breast_z[cut.tree_index],
                                              np.full(len(cut.points), k)]) for k, cut in enumerate(cuts)])
    group = np.concatenate([2 * cut.tree_index + k for k, cut in enumerate(cuts)])
    padded, mask, _ = pad_groups(values, group, 2 * len(both), JOINT_MAX_POINTS, np.random.default_rng(config.dbh.seed))
    padded, mask = padded.reshape(len(both), -1, 4), mask.reshape(len(both), -1)
    starts = [[fits[k][b.tree_id] for k in (0, 1)] for b in both]
    centers = np.array([[[e.x, e.y] for e in pair] for pair in starts])
    tilts = np.array([[np.array(e.axis[:2]) / e.axis[2] for e in pair] for pair in starts])
    radius = np.array([0.25 * (pair[0].dbh_m + pair[1].dbh_m) for pair in starts])
    joint = fit_joint_axes(padded[..., :2], padded[..., 2], padded[..., 3].astype(np.int64), mask, centers, tilts,
                           radius, max_radius=config.dbh.max_dbh_m / 2.0)
    return {b.tree_id: joint.centers[t] for t, b in enumerate(both) if joint.ok[t]}


def joint_doubling(pass_clouds, ground, boxes, truth_xy, config, fits=None, thickness_m=JOINT_SLICE_M):
    """Stem doubling as the issue defines it, with the two passes' axes fitted jointly (``joint_pass_axes``: one
    radius for both arcs of a stem): per true tree with a map box and an ``ok`` fit on both passes, the distance (m)
    between its first-pass and last-pass breast-height axes. Returns the distances and the truth index of each."""
    axes = joint_pass_axes(pass_clouds, ground, boxes, config, fits, thickness_m) if boxes else None
    return _per_true_tree(boxes, truth_xy, [None if axes is None else [axes]],
                          lambda i: float(np.linalg.norm(axes[i][0] - axes[i][1])))


def fit_axes_given_radius(xy, dz, mask, centers, tilts, radius, iterations=JOINT_ITERATIONS, min_inliers=JOINT_MIN_INLIERS):
    """Robust fit of B stem axes, each on its own points, with each stem's radius given: padded slice points
    ``xy (B, M, 2)`` at heights ``dz (B, M)`` above breast height, real where ``mask (B, M)``; an axis' centre c at
    dz = 0 and its tilt t minimise sum w (|xy - c - t dz| - r)^2 (Gauss-Newton, Tukey weights re-taken every
    iteration) from ``centers (B, 2)``, ``tilts (B, 2)``, with r = ``radius (B,)`` fixed. A one-sided arc holds its
    centre's range poorly when the radius is free (the two trade off); with the radius known it holds it to the
    radius' error. Returns (centres (B, 2), tilts (B, 2), points kept (B,), ok (B,)): not ``ok`` with fewer than
    ``min_inliers`` kept or a centre moved farther than ``JOINT_MAX_MOVE_M`` from its start. Metres."""
    xy, dz, mask = np.asarray(xy, float), np.asarray(dz, float), np.asarray(mask, bool)
    start = np.asarray(centers, float)
    theta = np.concatenate([start, np.asarray(tilts, float)], axis=1)
    radius = np.asarray(radius, float)
    for _ in range(max(iterations, 1)):
        diff = xy - theta[:, None, 0:2] - theta[:, None, 2:4] * dz[..., None]
        rho = np.maximum(np.linalg.norm(diff, axis=-1), 1e-9)
        res = rho - radius[:, None]
        w = tukey_weights(res, mask)
        u = -diff / rho[..., None]
        theta = theta + gauss_newton_step(w, np.concatenate([u, u * dz[..., None]], axis=-1), res)
    kept = ((w > 0) & mask).sum(axis=1)
    ok = (np.all(np.isfinite(theta), axis=1) & (kept >= min_inliers)
          & (np.linalg.norm(theta[:, 0:2] - start, axis=1) <= JOINT_MAX_MOVE_M))
    return theta[:, 0:2], theta[:, 2:4], kept, ok


def given_radius_pass_axes(pass_clouds, ground, boxes, config, fits, radius_by_tree, thickness_m=JOINT_SLICE_M):
    """``{tree_id: (2, 2)}``: the first-pass and last-pass breast-height axes (m) of every tree with an ``ok``
    library fit on both passes (``fits``, the starts) and a radius in ``radius_by_tree`` (m, the map DBH's), each
    pass's axis fitted on that pass's slice points alone (``fit_axes_given_radius``, a ``thickness_m`` slice)."""
    from dbh.estimate import select_slices
    from dbh.fit import pad_groups

    both = [b for b in boxes if b.tree_id in radius_by_tree and all(b.tree_id in one for one in fits)]
    if not both:
        return {}
    radius = np.array([radius_by_tree[b.tree_id] for b in both])
    axes, ok = [], np.ones(len(both), bool)
    for k, (points, _) in enumerate(pass_clouds):
        cut = select_slices(points, both, ground, config.dbh, thickness_m=thickness_m)
        values = np.column_stack([cut.points[:, :2], cut.points[:, 2] - cut.breast_z[cut.tree_index]])
        padded, mask, _ = pad_groups(values, cut.tree_index, len(both), JOINT_MAX_POINTS, np.random.default_rng(config.dbh.seed))
        starts = [fits[k][b.tree_id] for b in both]
        centers = np.array([[e.x, e.y] for e in starts])
        tilts = np.array([np.array(e.axis[:2]) / e.axis[2] for e in starts])
        found, _, _, good = fit_axes_given_radius(padded[..., :2], padded[..., 2], mask, centers, tilts, radius)
        axes.append(found)
        ok &= good
    return {b.tree_id: np.stack([axes[0][t], axes[1][t]]) for t, b in enumerate(both) if ok[t]}


def given_radius_doubling(pass_clouds, ground, boxes, truth_xy, config, fits, radius_by_tree, thickness_m=JOINT_SLICE_M):
    """Stem doubling as the issue defines it, each pass's axis fitted on that pass alone with the stem's radius
    given (the map DBH's; ``given_radius_pass_axes``): per true tree with a map box, a map radius and an ``ok`` fit
    on both passes, the distance (m) between its first-pass and last-pass breast-height axes. Returns the distances
    and the truth index of each."""
    axes = given_radius_pass_axes(pass_clouds, ground, boxes, config, fits, radius_by_tree, thickness_m) if boxes and fits else None
    return _per_true_tree(boxes, truth_xy, [None if axes is None else [axes]],
                          lambda i: float(np.linalg.norm(axes[i][0] - axes[i][1])))


def breast_band_passes(detection_clouds, stamps, poses, ground, config, T_base_lidar):
    """The first-pass and last-pass clouds (``pass_clouds_of``) of every scan's points, not thinned, within the joint
    slice's half height plus ``JOINT_BAND_MARGIN_M`` of breast height over the map's ``ground`` (m)."""
    band = (ground, config.dbh.breast_height_m, JOINT_SLICE_M / 2.0 + JOINT_BAND_MARGIN_M)
    return pass_clouds_of(detection_clouds, stamps, poses, None, T_base_lidar, band=band)


def given_radius_doubling_of(detection_clouds, stamps, poses, ground, boxes, truth_xy, config, T_base_lidar, radii):
    """``given_radius_doubling`` of a map placed by ``poses`` (its ``ground``, ``boxes`` and DBH ``radii``) from the
    scans' detection clouds, the passes' library fits included: (distances (m), truth index of each)."""
    passes = pass_clouds_of(detection_clouds, stamps, poses, config.slam.map_voxel, T_base_lidar)
    fits = pass_fits(passes, ground, boxes, config) if boxes else None
    full = breast_band_passes(detection_clouds, stamps, poses, ground, config, T_base_lidar) if fits else None
    return given_radius_doubling(full, ground, boxes, truth_xy, config, fits, radii)


def pose_doubling(pass_clouds, truth_pass_clouds, ground, boxes, truth_xy, config):
    """Stem doubling the poses cause: per true tree, |(first - last) - (first - last)_true| (m), the axes'
    first-pass-minus-last-pass vector fitted on ``pass_clouds`` (the variant's poses) minus the same vector fitted on
    ``truth_pass_clouds`` (the same scans placed with the true poses), in the same boxes over the same ground.

    Each pass sees a stem from its own side, and its fit carries that side's bias (``fitted_doubling`` cannot tell it
    from a misalignment); on the same points and boxes that bias is the same under both poses and cancels, leaving
    the shift between the passes that the poses made. Returns the distances and the truth index of each.
    """
    fits = pass_axes(pass_clouds, ground, boxes, config) if boxes else None
    ref = pass_axes(truth_pass_clouds, ground, boxes, config) if fits else None
    return _per_true_tree(boxes, truth_xy, [fits, ref],
                          lambda i: float(np.linalg.norm((fits[0][i] - fits[1][i]) - (ref[0][i] - ref[1][i]))))


def pass_clouds_of(detection_clouds, stamps, poses, voxel, T_base_lidar, pass_fraction=PASS_FRACTION, shift_last=None,
                   band=None):
    """The first-pass and last-pass clouds (first and last ``pass_fraction`` of the scans) from the scans' own
    detection clouds, placed with ``poses`` and thinned to the map voxel ``voxel`` (m; None: every scan's points
    kept); ``shift_last (3,)`` m moves the last pass (the check that the measure sees a known doubling); ``band``
    (ground, height, half width; m): only the points that far from that height above the ground, scan by scan (a
    long pass's every point would not fit in memory)."""
    by_stamp = dict(zip(stamps.tolist(), poses))
    out = []
    for chosen in pass_stamps(stamps, pass_fraction):
        clouds = [(s, detection_clouds.get(s)) for s in chosen.tolist()]
        if band is None:
            points, views = placed_clouds(clouds, by_stamp, T_base_lidar)
        else:
            ground, height, half = band
            scans = [placed_clouds([one], by_stamp, T_base_lidar) for one in clouds]
            near = [np.abs(ground.height_above_ground(p.astype(np.float64)) - height) <= half for p, _ in scans]
            points = np.concatenate([p[k] for (p, _), k in zip(scans, near)] or [np.zeros((0, 3), np.float32)])
            views = np.concatenate([v[k] for (_, v), k in zip(scans, near)] or [np.zeros((0, 3), np.float32)])
        out.append(thinned(points, views, voxel) if voxel else (points, views))
    if shift_last is not None:
        out[1] = (out[1][0] + np.asarray(shift_last, np.float32), out[1][1] + np.asarray(shift_last, np.float32))
    return out


SHIFT_MIN_POINTS = 100
"""Fewest breast-height slice points of a tree on each pass for the fit-free doubling (``shift_doubling``)."""


def shift_doubling(pass_clouds, truth_pass_clouds, ground, boxes, truth_xy, config):
    """Fit-free stem doubling of the poses: per true tree, |mean shift on the first pass - mean shift on the last| (m),
    a point's shift being its place under the variant's poses minus under the true ones (``paired_pass_clouds``: the
    same points), over the points of the tree's breast-height slice (the map DBH's box, ground and slice, cut from
    the truth placement; at least ``SHIFT_MIN_POINTS``). What ``pose_doubling`` measures, without the fits' noise.
    Returns the distances and the truth index of each."""
    from dbh.estimate import select_slices

    shifts = []
    for (placed, _), (reference, _) in zip(pass_clouds, truth_pass_clouds):
        # select_slices carries a per-point array along with the slice points (its viewpoints): the variant's places
        cut = select_slices(reference, boxes, ground, config.dbh, viewpoints=placed) if boxes and len(reference) else None
        if cut is None or not len(cut.points):
            return np.zeros(0), np.zeros(0, np.int64)
        count = np.bincount(cut.tree_index, minlength=len(boxes))
        moved = cut.viewpoints[:, :2] - cut.points[:, :2]
        summed = np.column_stack([np.bincount(cut.tree_index, moved[:, k], len(boxes)) for k in (0, 1)])
        mean = summed / np.maximum(count, 1)[:, None]
        shifts.append({boxes[t].tree_id: mean[t] for t in np.flatnonzero(count >= SHIFT_MIN_POINTS)})
    return _per_true_tree(boxes, truth_xy, [shifts], lambda i: float(np.linalg.norm(shifts[0][i] - shifts[1][i])))


def paired_pass_clouds(detection_clouds, stamps, poses, truth_poses, voxel, T_base_lidar, pass_fraction=PASS_FRACTION):
    """The first-pass and last-pass clouds placed with ``poses`` and with ``truth_poses`` (both (N,4,4) at
    ``stamps``), holding the same points: the scans' detection clouds thinned to the first point of every ``voxel``
    (m) as placed by the true poses. Returns (the variant's two (points, viewpoints) pairs, the truth's two)."""
    by_stamp, by_truth = dict(zip(stamps.tolist(), poses)), dict(zip(stamps.tolist(), truth_poses))
    variant, truth = [], []
    for chosen in pass_stamps(stamps, pass_fraction):
        clouds = [(s, detection_clouds.get(s)) for s in chosen.tolist()]
        placed, reference = placed_clouds(clouds, by_stamp, T_base_lidar), placed_clouds(clouds, by_truth, T_base_lidar)
        keep = first_of_voxels(reference[0], voxel)
        variant.append((placed[0][keep], placed[1][keep]))
        truth.append((reference[0][keep], reference[1][keep]))
    return variant, truth


def scored_map(points, config, sim, truth_poses, landmarks=(), ground=None, boxes=None, viewpoints=None, weights=None):
    """The map DBH of ``points`` (``slam.trees.trees_on_map``, as the pipeline's ``finish``) scored against the
    simulation's truth (``dbh.evaluate.evaluate_dbh``, trees passed within ``map_max_range`` of ``truth_poses``)."""
    return scored_map_and_radii(points, config, sim, truth_poses, landmarks, ground, boxes, viewpoints, weights)[0]


def scored_map_and_radii(points, config, sim, truth_poses, landmarks=(), ground=None, boxes=None, viewpoints=None,
                         weights=None):
    """``scored_map``'s evaluation and ``{box tree_id: radius (m)}`` of the map DBH's ``ok`` fits (keyed by the box,
    not by the landmark id a tree takes: the fits come in the boxes' order)."""
    from dbh.evaluate import evaluate_dbh
    from slam.trees import map_trees, trees_on_map

    if ground is None or boxes is None:
        ground, boxes = map_trees(points, config)
    trees, estimates = trees_on_map(points, config, landmarks=list(landmarks), ground=ground, boxes=boxes,
                                    viewpoints=viewpoints, weights=weights)
    radii = {b.tree_id: e.dbh_m / 2.0 for b, e in zip(boxes, estimates) if e.status == "ok"}
    return evaluate_dbh(np.array([[t.x, t.y] for t in trees]).reshape(-1, 2), np.array([t.dbh_m for t in trees]),
                        [t.status for t in trees], np.array([[t.x_bh, t.y_bh] for t in sim.forest.trees]),
                        np.array([t.dbh_m for t in sim.forest.trees]), trajectory_xyz=truth_poses[:, :3, 3],
                        max_distance_m=config.slam.map_max_range), radii


def map_in_truth_frame(stamps, poses, sim, pipeline, config, cloud_hits=None, ground_boxes=None):
    """A variant's map as the pipeline rebuilds it, in the truth frame: the true poses, the APE (evo, SE(3)), the
    poses moved by its alignment, the pipeline's clouds placed by those (points, viewpoints, hit weights or None)
    and the map's ground and trunk boxes (``slam.trees.map_trees``; or ``ground_boxes``, another map's:
    ``stem_alignment_eval.py --same-boxes``)."""
    from slam.evaluation import trajectory_errors
    from slam.trees import map_trees

    truth_poses = sim.base_poses(stamps)
    ape = trajectory_errors(stamps, poses, stamps, truth_poses)
    aligned = np.einsum("ij,njk->nik", ape["alignment"], poses)
    points, views, *weights = placed_clouds(pipeline._clouds, dict(zip(np.asarray(stamps).tolist(), aligned)),
                                            pipeline.extrinsics.T_base_lidar, cloud_hits)
    ground, boxes = map_trees(points, config) if ground_boxes is None else ground_boxes
    return truth_poses, ape, aligned, points, views, weights[0] if weights else None, ground, boxes


def doubling_summary(key: str, values) -> dict:
    """``{key}_n``, ``{key}_median_cm`` and ``{key}_p95_cm`` of one doubling measure's distances (m); None when empty."""
    values = np.asarray(values, float)
    return {f"{key}_n": int(len(values)),
            f"{key}_median_cm": round(100 * float(np.median(values)), 2) if len(values) else None,
            f"{key}_p95_cm": round(100 * float(np.percentile(values, 95)), 2) if len(values) else None}


def evaluate_variant(name, stamps, poses, landmarks, sim, pipeline, config, detection_clouds, use_viewpoints=False,
                     cloud_hits=None):
    truth_poses, ape, aligned, points, views, weights, ground, boxes = map_in_truth_frame(stamps, poses, sim, pipeline,
                                                                                           config, cloud_hits)
    truth_xy = np.array([[t.x_bh, t.y_bh] for t in sim.forest.trees])
    T_base_lidar = pipeline.extrinsics.T_base_lidar

    def scored(viewpoints, weights=weights):
        return scored_map(points, config, sim, truth_poses, landmarks, ground, boxes, viewpoints, weights)

    evaluation, radii = scored_map_and_radii(points, config, sim, truth_poses, landmarks, ground, boxes, None, weights)
    passes = pass_clouds_of(detection_clouds, stamps, aligned, config.slam.map_voxel, T_base_lidar)
    fits = pass_fits(passes, ground, boxes, config) if boxes else None
    doubling, doubled = fitted_doubling(passes, ground, boxes, truth_xy, config, fits=fits)
    # every scan's points in the breast-height band: the axes refitted on both passes together (one radius per
    # stem), and each pass alone with the map DBH's radius
    full = breast_band_passes(detection_clouds, stamps, aligned, ground, config, T_base_lidar)
    joint, joint_trees = joint_doubling(full, ground, boxes, truth_xy, config, fits=fits)
    given, given_trees = given_radius_doubling(full, ground, boxes, truth_xy, config, fits, radii)
    # the doubling the poses make: the same scans' points under these poses and under the true ones
    pose_passes, truth_passes = paired_pass_clouds(detection_clouds, stamps, aligned, truth_poses, config.slam.map_voxel,
                                                   T_base_lidar)
    by_poses, by_poses_trees = pose_doubling(pose_passes, truth_passes, ground, boxes, truth_xy, config)
    by_shift, by_shift_trees = shift_doubling(pose_passes, truth_passes, ground, boxes, truth_xy, config)
    detector = detector_doubling(pipeline, stamps, aligned, truth_xy, config)
    row = {"variant": name, "ape_rmse_m": round(ape["ape_rmse"], 4), "ape_max_m": round(ape["ape_max"], 4)}
    row.update(evaluation.summary())
    if weights is not None:  # the same map's DBH with every point counted once (the map before the hit counts)
        unweighted = scored(None, None).summary()
        row.update({f"unweighted_{k}": unweighted[k] for k in ("rmse_cm", "bias_cm", "fail_rate_percent", "recall")})
    if use_viewpoints:  # the same map's DBH with each point's lidar position given to the fits
        with_views = scored(views).summary()
        row.update({f"viewpoints_{k}": with_views[k] for k in ("rmse_cm", "bias_cm", "fail_rate_percent", "recall")})
    for key, values in (("doubling", doubling), ("doubling_given_radius", given), ("doubling_joint", joint), ("doubling_poses", by_poses),
                        ("doubling_shift", by_shift), ("doubling_detector", detector)):
        row.update(doubling_summary(key, values))
    # per tree (truth index): DBH error and offset (cm), the doublings (cm), for the diagnosis of where errors come from
    pairs = evaluation.pairs
    row["per_tree"] = {int(t): {"error_cm": round(100 * float(e), 3), "offset_cm": round(100 * float(o), 2),
                                "min_distance_m": round(float(d), 2)}
                       for t, e, o, d in zip(pairs["truth_index"], pairs["error_m"], pairs["offset_m"], pairs["min_distance_m"])}
    for key, trees, values in (("doubling_cm", doubled, doubling), ("doubling_given_radius_cm", given_trees, given),
                               ("doubling_joint_cm", joint_trees, joint),
                               ("doubling_poses_cm", by_poses_trees, by_poses),
                               ("doubling_shift_cm", by_shift_trees, by_shift)):
        for t, d in zip(trees.tolist(), values.tolist()):
            row["per_tree"].setdefault(int(t), {})[key] = round(100 * d, 2)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sites", default="young,mixed,mature,maple")
    parser.add_argument("--speed", type=float, default=1.0, help="m/s")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: the whole path)")
    parser.add_argument("--trajectory", choices=("loop", "exhaustive"), default="loop", help="the simulated path "
                        "(``treeslam simulate --trajectory``); a cache must hold the same")
    parser.add_argument("--json", default="", help="write the rows to this JSON file")
    parser.add_argument("--cache", default="", help="pickle of the front-end recording per site (SITE is replaced), "
                        "written when missing, and of the trunk detections next to it: replays skip the front end "
                        "and the detector")
    parser.add_argument("--viewpoints", action="store_true", help="also score the map DBH with each point's lidar "
                        "position given to the fits (``estimate_trees(viewpoints=)``: viewpoints_* columns)")
    parser.add_argument("--unweighted", action="store_true", help="score the map DBH without the points' hit counts "
                        "(the map before 15 Dec: every point counts once)")
    parser.add_argument("--recount-hits", action="store_true", help="recount the hits from the recording's detection "
                        "clouds (``recount_hits``, what a cache made before 15 Dec 07:04 UTC gets) even when it holds them")
    parser.add_argument("--slam", default="", help='JSON of front-end (`slam`) config overrides for the recording, '
                        'e.g. {"odom_slip_window": 0}; a cache recorded otherwise is refused')
    parser.add_argument("--dbh", default="", help='JSON of map-DBH (`dbh`) config overrides for every variant, the '
                        'truth poses\' too, e.g. {"tape_correction": true} (the trunk detector keeps the recording\'s)')
    parser.add_argument("--variants", default="", help="JSON list of [name, graph-config overrides] replacing the "
                        "ablations, e.g. [[\"+loop closure\", {}]]")
    args = parser.parse_args()
    from slam.graph.config import GraphConfig
    from slam.graph.detect import make_dbh_detector

    variants = [
        ("+wheel", dict(use_imu=False, use_landmarks=False, use_loop_closure=False)),
        ("+imu", dict(use_landmarks=False, use_loop_closure=False)),
        ("+landmarks", dict(use_loop_closure=False)),
        ("+loop closure", dict()),
    ]
    if args.variants:
        variants = [tuple(v) for v in json.loads(args.variants)]
    rows = []
    for site in args.sites.split(","):
        cache = args.cache.replace("SITE", site) if args.cache else ""
        config, sim, pipeline, events, front_seconds, cloud_hits = load_or_record(site, args.speed, args.seed, args.duration, cache,
                                                                                  args.recount_hits, args.trajectory,
                                                                                  json.loads(args.slam) if args.slam else None)
        recorded, config = config, with_dbh_overrides(config, args.dbh)
        if args.unweighted:
            cloud_hits = None
        frames = [m for k, m in events if k == "frame"]
        detection_clouds = {float(f.stamp): f.detection_cloud_base for f in frames}
        stamps, front = np.array([f.stamp for f in frames]), np.stack([f.T_world_base for f in frames])
        duration = stamps[-1] - stamps[0]
        print(f"# {site}: {len(stamps)} scans, {duration:.0f} s, front end {front_seconds:.0f} s ({duration / front_seconds:.2f}x real time)", flush=True)
        results = [("icp (paper)", stamps, front, [], {})]
        detector = CachedDetector(make_dbh_detector(recorded), cache.replace(".pkl", "-detections.pkl") if cache else "")
        for name, overrides in variants:
            graph_config = GraphConfig.model_validate(merge(config.slam.graph.model_dump(), overrides))
            backend, seconds = replay(events, graph_config, pipeline.extrinsics, detector)
            s, p = backend.trajectory()
            stats = backend.stats()
            info = {"backend_s": round(seconds, 1), "keyframes": stats.get("keyframes", 0),
                    "landmarks": stats.get("landmarks_confirmed", 0), "loop_closures": stats.get("loop_closures", 0),
                    "isam2_ms_median": round(stats.get("isam2_update_ms_median", float("nan")), 2),
                    "final_batch_s": round(stats.get("final_batch_s", 0.0), 2),
                    "icp_scale": round(stats.get("icp_scale", 1.0), 5), "trunk_range_bias_cm": round(100 * stats.get("trunk_range_bias_m", 0.0), 2)}
            results.append((name, s, p, backend.trees(), info))
        detector.save()
        results.append(("truth poses", stamps, sim.base_poses(stamps), [], {}))
        for name, s, p, landmarks, info in results:
            row = {"site": site, **evaluate_variant(name, s, p, landmarks, sim, pipeline, config, detection_clouds,
                                                    args.viewpoints, cloud_hits), **info}
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "per_tree"}), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    print()
    header = ["site", "variant", "ape_rmse_m", "rmse_cm", "bias_cm", "fail_rate_percent", "doubling_median_cm", "doubling_p95_cm",
              "doubling_given_radius_median_cm", "doubling_given_radius_p95_cm",
              "doubling_joint_median_cm", "doubling_joint_p95_cm",
              "doubling_poses_median_cm", "doubling_poses_p95_cm", "doubling_shift_median_cm", "doubling_shift_p95_cm",
              "doubling_detector_median_cm", "doubling_detector_p95_cm", "loop_closures", "landmarks"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(str(row.get(h, "")) for h in header) + " |")


if __name__ == "__main__":
    main()
