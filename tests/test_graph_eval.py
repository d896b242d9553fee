"""The graph evaluation bench's stem-doubling measures: axes fitted on each pass, and a known doubling found again;
the pose measure cancels the one-sided fits' bias."""

import numpy as np
import pytest

import sim  # noqa: F401  (sim before treeslam.config)
from conftest import load_bench_script


@pytest.fixture(scope="module")
def graph_eval():
    return load_bench_script("graph_eval")


def _two_passes(seed: int = 3):
    """A 24 m plot of 20 stems seen from opposite sides on two passes (200 degree arcs, 7 mm noise), with ground."""
    from dbh.synthetic import boxes_for, make_forest, stem_points, terrain_height

    slope, bumps = 0.05, 0.1
    _, trees = make_forest(n_trees=20, size_m=24.0, seed=seed, slope=slope, bumps=bumps, n_shrubs=0, branches_per_tree=0)
    rng = np.random.default_rng(seed)
    gxy = rng.uniform(0, 24.0, (60000, 2))
    ground = np.column_stack([gxy, terrain_height(gxy, slope, bumps) + rng.normal(0, 0.01, len(gxy))])
    passes = []
    for view in (0.0, np.pi):
        stems = [stem_points(rng, np.array([t.x, t.y, t.z_ground - 0.2]), t.dbh_m, t.lean_deg, t.lean_azimuth, 4000,
                             200.0, 0.007, (0.0, 3.5), view_azimuth=view) for t in trees]
        passes.append(np.concatenate([ground[len(passes)::2]] + stems).astype(np.float32))
    truth_xy = []
    for t in trees:  # the stem axis at breast height
        lean = np.radians(t.lean_deg)
        shift = (1.3 + 0.2) * np.tan(lean)
        truth_xy.append([t.x + shift * np.cos(t.lean_azimuth), t.y + shift * np.sin(t.lean_azimuth)])
    return passes, trees, np.array(truth_xy), boxes_for(trees, half_width_m=0.3, slope=slope, bumps=bumps)


@pytest.mark.parametrize("shift_m", [0.0, 0.03])
def test_fitted_doubling_finds_a_known_shift_of_the_last_pass(graph_eval, shift_m):
    """Two passes of the same stems (as two scans with identity poses): the doubling measured on them is below
    5 mm unshifted, and 3 cm within 5 mm when the last pass is moved 3 cm (along x+y/2)."""
    from dbh.ground import build_dtm
    from treeslam.config import load_config

    config = load_config()
    passes, trees, truth_xy, boxes = _two_passes()
    clouds = {0.0: passes[0], 1.0: passes[1]}
    stamps = np.array([0.0, 1.0])
    poses = np.stack([np.eye(4), np.eye(4)])
    offset = shift_m * np.array([1.0, 0.5, 0.0]) / np.hypot(1.0, 0.5)
    placed = graph_eval.pass_clouds_of(clouds, stamps, poses, config.slam.map_voxel, np.eye(4), pass_fraction=0.5,
                                       shift_last=offset)
    ground = build_dtm(np.concatenate([placed[0][0], placed[1][0]]), config.dbh.ground)
    doubling, which = graph_eval.fitted_doubling(placed, ground, boxes, truth_xy, config)
    assert len(doubling) >= 0.9 * len(trees)
    assert len(set(which.tolist())) == len(which)
    assert abs(np.median(doubling) - shift_m) < 0.005
    assert np.percentile(np.abs(doubling - shift_m), 90) < 0.01


@pytest.mark.parametrize("shift_m", [0.0, 0.03])
def test_pose_doubling_cancels_the_one_sided_fits_and_finds_a_known_shift(graph_eval, shift_m):
    """The two one-sided passes as four scans each, placed with 'variant' poses: all scans moved 4 cm and turned
    0.1 deg about the plot's centre (no doubling), each scan jittered by 1 mm about its pass's mean (a smeared
    pass), and the last pass's scans moved a further 3 cm (a doubling), against the true (identity) poses. The measure is below 2 mm unshifted,
    where the issue's fitted measure keeps the one-sided fits' floor, and 3 cm within 3 mm shifted; its fit-free
    form (the mean shift of the same slice points) within 1 mm of the shift for 90 % of the trees."""
    from dbh.ground import build_dtm
    from treeslam.config import load_config

    config = load_config()
    passes, trees, truth_xy, boxes = _two_passes()
    rng = np.random.default_rng(5)
    clouds = {}
    for k, cloud in enumerate(passes):
        for j, part in enumerate(np.array_split(cloud[rng.permutation(len(cloud))], 4)):
            clouds[float(4 * k + j)] = part
    stamps = np.array(sorted(clouds))
    yaw, centre = np.radians(0.1), np.array([12.0, 12.0, 0.0])
    common = np.eye(4)
    common[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    common[:3, 3] = np.array([0.04, -0.02, 0.0]) + centre - common[:3, :3] @ centre
    poses = np.stack([common] * len(stamps))
    jitter = rng.normal(0.0, 0.001, (2, 4, 3))
    poses[:, :3, 3] += (jitter - jitter.mean(axis=1, keepdims=True)).reshape(-1, 3)  # each pass's mean unmoved
    poses[4:, :3, 3] += shift_m * np.array([1.0, 0.5, 0.0]) / np.hypot(1.0, 0.5)
    placed, truth = graph_eval.paired_pass_clouds(clouds, stamps, poses, np.stack([np.eye(4)] * len(stamps)),
                                                  config.slam.map_voxel, np.eye(4), pass_fraction=0.5)
    ground = build_dtm(np.concatenate([placed[0][0], placed[1][0]]), config.dbh.ground)
    doubling, which = graph_eval.pose_doubling(placed, truth, ground, boxes, truth_xy, config)
    assert len(doubling) >= 0.9 * len(trees)
    assert len(set(which.tolist())) == len(which)
    assert abs(np.median(doubling) - shift_m) < (0.003 if shift_m else 0.002)
    assert np.percentile(np.abs(doubling - shift_m), 90) < 0.005
    shifted, _ = graph_eval.shift_doubling(placed, truth, ground, boxes, truth_xy, config)  # its fit-free form
    assert len(shifted) == len(trees)
    assert np.percentile(np.abs(shifted - shift_m), 90) < 0.001
    if shift_m == 0.0:  # the issue's measure on the same passes: the one-sided fits' floor
        raw, _ = graph_eval.fitted_doubling(placed, ground, boxes, truth_xy, config)
        assert np.median(raw) > 2 * np.median(doubling) + 0.001


def test_a_cache_of_the_other_trajectory_is_refused(graph_eval, tmp_path):
    """``--trajectory exhaustive`` with a cache recorded on the loop (or the reverse) must not replay the wrong run."""
    import pickle

    from sim.run import make_config

    cache = tmp_path / "young.pkl"
    with open(cache, "wb") as fh:
        pickle.dump((make_config(site="young", trajectory="loop", duration_s=1.0), [], [], 0.0, []), fh)
    with pytest.raises(ValueError, match="holds a loop run, not exhaustive"):
        graph_eval.load_or_record("young", 1.0, 1, 1.0, str(cache), trajectory="exhaustive")
