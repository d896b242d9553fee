"""The graph evaluation bench's stem-doubling measures: axes fitted on each pass, and a known doubling found again;
the pose measure cancels the one-sided fits' bias."""

import numpy as np
import pytest

import sim  # noqa: F401  (sim before treeslam.config)
from conftest import load_bench_script


@pytest.fixture(scope="module")
def graph_eval():
    return load_bench_script("graph_eval")


def _two_passes(seed: int = 3, arc_deg: float = 200.0, noise_m: float = 0.007, views=(0.0, np.pi)):
    """A 24 m plot of 20 stems seen on two passes, each from its side of ``views`` (radians; default opposite sides),
    over ``arc_deg`` arcs with ``noise_m`` radial noise (default 200 degrees, 7 mm), with ground."""
    from dbh.synthetic import boxes_for, make_forest, stem_points, terrain_height

    slope, bumps = 0.05, 0.1
    _, trees = make_forest(n_trees=20, size_m=24.0, seed=seed, slope=slope, bumps=bumps, n_shrubs=0, branches_per_tree=0)
    rng = np.random.default_rng(seed)
    gxy = rng.uniform(0, 24.0, (60000, 2))
    ground = np.column_stack([gxy, terrain_height(gxy, slope, bumps) + rng.normal(0, 0.01, len(gxy))])
    passes = []
    for view in views:
        stems = [stem_points(rng, np.array([t.x, t.y, t.z_ground - 0.2]), t.dbh_m, t.lean_deg, t.lean_azimuth, 4000,
                             arc_deg, noise_m, (0.0, 3.5), view_azimuth=view) for t in trees]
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


