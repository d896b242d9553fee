"""Ground model and per-tree DBH on synthetic plots with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from dbh.config import DbhConfig
from dbh.estimate import TreeBox, estimate_trees, fit_slices, select_slices
from dbh.ground import GroundModel, build_dtm
from dbh.synthetic import boxes_for, make_forest, stem_points, terrain_height
from treeslam.errors import ConfigError, InputError


@pytest.fixture(scope="module")
def forest():
    points, trees = make_forest(n_trees=40, size_m=30.0, seed=7, slope=0.3, bumps=0.3, n_shrubs=30)
    return points, trees, build_dtm(points)


def test_defaults_are_the_papers_best_method():
    cfg = DbhConfig()
    assert (cfg.axis, cfg.cylinder, cfg.voting, cfg.circle) == ("A_N", "C_NLS", "V_median", "hyper")
    assert (cfg.slice_thickness_m, cfg.n_cyls, cfg.ransac_eps_m, cfg.q) == (0.60, 5, 0.02, 20)


def test_unknown_methods_and_bad_values_are_rejected():
    with pytest.raises(ValidationError):
        DbhConfig(axis="A_PCA")
    with pytest.raises(ValidationError):
        DbhConfig(voting="V_mode")
    with pytest.raises(ValidationError):
        DbhConfig(slice_thickness_m=0.0)
    from treeslam.config import load_config

    with pytest.raises(ConfigError, match="dbh.cylinder"):
        load_config(overrides={"dbh": {"cylinder": "C_RANSAC"}})


def test_dtm_follows_a_30_percent_slope_under_shrubs(forest):
    points, trees, ground = forest
    xy = np.array([[t.x, t.y] for t in trees])
    error = ground.height_at(xy) - terrain_height(xy, 0.3, 0.3)
    assert np.sqrt(np.mean(error**2)) < 0.12
    assert np.abs(error).max() < 0.25
    assert ground.covers(xy).all()
    assert not ground.covers(np.array([[500.0, 500.0]]))[0]
    with pytest.raises(InputError):
        build_dtm(np.zeros((0, 3)))


def test_dtm_ignores_a_hedge_of_shrubs_and_low_noise(rng):
    xy = rng.uniform(0, 20, (40000, 2))
    ground = np.column_stack([xy, 0.05 * xy[:, 0]])
    hedge_xy = rng.uniform([8, 0], [10, 20], (20000, 2))
    hedge = np.column_stack([hedge_xy, 0.05 * hedge_xy[:, 0] + rng.uniform(0.3, 1.5, 20000)])
    low = np.column_stack([rng.uniform(0, 20, (5, 2)), np.full(5, -3.0)])
    dtm = build_dtm(np.concatenate([ground, hedge, low]))
    q = rng.uniform(1, 19, (500, 2))
    assert np.abs(dtm.height_at(q) - 0.05 * q[:, 0]).max() < 0.1


def test_default_method_recovers_dbh_and_an_honest_sigma(forest):
    points, trees, ground = forest
    # the synthetic stems are exact (tapered) cylinders: no out-of-roundness for the shape term to cover
    results = estimate_trees(points, boxes_for(trees, slope=0.3), ground, DbhConfig(out_of_roundness=0.0))
    assert [r.tree_id for r in results] == [t.tree_id for t in trees]
    assert all(r.status == "ok" for r in results)
    errors = np.array([r.dbh_m - t.dbh_m for r, t in zip(results, trees)])
    sigmas = np.array([r.dbh_sigma_m for r in results])
    assert np.sqrt(np.mean(errors**2)) < 0.005
    assert abs(errors.mean()) < 0.003
    # about 68 % of the true errors within one sigma (wide band: 40 trees)
    assert 0.5 < np.mean(np.abs(errors) < sigmas) < 0.95
    for r, t in zip(results, trees):
        assert len(r.cylinder_diameters_m) == 5
        assert abs(r.z_ground - t.z_ground) < 0.25
        lean = np.radians(t.lean_deg)
        bh_x = t.x + (1.3 + 0.2) * np.tan(lean) * np.cos(t.lean_azimuth)
        bh_y = t.y + (1.3 + 0.2) * np.tan(lean) * np.sin(t.lean_azimuth)
        assert np.hypot(r.x - bh_x, r.y - bh_y) < 0.05


@pytest.mark.parametrize("axis,cylinder,voting", [("A_LLS", "none", "V_mean"), ("A_N", "C_NLSN", "V_median"), ("A_LLS", "C_NLS", "V_median")])
def test_every_method_combination_runs_and_is_accurate(forest, axis, cylinder, voting):
    points, trees, ground = forest
    cfg = DbhConfig(axis=axis, cylinder=cylinder, voting=voting, q=15, n_cyls=3, slice_thickness_m=0.4)
    results = estimate_trees(points, boxes_for(trees[:15], slope=0.3), ground, cfg)
    errors = np.array([r.dbh_m - t.dbh_m for r, t in zip(results, trees[:15])])
    assert np.sqrt(np.nanmean(errors**2)) < 0.01
    assert sum(r.status == "ok" for r in results) >= 14


def test_slices_are_selected_once_and_refitted_thinner(forest):
    points, trees, ground = forest
    cfg = DbhConfig()
    slices = select_slices(points, boxes_for(trees[:10], slope=0.3), ground, cfg)
    thin = fit_slices(slices, cfg.model_copy(update={"slice_thickness_m": 0.2, "n_cyls": 2}))
    thick = fit_slices(slices, cfg)
    assert all(a.n_points < b.n_points for a, b in zip(thin, thick))
    with pytest.raises(ValueError):
        fit_slices(slices, cfg.model_copy(update={"slice_thickness_m": 0.8}))


def test_bad_trees_get_a_status_and_never_stop_the_run(forest, rng):
    points, trees, ground = forest
    good = boxes_for(trees[:2], slope=0.3)
    empty = TreeBox(900, 100.0, 100.0, -5.0, 101.0, 101.0, 5.0)  # outside the map
    t = trees[2]
    sparse_box = TreeBox(901, t.x + 5, t.y + 5, -10, t.x + 5.2, t.y + 5.2, 20)  # nothing but maybe ground
    stem = stem_points(rng, np.array([5.0, 5.0, terrain_height(np.array([[5.0, 5.0]]), 0.3, 0.3)[0]]), 0.3, 0, 0, 6, 360)
    few = TreeBox(902, 4.5, 4.5, -10, 5.5, 5.5, 20)
    results = estimate_trees(np.concatenate([points, stem]), [*good, empty, sparse_box, few], ground)
    status = {r.tree_id: r for r in results}
    assert status[good[0].tree_id].status == "ok"
    assert status[900].status == "outside_map" and status[900].reason
    assert status[901].status == "too_few_points" and np.isnan(status[901].dbh_m)
    assert status[902].status in ("too_few_points", "fit_failed")


def test_a_stem_among_branches_is_measured_or_refused_never_blown_up(rng):
    """A 20 cm stem with 60 branch segments around it at breast height (a spruce-like whorl)."""
    stem = stem_points(rng, np.array([0.0, 0.0, 0.0]), 0.20, 0.0, 0.0, 1500, 300, 0.004, (0.5, 2.2))
    starts = np.column_stack([0.1 * np.cos(a := rng.uniform(0, 2 * np.pi, 60)), 0.1 * np.sin(a), rng.uniform(0.9, 1.7, 60)])
    directions = np.column_stack([np.cos(a), np.sin(a), rng.uniform(-0.3, 0.6, 60)])
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    t = rng.uniform(0, 1.0, (60, 40))
    branches = (starts[:, None, :] + t[..., None] * directions[:, None, :]).reshape(-1, 3) + rng.normal(0, 0.01, (2400, 3))
    cloud = np.concatenate([stem, branches])
    for cfg in (DbhConfig(), DbhConfig(axis="A_LLS", cylinder="C_NLSN")):
        result = estimate_trees(cloud, [TreeBox(1, -1.5, -1.5, -1, 1.5, 1.5, 4)], GroundModel.flat_ground(0.0), cfg)[0]
        assert result.status == "fit_failed" or abs(result.dbh_m - 0.20) < 0.03, result


def test_configs_dbh_yaml_spells_out_the_defaults():
    from pathlib import Path

    import yaml

    data = yaml.safe_load((Path(__file__).resolve().parent.parent / "configs" / "dbh.yaml").read_text())
    assert DbhConfig.model_validate(data["dbh"]) == DbhConfig()
    assert set(data["dbh"]) == set(DbhConfig.model_fields)


def test_viewpoints_travel_with_their_points_and_must_match_them(rng):
    """Per-point sensor positions reach the fit (a one-sided stem, noise along the rays) or are refused."""
    from test_dbh_fit import ray_cast_cylinder

    from treeslam.errors import InputError

    points, views = ray_cast_cylinder(rng, 1, 0.15, 0.01, n=3000)
    points, views = points[0] + [0.0, 0.0, 1.3], views[0] + [0.0, 0.0, 1.3]
    box = [TreeBox(1, -0.5, -0.5, -1.0, 0.5, 0.5, 3.0)]
    ground = GroundModel.flat_ground(0.0)
    with_rays = estimate_trees(points, box, ground, DbhConfig(range_noise_m=0.01), viewpoints=views)[0]
    assert with_rays.status == "ok" and abs(with_rays.dbh_m - 0.30) < 0.004
    with pytest.raises(InputError):
        estimate_trees(points, box, ground, DbhConfig(), viewpoints=views[:-1])


def test_the_box_prefilter_keeps_every_point_a_box_holds_and_changes_no_slice(forest, rng):
    """``within_any_box`` drops most of a map and none of the boxes' points, in float32 too (the map's dtype), so the
    slices are those of every point taken in float64, point for point."""
    from dbh.estimate import within_any_box

    points, trees, ground = forest
    boxes = boxes_for(trees[:10], slope=0.3)
    # each box's two corners, as the float32 values nearest inside the box (on its faces to a float32 step)
    low = np.array([[b.xmin, b.ymin, b.zmin] for b in boxes])
    high = np.array([[b.xmax, b.ymax, b.zmax] for b in boxes])
    low32, high32 = low.astype(np.float32), high.astype(np.float32)
    low32 = np.where(low32 < low, np.nextafter(low32, np.float32(np.inf)), low32)
    high32 = np.where(high32 > high, np.nextafter(high32, np.float32(-np.inf)), high32)
    edges = np.vstack([low32, high32])
    clutter = np.column_stack([rng.uniform(-30, 30, 20000), rng.uniform(-30, 30, 20000), rng.uniform(-2, 20, 20000)])
    cloud = np.vstack([points, edges, clutter]).astype(np.float32)
    in_a_box = np.zeros(len(cloud), bool)
    for b in boxes:
        in_a_box |= ((cloud[:, 0] >= b.xmin) & (cloud[:, 0] <= b.xmax) & (cloud[:, 1] >= b.ymin) & (cloud[:, 1] <= b.ymax)
                     & (cloud[:, 2] >= b.zmin) & (cloud[:, 2] <= b.zmax))
    kept = within_any_box(cloud, boxes)
    assert np.all(kept[in_a_box]) and in_a_box[len(points):len(points) + len(edges)].all()
    assert kept.sum() < 0.5 * len(cloud)  # most of the map leaves before the per-box cut
    assert not within_any_box(cloud, []).any()
    unit = [TreeBox(1, 0.0, 0.0, 0.0, 1.0, 1.0, 2.0)]  # an integer map goes through in float64
    np.testing.assert_array_equal(within_any_box(np.array([[0, 0, 1], [1, 1, 2], [3, 0, 1], [0, 0, 3]]), unit), [True, True, False, False])
    weights = rng.integers(1, 30, len(cloud)).astype(np.uint8)
    fast = select_slices(cloud, boxes, ground, DbhConfig(), weights=weights)
    # the selection as it ran before the prefilter: every point in float64, boxes cut from the whole map
    everything = select_slices(cloud.astype(np.float64), boxes, ground, DbhConfig(), weights=weights.astype(float))
    np.testing.assert_array_equal(fast.points, everything.points)
    np.testing.assert_array_equal(fast.tree_index, everything.tree_index)
    np.testing.assert_array_equal(fast.weights, everything.weights)
    assert len(fast.points) > 1000
