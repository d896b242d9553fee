"""``Pipeline.finish`` in graph mode runs the final batch (``isam2.final_batch``) when states left the window."""

from __future__ import annotations

import numpy as np

from sim.run import Simulation, make_config
from slam.pipeline import Pipeline


def test_finish_takes_its_poses_and_map_from_the_final_batch():
    config = make_config(site="mature", trajectory="loop", speed_m_s=1.0, duration_s=12.0)
    graph = config.slam.graph.model_copy(update={"isam2": config.slam.graph.isam2.model_copy(update={"window_s": 3.0, "final_batch": True})})
    config = config.model_copy(update={"slam": config.slam.model_copy(update={"mode": "graph", "graph": graph})})
    simulation = Simulation(config)
    pipeline = Pipeline(config, anchor=simulation.truth_trajectory())
    for kind, t, msg in simulation.events():
        pipeline.handle(kind, t, msg)
    backend = pipeline.backend
    assert backend.stats()["marginalisations"] >= 2
    live = backend.trajectory()[1]
    result = pipeline.finish(estimate_trees=False)
    assert result.stats["final_batch_factors"] > 0
    assert result.stats["final_batch_error_after"] <= result.stats["final_batch_error_before"]
    np.testing.assert_array_equal(result.poses, backend.trajectory()[1])  # the batch's poses ...
    assert np.abs(result.poses - live).max() > 0  # ... which are not the window's
    by_stamp = dict(zip(result.stamps.tolist(), result.poses))
    stamp, cloud = pipeline._clouds[0]
    first = by_stamp[stamp][:3, :3] @ cloud[0].astype(np.float64) + by_stamp[stamp][:3, 3]
    np.testing.assert_allclose(result.map_points[0], first, atol=1e-4)  # the map is rebuilt from them
    # the batch fits the run's own sensors no worse than the window did: the poses stay within millimetres of it
    truth = simulation.base_poses(result.stamps)
    live_error = np.sqrt(np.mean(np.sum((live[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1)))
    final_error = np.sqrt(np.mean(np.sum((result.poses[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1)))
    assert final_error < live_error + 0.005
