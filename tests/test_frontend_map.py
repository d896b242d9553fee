"""The voxel maps: first point per voxel kept, revisits add nothing, queues stay bounded."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from slam.localmap import VoxelMap, VoxelSet, voxel_downsample, voxel_keys


def _from_earliest_scan(kept: np.ndarray, scans: list[np.ndarray], voxel: float) -> bool:
    """True when every kept point is a point of the earliest scan that reached its voxel (within a scan any point may win)."""
    points = np.concatenate(scans)
    scan_id = np.repeat(np.arange(len(scans)), [len(s) for s in scans])
    keys = voxel_keys(points, voxel)
    order = np.lexsort((scan_id, keys))
    first_of_key = np.r_[True, keys[order][1:] != keys[order][:-1]]
    earliest = dict(zip(keys[order][first_of_key].tolist(), scan_id[order][first_of_key].tolist()))
    allowed = {tuple(p) for p, k, i in zip(points.tolist(), keys.tolist(), scan_id.tolist()) if earliest[k] == i}
    return all(tuple(p) in allowed for p in kept.tolist())


def test_voxel_map_keeps_the_first_point_of_every_voxel_across_inserts_and_merges():
    rng = np.random.default_rng(3)
    scans = [rng.uniform(-0.6, 0.6, size=(4000, 3)).astype(np.float32) for _ in range(30)]
    vm = VoxelMap(0.05, merge_every_points=500)  # small queues: many merges, 8 tiles of 12.8 m meet at the origin
    for scan in scans:
        vm.insert(scan)
    got = vm.points()
    n_voxels = len(np.unique(voxel_keys(np.concatenate(scans), 0.05)))
    assert len(got) == len(vm) == n_voxels  # one point per voxel: every voxel reached, none twice
    assert len(np.unique(voxel_keys(got, 0.05))) == n_voxels
    assert _from_earliest_scan(got, scans, 0.05)


def test_revisiting_the_same_area_adds_nothing_and_queues_stay_bounded():
    rng = np.random.default_rng(5)
    scan = rng.uniform(0.0, 5.0, size=(20000, 3)).astype(np.float32)
    vm = VoxelMap(0.02, merge_every_points=1000)
    vm.insert(scan)
    before = vm.points().copy()
    centres = ((np.floor(before / 0.02) + 0.5) * 0.02).astype(np.float32)  # other points in the same voxels
    for k in range(20):  # the same place seen again: voxels already held keep their first point
        vm.insert(centres if k % 2 else scan[rng.permutation(len(scan))])
        for tile, count in vm._pending_count.items():
            held = len(vm._tiles[tile][0]) if tile in vm._tiles else 0
            assert count < max(vm.merge_every_points, held) + len(scan)
    after = vm.points()
    np.testing.assert_array_equal(after, before)


def test_voxel_downsample_keeps_the_first_point_of_each_voxel_in_input_order():
    pts = np.array([[0.01, 0.01, 0.0], [0.5, 0.5, 0.5], [0.02, 0.03, 0.01], [0.51, 0.52, 0.55], [2.0, 0.0, 0.0]], np.float32)
    np.testing.assert_array_equal(voxel_downsample(pts, 0.1), pts[[0, 1, 4]])
    rng = np.random.default_rng(0)
    many = rng.uniform(-3, 3, size=(5000, 3)).astype(np.float32)
    _, first = np.unique(voxel_keys(many, 0.2), return_index=True)
    np.testing.assert_array_equal(voxel_downsample(many, 0.2), many[np.sort(first)])


def test_voxel_set_reports_exactly_one_fresh_point_per_new_voxel():
    rng = np.random.default_rng(11)
    first = rng.uniform(0.0, 2.0, size=(5000, 3))
    second = rng.uniform(1.0, 3.0, size=(5000, 3))  # overlaps half of the first in x, y and z
    vs = VoxelSet(0.05)
    kept, fresh = vs.insert(first)
    np.testing.assert_array_equal(first[kept].astype(np.float32), voxel_downsample(first, 0.05))  # the first point per voxel
    assert fresh.all() and len(vs) == len(np.unique(voxel_keys(first, 0.05)))
    kept, fresh = vs.insert(second)
    np.testing.assert_array_equal(second[kept].astype(np.float32), voxel_downsample(second, 0.05))
    held = np.isin(voxel_keys(second[kept], 0.05), voxel_keys(first, 0.05))
    np.testing.assert_array_equal(fresh, ~held)  # new voxels only, each once
    all_keys = np.unique(voxel_keys(np.r_[first, second], 0.05))
    assert len(vs) == len(all_keys)
    np.testing.assert_array_equal(np.sort(voxel_keys(vs.points(), 0.05)), all_keys)  # voxel centres, one per voxel
    again = VoxelSet.from_state(pickle.loads(pickle.dumps(vs.state())))  # a checkpoint holds the same voxels
    assert len(again) == len(vs) and not again.insert(np.r_[first, second])[1].any()
    shifted = second + 7.0  # far from both: every voxel new, in both copies alike
    np.testing.assert_array_equal(again.insert(shifted)[1], vs.insert(shifted)[1])
    assert len(again) == len(vs) == len(all_keys) + len(np.unique(voxel_keys(shifted, 0.05)))



def test_voxel_set_index_of_recent_blocks_merges_without_changing_anything():
    """A set whose index of recent blocks merges into the main one every few blocks answers every insert (first points,
    fresh flags, slots, hits) exactly as one whose recent index never merges, over new blocks, revisits, second passes
    after a gap (rows moved in either index) and a checkpoint."""
    rng = np.random.default_rng(21)
    often, never = VoxelSet(0.02, revisit_s=30.0), VoxelSet(0.02, revisit_s=30.0)
    often.RECENT_BLOCKS, never.RECENT_BLOCKS = 4, 1 << 30
    centres = rng.uniform(-3.0, 3.0, (40, 3))
    second_pass = 0
    for step in range(120):
        stamp = float(step) if step < 60 else 100.0 + step  # a 40 s gap: the blocks seen again start a second pass
        batch = (centres[rng.integers(0, 40, 3)][:, None, :] + rng.normal(0.0, 0.15, (3, 400, 3))).reshape(-1, 3)
        a, b = often.insert(batch, stamp, with_slots=True), never.insert(batch, stamp, with_slots=True)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(often.hits(a[2]), never.hits(b[2]))
        second_pass += int(a[1].sum()) if step == 60 else 0
        if step == 90:  # a checkpoint: the restored set has one sorted index, and goes on merging
            often = VoxelSet.from_state(pickle.loads(pickle.dumps(often.state())), revisit_s=30.0)
            often.RECENT_BLOCKS = 4
            every_slot = np.arange(often._n_blocks * VoxelSet.SLOTS_PER_ROW)
            often.set_hits(every_slot, never.hits(every_slot))  # its counts put back, as a pipeline's restore does
    assert second_pass > 0 and len(often) == len(never) and often._n_blocks == never._n_blocks
    assert len(often._recent_keys) < len(often._block_keys) and len(never._block_keys) == 0  # merged / never merged

def test_voxel_set_blocks_meet_at_negative_coordinates():
    """Voxels on both sides of 0 and of block edges (16 cm) fall in different blocks and are all kept apart."""
    grid = np.stack(np.meshgrid(*[np.arange(-0.2, 0.2, 0.02) + 0.01] * 3, indexing="ij"), -1).reshape(-1, 3)
    vs = VoxelSet(0.02)
    kept, fresh = vs.insert(grid)
    assert len(kept) == fresh.sum() == len(grid) == len(vs)
    centres = vs.points()
    rows = lambda a: a[np.lexsort(np.floor(a / 0.02).T)]  # noqa: E731  (the grid points are voxel centres)
    np.testing.assert_allclose(rows(centres), rows(grid), atol=1e-6)


def test_graph_mode_map_clouds_follow_the_area_not_the_time_standing_still():
    """A vehicle standing still for 3 s (30 sweeps with fresh 1 cm range noise) must not keep 30 copies of the scene
    for the final map rebuild: only voxels not yet mapped are kept, so the clouds saturate."""
    from frontend_support import events, simulate_drive

    from slam.pipeline import Pipeline
    from treeslam.config import load_config

    drive = simulate_drive(duration=3.0, speed=0.0, yaw_rate=0.0)
    pipeline = Pipeline(load_config(overrides={"slam": {"mode": "graph"}}))
    kept = []
    for kind, t, msg in events(drive):
        pipeline.handle(kind, t, msg)
        if kind == "scan":
            kept.append(sum(len(c) for _, c in pipeline._clouds))
    assert pipeline.stats()["registered"] == len(drive.scans) == 30
    first, total = kept[0], kept[-1]
    assert total < 6 * first, (first, total)  # one full copy per sweep would be 30x
    # saturating, not linear: the noise still finds a few new voxels, but the last second adds a fraction of the first
    assert kept[-1] - kept[-11] < 0.3 * (kept[9] - kept[0] + first), kept


def _in_blocks_of(points: np.ndarray, reference: np.ndarray, voxel: float) -> np.ndarray:
    """The points (N,3) that fall in a ``VoxelSet`` block (8 voxels a side) holding a reference point."""
    block = lambda p: voxel_keys((np.floor(p / voxel).astype(np.int64) >> 3).astype(float), 1.0)  # noqa: E731
    return points[np.isin(block(points), block(reference))]


def test_voxel_set_maps_each_block_afresh_on_a_new_pass_and_two_passes_at_most():
    """revisit_s = 30 s: a scene in view every second stays in its pass for 200 s (nothing new after the first insert),
    a revisit after a 40 s gap is all new again (every voxel once), a third pass adds nothing; other points in the
    blocks of a pass only add their own voxels; a checkpoint resumes the same passes; an old state loads as seen once."""
    rng = np.random.default_rng(5)
    scene = rng.uniform(0.0, 1.0, size=(4000, 3))
    n_voxels = len(np.unique(voxel_keys(scene, 0.02)))
    vs = VoxelSet(0.02, revisit_s=30.0)
    kept, fresh = vs.insert(scene, 0.0)
    assert fresh.all() and len(kept) == n_voxels == len(vs)
    assert sum(int(vs.insert(scene, float(t))[1].sum()) for t in range(1, 201)) == 0
    more = _in_blocks_of(rng.uniform(0.0, 1.0, size=(4000, 3)), scene, 0.02)  # the same blocks: only voxels not held yet
    kept, fresh = vs.insert(more, 200.5)
    np.testing.assert_array_equal(fresh, ~np.isin(voxel_keys(more[kept], 0.02), voxel_keys(scene, 0.02)))
    held = len(vs)
    again = VoxelSet.from_state(pickle.loads(pickle.dumps(vs.state())), revisit_s=30.0)
    assert len(again) == held and not again.insert(scene, 201.0)[1].any()
    kept, fresh = vs.insert(scene, 240.0)  # 39.5 s without a look: a second pass, its own full sampling
    assert fresh.all() and len(kept) == n_voxels == len(vs) < held  # the blocks hold this pass's voxels only
    assert not vs.insert(scene, 241.0)[1].any()
    assert not vs.insert(more, 300.0)[1].any()  # a third pass: the blocks are closed
    other = scene + 5.0  # never seen: new at any time
    assert vs.insert(other, 301.0)[1].all() and not vs.insert(other, 302.0)[1].any()
    old = VoxelSet(0.02)  # a checkpoint of a set without passes: each block seen once, long ago
    old.insert(scene)
    state = {k: v for k, v in old.state().items() if k not in ("seen_at", "passes")}
    resumed = VoxelSet.from_state(state, revisit_s=30.0)
    assert resumed.insert(scene, 10.0)[1].all() and not resumed.insert(scene, 50.0)[1].any()


def test_graph_map_keeps_both_passes_of_a_stem_after_the_pose_correction():
    """Two passes over a 15 cm stem 120 s apart; the front end is 1 cm off on the second (its voxels mostly the first
    pass's). The map rebuilt with the true poses holds every voxel of both passes, all on the true stem surface; 60 s
    standing still adds nothing, and a third pass adds nothing (two passes per block at most)."""
    from slam.pipeline import Pipeline
    from treeslam.config import load_config
    from treeslam.geometry import transform_points

    rng = np.random.default_rng(7)

    def stem(n):  # points on a vertical cylinder of radius 0.15 m at the world origin
        a, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.5, 2.0, n)
        return np.c_[0.15 * np.cos(a), 0.15 * np.sin(a), z]

    def pose(x, y):
        T = np.eye(4)
        T[:2, 3] = x, y
        return T

    # the map stage in this process (``_map_scan``), not in the graph back end's (``slam.graph.own_process``)
    pipeline = Pipeline(load_config(overrides={"slam": {"mode": "graph", "map_revisit_s": 30.0, "graph": {"own_process": False}}}))
    true_pose = pose(-5.0, 0.0)
    to_base = np.linalg.inv(true_pose)
    passes = [(0.0, pose(-5.0, 0.0), stem(8000)), (120.0, pose(-5.0, 0.01), stem(8000))]  # (stamp, front-end pose, world points)
    for stamp, front, world in passes:
        pipeline._map_scan(stamp, front, transform_points(to_base, world).astype(np.float32))
    placed = [transform_points(front, transform_points(to_base, world).astype(np.float32).astype(np.float64))
              for _, front, world in passes]  # as the map stage places the float32 base-frame sweep
    voxels = [len(np.unique(voxel_keys(p, 0.02))) for p in placed]
    shared = np.isin(np.unique(voxel_keys(placed[1], 0.02)), voxel_keys(placed[0], 0.02)).mean()
    assert shared > 0.5  # one coverage map for the whole drive would drop more than half of the second pass
    assert [len(c) for _, c in pipeline._clouds] == voxels  # each pass keeps one point per voxel of its own
    rebuilt = pipeline.map_points({0.0: true_pose, 120.0: true_pose})
    np.testing.assert_allclose(np.linalg.norm(rebuilt[:, :2], axis=1), 0.15, atol=1e-4)  # on the true surface
    assert len(rebuilt) == sum(voxels)
    sweep = transform_points(to_base, passes[1][2]).astype(np.float32)
    for t in np.arange(120.5, 181.0, 0.5):  # 60 s standing still (> revisit_s): the same sweep adds nothing
        pipeline._map_scan(float(t), passes[1][1], sweep)
    third = transform_points(to_base, stem(8000)).astype(np.float32)  # a third pass: new voxels in the same blocks
    third_placed = transform_points(passes[1][1], third.astype(np.float64))
    third = third[np.isin(voxel_keys(third_placed, 0.02), voxel_keys(_in_blocks_of(third_placed, placed[1], 0.02), 0.02))]
    pipeline._map_scan(300.0, passes[1][1], third)
    assert len(pipeline._clouds) == 2 and sum(len(c) for _, c in pipeline._clouds) == sum(voxels)


def _voxel_counts(points: np.ndarray, voxel: float) -> dict:
    keys, counts = np.unique(voxel_keys(points, voxel), return_counts=True)
    return dict(zip(keys.tolist(), counts.tolist()))


def test_voxel_map_counts_every_point_of_every_voxel_across_inserts_and_merges():
    """Each kept point's hit count is the number of inserted points in its voxel (queued, merged and cropped tiles)."""
    rng = np.random.default_rng(3)
    vm = VoxelMap(0.05, merge_every_points=500)
    scans = [rng.normal(0, 0.4, (3000, 3)).astype(np.float32) for _ in range(6)]
    for scan in scans:
        vm.insert(scan)
    expected = _voxel_counts(np.concatenate(scans), 0.05)
    points, hits = vm.points(), vm.hits()
    assert len(hits) == len(points) == len(expected) and hits.min() >= 1
    assert [expected[k] for k in voxel_keys(points, 0.05).tolist()] == hits.tolist()
    vm.crop(np.zeros(3), 0.5)
    points, hits = vm.points(), vm.hits()
    assert [expected[k] for k in voxel_keys(points, 0.05).tolist()] == hits.tolist()


def test_voxel_set_counts_hits_per_pass_of_a_block():
    """A voxel's hits are the points of its block's pass: a second pass counts apart and keeps the first pass's count;
    a closed block (a third pass) counts nothing."""
    vs = VoxelSet(0.02, revisit_s=30.0)
    rng = np.random.default_rng(5)
    patch = rng.uniform(0.0, 0.16, (400, 3))  # inside one 16 cm block
    first, fresh, slots = vs.insert(patch, 0.0, with_slots=True)
    assert fresh.all()
    counts = _voxel_counts(patch, 0.02)
    np.testing.assert_array_equal(vs.hits(slots), [counts[k] for k in voxel_keys(patch[first], 0.02).tolist()])
    vs.insert(patch, 1.0)  # the same pass: every voxel counted twice
    np.testing.assert_array_equal(vs.hits(slots), 2 * vs.hits(slots) // 2)
    assert (vs.hits(slots) == [2 * counts[k] for k in voxel_keys(patch[first], 0.02).tolist()]).all()
    again, fresh2, slots2 = vs.insert(patch[:100], 100.0, with_slots=True)  # a new pass: new slots, fresh counts
    assert fresh2.all() and not np.isin(slots2, slots).any()
    assert (vs.hits(slots2) == [_voxel_counts(patch[:100], 0.02)[k] for k in voxel_keys(patch[:100][again], 0.02).tolist()]).all()
    assert (vs.hits(slots) == [2 * counts[k] for k in voxel_keys(patch[first], 0.02).tolist()]).all()  # kept
    before = vs.hits(slots2).copy()
    _, fresh3, slots3 = vs.insert(patch, 200.0, with_slots=True)  # a third pass: the block is closed
    assert not fresh3.any()
    np.testing.assert_array_equal(vs.hits(slots2), before)
    resumed = VoxelSet.from_state(pickle.loads(pickle.dumps(vs.state())), revisit_s=30.0)
    assert len(resumed) == len(vs) and np.array_equal(np.sort(resumed.points(), axis=0), np.sort(vs.points(), axis=0))


def _stem_sweeps(radius: float, rng, n_scans: int = 200, path_y: float = -2.0, sigma: float = 0.02) -> list:
    """Sweeps (world = base frame) of a vertical stem at the origin from a path at ``path_y`` (m): returns on the half
    the viewer sees, 1.0-1.6 m up, with Gaussian range noise ``sigma`` (m) along each ray, density falling with range^2."""
    sweeps = []
    for k in range(n_scans):
        view = np.array([-10.0 + 20.0 * k / n_scans, path_y, 0.8])
        dist = np.hypot(view[0], view[1])
        n = int(1600 / dist**2) + 5
        angle = np.arctan2(view[1], view[0]) + rng.uniform(-1, 1, n) * np.arccos(radius / dist)
        surface = np.c_[radius * np.cos(angle), radius * np.sin(angle), rng.uniform(1.0, 1.6, n)]
        ray = (surface - view) / np.linalg.norm(surface - view, axis=1, keepdims=True)
        sweeps.append((surface + ray * rng.normal(0.0, sigma, n)[:, None]).astype(np.float32))
    return sweeps


@pytest.mark.parametrize("mode", ["graph", "icp"])
def test_hit_counts_remove_the_thinned_maps_dbh_bias(mode):
    """A 10 cm stem passed at 2 m, 200 sweeps with 2 cm range noise, through the map stage: the 2 cm map keeps one point
    per voxel of the noise shell, whose outer half holds more voxels, so its unweighted DBH comes out over 1 cm large
    (the raw returns: within 0.3 cm); weighted by the voxels' hits it is within 0.5 cm."""
    from dbh.estimate import TreeBox, estimate_trees
    from dbh.ground import GroundModel
    from slam.pipeline import Pipeline
    from treeslam.config import load_config

    rng = np.random.default_rng(11)
    ground, box = GroundModel.flat_ground(0.0), [TreeBox(0, -0.5, -0.5, -0.5, 0.5, 0.5, 3.0)]
    errors = {"raw": [], "unweighted": [], "weighted": []}
    for _ in range(3):
        sweeps = _stem_sweeps(0.05, rng)
        pipeline = Pipeline(load_config(overrides={"slam": {"mode": mode, "graph": {"own_process": False}}}))  # ``_map_scan`` here
        for i, sweep in enumerate(sweeps):
            pipeline._map_scan(0.1 * i, np.eye(4), sweep)
        poses = {0.1 * i: np.eye(4) for i in range(len(sweeps))}
        points, hits = pipeline.map_points(poses), pipeline.map_hits(poses)
        assert len(hits) == len(points) and hits.sum() == sum(len(s) for s in sweeps)  # every return counted once
        for name, cloud, weights in (("raw", np.concatenate(sweeps), None), ("unweighted", points, None),
                                     ("weighted", points, hits)):
            errors[name].append(estimate_trees(cloud, box, ground, pipeline.config.dbh, weights=weights)[0].dbh_m - 0.10)
    bias = {k: 100 * float(np.mean(v)) for k, v in errors.items()}  # cm
    assert abs(bias["raw"]) < 0.3 and bias["unweighted"] > 1.0 and abs(bias["weighted"]) < 0.5, bias