def test_joint_fit_recovers_two_arcs_of_one_stem(graph_eval):
    """20 leaning, tapered stems (5 mm/m), each seen on two passes of 1500 points over 150 degree arcs 60 degrees
    apart (15 mm radial noise, and 10 % of each pass branch points 8-20 cm outside the bark), the last pass's axis
    2 cm off; started 1.5 cm off in centre, untilted and +1 cm in radius: the two passes' axis difference within 3 mm
    median (6 mm for 90 %) of the truth, the one radius within 2 mm median, the branch points dropped. On 90 degree
    arcs of 150 points, which hold a centre to a few cm only, a fit that slid away (by 10 cm or more) is not ``ok``
    and the ``ok`` ones are within 5 cm."""
    rng = np.random.default_rng(11)
    B, M = 20, 3000
    radius = rng.uniform(0.06, 0.2, B)
    centers = rng.uniform(-5, 5, (B, 1, 2)) + np.array([[[0.0, 0.0], [0.02, 0.0]]])
    tilts = rng.normal(0.0, 0.03, (B, 1, 2)).repeat(2, axis=1)
    side = (np.arange(M) >= M // 2).astype(np.int64)[None].repeat(B, axis=0)
    dz = rng.uniform(-0.5, 0.5, (B, M))
    phi = np.radians(np.where(side == 0, 0.0, 60.0) + rng.uniform(-75, 75, (B, M)))
    r = radius[:, None] - 0.005 * dz + rng.normal(0.0, 0.015, (B, M))
    branch = rng.random((B, M)) < 0.1
    r = np.where(branch, r + rng.uniform(0.08, 0.2, (B, M)), r)
    axis_at = centers[np.arange(B)[:, None], side] + tilts[np.arange(B)[:, None], side] * dz[..., None]
    xy = axis_at + r[..., None] * np.stack([np.cos(phi), np.sin(phi)], -1)
    start = centers + rng.normal(0.0, 0.015 / np.sqrt(2), (B, 2, 2))
    fit = graph_eval.fit_joint_axes(xy, dz, side, np.ones((B, M), bool), start, np.zeros((B, 2, 2)), radius + 0.01)
    assert fit.ok.all()
    error = np.linalg.norm((fit.centers[:, 1] - fit.centers[:, 0]) - (centers[:, 1] - centers[:, 0]), axis=1)
    assert np.median(error) < 0.003 and np.percentile(error, 90) < 0.006
    assert np.median(np.abs(fit.radius - radius)) < 0.002
    bark = np.stack([(~branch & (side == k)).sum(axis=1) for k in (0, 1)], axis=1)
    assert np.all(fit.inliers <= bark + 10) and np.all(fit.inliers >= 0.95 * bark)
    # arcs too narrow to hold a centre well (90 degrees, 40 apart, 150 points each): a fit that slid away is not ok
    few = np.concatenate([np.flatnonzero(side[0] == k)[:150] for k in (0, 1)])
    phi = np.radians(np.where(side == 0, 0.0, 40.0) + rng.uniform(-45, 45, (B, M)))[:, few]
    narrow = axis_at[:, few] + r[:, few, None] * np.stack([np.cos(phi), np.sin(phi)], -1)
    fit = graph_eval.fit_joint_axes(narrow, dz[:, few], side[:, few], np.ones((B, len(few)), bool), start,
                                    np.zeros((B, 2, 2)), radius + 0.01)
    error = np.linalg.norm((fit.centers[:, 1] - fit.centers[:, 0]) - (centers[:, 1] - centers[:, 0]), axis=1)
    assert (error > 0.1).any() and not fit.ok[error > 0.1].any() and np.all(error[fit.ok] < 0.05)


@pytest.mark.parametrize("shift_m", [0.0, 0.03])
def test_joint_doubling_holds_one_sided_arcs_where_the_independent_fits_do_not(graph_eval, shift_m):
    """Two passes of 20 stems over 120 degree arcs about 57 degrees apart (15 mm noise), the last pass moved 0 or 3 cm:
    the issue's measure with the two passes' axes fitted jointly (one radius per stem) finds the shift within 5 mm
    median (2.5 mm shifted, its error at 0 being the norm of a 2D scatter) and 1 cm for 90 % of the trees, and its
    median error is at most a third of the independent fits' on the same passes."""
    from dbh.ground import build_dtm
    from treeslam.config import load_config

    config = load_config()
    passes, trees, truth_xy, boxes = _two_passes(arc_deg=120.0, noise_m=0.015, views=(0.0, 1.0))
    offset = shift_m * np.array([1.0, 0.5, 0.0]) / np.hypot(1.0, 0.5)
    placed = graph_eval.pass_clouds_of({0.0: passes[0], 1.0: passes[1]}, np.array([0.0, 1.0]), np.stack([np.eye(4)] * 2),
                                       config.slam.map_voxel, np.eye(4), pass_fraction=0.5, shift_last=offset)
    ground = build_dtm(np.concatenate([placed[0][0], placed[1][0]]), config.dbh.ground)
    fits = graph_eval.pass_fits(placed, ground, boxes, config)
    independent, _ = graph_eval.fitted_doubling(placed, ground, boxes, truth_xy, config, fits=fits)
    joint, which = graph_eval.joint_doubling(placed, ground, boxes, truth_xy, config, fits=fits)
    assert len(joint) == len(independent) >= 0.75 * len(trees)
    assert len(set(which.tolist())) == len(which)
    error = np.abs(joint - shift_m)
    assert np.median(error) < (0.0025 if shift_m else 0.005)
    assert np.percentile(error, 90) < 0.01
    assert np.median(error) < np.median(np.abs(independent - shift_m)) / 3.0

@pytest.mark.parametrize("shift_m", [0.0, 0.03])
def test_given_radius_doubling_holds_one_sided_arcs_where_the_free_radius_fits_do_not(graph_eval, shift_m):
    """The joint test's passes (20 stems, 120 degree arcs about 57 degrees apart, 15 mm noise), the last pass moved 0
    or 3 cm, each pass's axes fitted alone with each stem's radius given 2 mm too large (a map DBH's error): the
    doubling is found within 4 mm median (2 mm shifted; the radius' error moves a one-sided arc's centre along its
    view) and 6 mm for 90 % of the trees, at most a third of the free-radius fits' median error on the same passes
    (17 / 5 mm), on the trees both score. (A radius 1 cm off gives a median 11.5 mm error unshifted.)"""
    from dbh.ground import build_dtm
    from treeslam.config import load_config

    config = load_config()
    passes, trees, truth_xy, boxes = _two_passes(arc_deg=120.0, noise_m=0.015, views=(0.0, 1.0))
    offset = shift_m * np.array([1.0, 0.5, 0.0]) / np.hypot(1.0, 0.5)
    placed = graph_eval.pass_clouds_of({0.0: passes[0], 1.0: passes[1]}, np.array([0.0, 1.0]), np.stack([np.eye(4)] * 2),
                                       None, np.eye(4), pass_fraction=0.5, shift_last=offset)
    ground = build_dtm(np.concatenate([placed[0][0], placed[1][0]]), config.dbh.ground)
    fits = graph_eval.pass_fits(placed, ground, boxes, config)
    radii = {t.tree_id: t.dbh_m / 2.0 + 0.002 for t in trees}
    free, free_trees = graph_eval.fitted_doubling(placed, ground, boxes, truth_xy, config, fits=fits)
    given, which = graph_eval.given_radius_doubling(placed, ground, boxes, truth_xy, config, fits, radii)
    assert len(given) >= 0.75 * len(trees) and len(set(which.tolist())) == len(which)
    error = np.abs(given - shift_m)
    assert np.median(error) < (0.002 if shift_m else 0.004)
    assert np.percentile(error, 90) < 0.006
    common = np.isin(free_trees, which)
    assert np.median(error) < np.median(np.abs(free[common] - shift_m)) / 3.0
    # a tree without a radius is not scored: the measure needs the map's DBH
    fewer, _ = graph_eval.given_radius_doubling(placed, ground, boxes, truth_xy, config, fits,
                                                {k: r for k, r in radii.items() if k != trees[0].tree_id})
    assert len(fewer) == len(given) - int(0 in which.tolist())


def test_map_radii_are_keyed_by_box_where_the_trees_take_landmark_ids(graph_eval):
    """The map DBH's radii that ``given_radius_doubling`` takes are keyed by the box (what the pass fits use), also
    when the map's trees take their landmarks' ids (graph mode): each within 1 cm of its stem's true radius."""
    from types import SimpleNamespace

    from dbh.ground import build_dtm
    from slam.types import TreeRecord
    from treeslam.config import load_config

    config = load_config()
    passes, trees, truth_xy, boxes = _two_passes()
    points = np.concatenate(passes)
    ground = build_dtm(points, config.dbh.ground)
    landmarks = [TreeRecord(1000 + t.tree_id, float(x), float(y), 0.0, t.dbh_m, 0.01, "ok")
                 for t, (x, y) in zip(trees, truth_xy)]
    sim = SimpleNamespace(forest=SimpleNamespace(trees=[SimpleNamespace(x_bh=x, y_bh=y, dbh_m=t.dbh_m)
                                                        for t, (x, y) in zip(trees, truth_xy)]))
    truth_poses = np.tile(np.eye(4), (2, 1, 1))
    truth_poses[:, :2, 3] = [[12.0, 12.0], [12.5, 12.0]]
    evaluation, radii = graph_eval.scored_map_and_radii(points, config, sim, truth_poses, landmarks, ground, boxes)
    assert set(radii) <= {b.tree_id for b in boxes} and len(radii) >= 0.9 * len(boxes)
    true_radius = {t.tree_id: t.dbh_m / 2.0 for t in trees}
    assert max(abs(r - true_radius[k]) for k, r in radii.items()) < 0.01
    assert evaluation.summary()["recall"] >= 0.9


def test_a_cache_of_the_other_trajectory_is_refused(graph_eval, tmp_path):
    """``--trajectory exhaustive`` with a cache recorded on the loop (or the reverse) must not replay the wrong run."""
    import pickle

    from sim.run import make_config

    cache = tmp_path / "young.pkl"
    with open(cache, "wb") as fh:
        pickle.dump((make_config(site="young", trajectory="loop", duration_s=1.0), [], [], 0.0, []), fh)
    with pytest.raises(ValueError, match="holds a loop run, not exhaustive"):
        graph_eval.load_or_record("young", 1.0, 1, 1.0, str(cache), trajectory="exhaustive")
