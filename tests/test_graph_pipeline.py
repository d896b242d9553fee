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
