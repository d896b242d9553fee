"""Graph mode end to end: simulated sensors -> Pipeline (front end + GraphBackend) -> trunk landmarks.

The point: the front end hands the back end a dense enough cloud that real
trunk landmarks form in the real pipeline, and those landmarks sit on the
true stems with their true diameters.
"""

from __future__ import annotations

import numpy as np
import pytest

from dbh.evaluate import match_trees
from sim.run import Simulation, make_config
from slam.pipeline import Pipeline
from treeslam.geometry import interpolate_poses


@pytest.fixture(scope="module")
def mature_drive():
    config = make_config(site="mature", trajectory="loop", speed_m_s=1.0, duration_s=12.0)
    config = config.model_copy(update={"slam": config.slam.model_copy(update={"mode": "graph"})})
    simulation = Simulation(config)
    pipeline = Pipeline(config, anchor=simulation.truth_trajectory())
    for kind, t, msg in simulation.events():
        pipeline.handle(kind, t, msg)
    return simulation, pipeline


def test_real_pipeline_confirms_trunk_landmarks_on_the_true_stems(mature_drive):
    simulation, pipeline = mature_drive
    stats = pipeline.stats()
    assert stats["keyframes"] >= 8
    assert stats["landmarks_confirmed"] >= 8, stats
    trees = [t for t in pipeline.trees() if t.status == "ok" and np.isfinite(t.dbh_m)]
    assert len(trees) >= 8
    truth = simulation.forest.trees
    truth_xy = np.array([[t.x_bh, t.y_bh] for t in truth])
    truth_dbh = np.array([t.dbh_m for t in truth])
    estimate_xy = np.array([[t.x, t.y] for t in trees])
    truth_index, estimate_index = match_trees(estimate_xy, truth_xy, gate_m=0.3)
    # nearly every landmark is a real stem, placed within 0.3 m of it (map anchored on the truth frame)
    assert len(estimate_index) >= 0.9 * len(trees)
    error = np.array([trees[j].dbh_m for j in estimate_index]) - truth_dbh[truth_index]
    # landmark radii come from per-keyframe fits, not the final map: a few centimetres is their honest accuracy
    assert np.median(np.abs(error)) < 0.03
    assert all(trees[j].n_observations >= 3 for j in estimate_index)


def _map_dbh_rmse_m(result, simulation) -> tuple[float, int]:
    """RMSE (m) and count of the finished map's ok trees matched to the true stems within 10 cm."""
    trees = [t for t in result.trees if t.status == "ok" and np.isfinite(t.dbh_m)]
    truth = simulation.forest.trees
    truth_index, index = match_trees(np.array([[t.x, t.y] for t in trees]), np.array([[t.x_bh, t.y_bh] for t in truth]), gate_m=0.1)
    error = np.array([trees[j].dbh_m for j in index]) - np.array([truth[i].dbh_m for i in truth_index])
    return float(np.sqrt(np.mean(error**2))), len(index)


def _plane_ape_m(stamps, poses, simulation) -> float:
    """RMS distance (m) in the plane between ``poses`` and the true base poses at ``stamps`` (the map is anchored
    on the truth frame, so no alignment)."""
    truth_stamps, truth_poses = simulation.truth_trajectory()
    truth = interpolate_poses(truth_stamps, truth_poses, np.asarray(stamps))
    return float(np.sqrt(np.mean(np.sum((poses[:, :2, 3] - truth[:, :2, 3]) ** 2, axis=1))))


def test_finish_refines_the_poses_on_the_map_stems(mature_drive):
    """``Pipeline.finish`` refines the graph's poses on the map's stems (``slam.graph.stem_alignment``): it runs,
    moves the poses by millimetres, not centimetres, brings them closer to the truth, and the map DBH is no worse
    than without it.

    The margins come from this drive measured under two OpenBLAS kernels (``OPENBLAS_CORETYPE=Haswell`` and
    ``Sandybridge``, which round differently; 25 Dec): the alignment moved the plane APE from 10.35 to 9.81 mm and
    from 8.68 to 7.77 mm, and the map DBH RMSE by -0.7 and +0.4 mm (+1.4 mm on another host), so 12 s of driving
    cannot show its DBH gain and 2 mm is the noise bound. A broken alignment (its corrections inverted, tripled, or
    5 mm of noise added) put the APE 0.9-1.9 mm above the graph's, which the 0.5 mm tolerance catches."""
    simulation, pipeline = mature_drive
    graph = pipeline.config.slam.graph
    original = pipeline.config
    try:
        pipeline.config = original.model_copy(update={"slam": original.slam.model_copy(update={"graph": graph.model_copy(update={"stem_alignment": False})})})
        plain = pipeline.finish()
    finally:
        pipeline.config = original
    refined = pipeline.finish()
    assert "stem_alignment_applied" not in plain.stats
    assert refined.stats["stem_alignment_applied"] and refined.stats["stem_alignment_stems"] >= 8, refined.stats
    assert plain.map_poses is None
    np.testing.assert_array_equal(refined.poses, plain.poses)  # the trajectory stays the graph's
    shift = np.linalg.norm(refined.map_poses[:, :3, 3] - plain.poses[:, :3, 3], axis=1)
    assert 0.0 < np.max(shift) < 0.02
    rmse_plain, n_plain = _map_dbh_rmse_m(plain, simulation)
    rmse_refined, n_refined = _map_dbh_rmse_m(refined, simulation)
    assert n_refined >= n_plain - 1
    assert rmse_refined < rmse_plain + 0.002, (rmse_plain, rmse_refined)
    ape_plain = _plane_ape_m(plain.stamps, plain.poses, simulation)
    ape_refined = _plane_ape_m(refined.stamps, refined.map_poses, simulation)
    assert ape_plain < 0.02  # the graph's poses themselves are centimetre-good on this drive
    assert ape_refined < ape_plain + 0.0005, (ape_plain, ape_refined)


def test_finish_without_hit_counts_skips_the_stem_alignment_and_says_why(mature_drive):
    """A run resumed from a checkpoint that kept no hit counts: no alignment (its points would sit outside the
    stems), the map from the graph's poses, and the reason in the stats."""
    _, pipeline = mature_drive
    slots = pipeline._cloud_slots
    try:
        pipeline._cloud_slots = None
        result = pipeline.finish()
    finally:
        pipeline._cloud_slots = slots
    assert result.map_poses is None
    assert "no hit counts" in result.stats["stem_alignment_skipped"]
    assert len(result.trees) > 0
