"""Sites: seeded, stems clear of the trails, tape DBH from the very mesh the lidar sees."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sim.forest import (BREAST_HEIGHT_M, PRESETS, TRAIL_CLEARANCE_M, build_forest, get_preset, slice_perimeter,
                        tube_mesh)
from sim.trajectory import path_polyline
from treeslam.errors import ConfigError


@pytest.fixture(scope="module")
def mature():
    return build_forest("mature", seed=3)


def _cylinder(radius, segments, z0=0.0, z1=2.0, rings=5, profile=None):
    theta = 2 * np.pi * np.arange(segments) / segments
    r = np.full((1, rings, segments), radius) if profile is None else np.broadcast_to(profile(theta), (1, rings, segments))
    centers = np.zeros((1, rings, 3))
    centers[0, :, 2] = np.linspace(z0, z1, rings)
    return tube_mesh(centers, np.array(r), np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))


def test_slice_perimeter_of_a_fine_cylinder_is_its_circumference():
    v, f = _cylinder(0.2, 720)
    assert slice_perimeter(v, f, 1.3) / np.pi == pytest.approx(0.4, abs=1e-5)
    assert np.isnan(slice_perimeter(v, f, 5.0))  # the plane misses the mesh


def test_slice_perimeter_is_a_tape_measure_spanning_concavities():
    # a five-lobed star: the tape spans the hollows, so the hull perimeter is far below the outline's length
    v, f = _cylinder(None, 500, profile=lambda th: 0.2 + 0.05 * np.cos(5 * th))
    outline = v[:500, :2]
    polyline = np.sum(np.linalg.norm(np.roll(outline, -1, axis=0) - outline, axis=1))
    hull = slice_perimeter(v, f, 1.0)
    assert hull < polyline - 0.05
    assert 2 * np.pi * 0.2 < hull < 2 * np.pi * 0.25


def test_truth_dbh_matches_the_stem_rings_at_breast_height(mature):
    stem_v, _ = mature.meshes[1]
    for tree in mature.trees[:20]:
        ring = stem_v[np.abs(stem_v[:, 2] - (tree.z_ground + BREAST_HEIGHT_M)) < 1e-4]
        ring = ring[np.hypot(ring[:, 0] - tree.x_bh, ring[:, 1] - tree.y_bh) < 0.5]
        assert len(ring) == 32
        mean_radius = np.mean(np.hypot(ring[:, 0] - tree.x_bh, ring[:, 1] - tree.y_bh))
        # tape DBH: a 32-gon's perimeter is 0.16 % short of its circle's; ovality and bark ridges add a little
        assert 2 * mean_radius * 0.998 - 1e-4 <= tree.dbh_m <= 2 * mean_radius * 1.03 + 0.004


def test_presets_mirror_the_paper_sites():
    assert get_preset("young").slope_percent == 30 and (get_preset("young").width_m, get_preset("young").length_m) == (30, 35)
    assert get_preset("mature").slope_percent == 10 and (get_preset("mature").width_m, get_preset("mature").length_m) == (30, 40)
    assert get_preset("mixed").slope_percent == 0 and (get_preset("mixed").width_m, get_preset("mixed").length_m) == (50, 30)
    assert get_preset("maple").width_m == 100 and get_preset("maple").foliage and not get_preset("maple-leafoff").foliage
    assert PRESETS["maple"].stems_per_ha >= 1000
    with pytest.raises(ConfigError, match="unknown site preset 'pine'"):
        get_preset("pine")


def test_mature_site_has_big_well_spaced_trees_with_small_lean(mature):
    dbh = np.array([t.dbh_m for t in mature.trees])
    xy = np.array([[t.x, t.y] for t in mature.trees])
    assert 70 <= len(dbh) <= 130
    assert 0.2 < np.median(dbh) < 0.4 and dbh.max() < 0.65 and np.sum(dbh < 0.10) >= 1
    nearest = cKDTree(xy).query(xy, k=2)[0][:, 1]
    assert nearest.min() >= PRESETS["mature"].min_spacing_m - 1e-9
    lean = np.array([t.lean_deg for t in mature.trees])
    assert 0.5 < np.mean(lean) < 4 and lean.max() <= 6.0 + 1e-9
    assert set(t.species for t in mature.trees) <= {"balsam_fir", "white_spruce", "black_spruce"}


def test_stems_stay_clear_of_both_trails(mature):
    p = mature.preset
    trails = np.concatenate([path_polyline(k, p.width_m, p.length_m, 0.05) for k in ("loop", "exhaustive")])
    for tree in mature.trees:
        d = np.min(np.hypot(trails[:, 0] - tree.x, trails[:, 1] - tree.y))
        assert d - tree.dbh_m / 2 > TRAIL_CLEARANCE_M - 0.05


def test_seed_reproduces_the_site_and_another_seed_changes_it(mature):
    again = build_forest("mature", seed=3, build_scene=False)
    other = build_forest("mature", seed=4, build_scene=False)
    assert again.trees == mature.trees
    for k, (v, f) in mature.meshes.items():
        assert np.array_equal(again.meshes[k][0], v) and np.array_equal(again.meshes[k][1], f)
    assert [t.x for t in other.trees] != [t.x for t in mature.trees]


def test_maple_leaf_off_has_the_same_trees_without_foliage():
    on = build_forest("maple", seed=1, build_scene=False)
    off = build_forest("maple-leafoff", seed=1, build_scene=False)
    assert len(on.trees) > 1000
    assert [(t.x, t.dbh_m) for t in on.trees] == [(t.x, t.dbh_m) for t in off.trees]
    assert 3 in on.meshes and 3 not in off.meshes  # class 3 is foliage
    assert on.n_triangles < 6_000_000
