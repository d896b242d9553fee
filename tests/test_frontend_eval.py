"""The front-end evaluation bench's own parts: the truth-pose map it builds without a second raycast."""

import numpy as np
import pytest

import sim  # noqa: F401  (sim before treeslam.config)
from conftest import load_bench_script


@pytest.fixture(scope="module")
def frontend_eval():
    return load_bench_script("frontend_eval")


def test_world_points_match_the_simulators_exact_placement(frontend_eval):
    """Each point placed with the truth pose at its own time equals the simulator's ``ScanHits.world_points``
    (same rays, same noise) to float32 precision of the lidar-frame points: < 0.1 mm at up to 100 m."""
    simulation = frontend_eval._simulation("young", "loop", 1.0, 2.0)
    for index in (0, 13):
        scan, hits = simulation.scan(index)
        placed = frontend_eval.world_points(simulation, scan)
        assert placed.shape == hits.world_points.shape
        assert np.abs(placed - hits.world_points).max() < 1e-4
    # a wrong time (the sweep's start for every point) is 5-10 cm off at 1 m/s: the check can fail
    scan.times[:] = 0.0
    assert np.abs(frontend_eval.world_points(simulation, scan) - hits.world_points).max() > 0.05


@pytest.mark.slow
def test_rescore_of_a_saved_run_gives_the_runs_own_dbh_scores(frontend_eval, tmp_path):
    """``--rescore`` re-scores the maps a run saved (``--save-dir``) without simulating again: with the same DBH library
    it must give the run's own figures, so a later library can be compared on the same maps. 3 s of the young loop."""
    save = tmp_path / "young-loop-1.0.npz"
    row = frontend_eval.evaluate_run("young", "loop", 1.0, 3.0, with_peer=False, save=save)
    again = frontend_eval.rescore(save)
    assert set(again) == {"ours", "truth", "truthwin"}
    assert row["truth_dbh"]["n_matched"] >= 5  # trees near the start are measured at all
    for tag in ("ours", "truth", "truthwin"):
        for key in ("n_matched", "n_failed", "rmse_cm", "bias_cm"):
            assert again[tag]["dbh"][key] == row[f"{tag}_dbh"][key]
        assert again[tag]["spread_cm"] == row[f"{tag}_spread_cm"]
