"""An input gap of seconds (a service restarted after a kill -9, a stalled driver): the scan after it
is guessed from the wheel odometry's pose change, not constant velocity, and the map stays in place."""

from __future__ import annotations

import numpy as np
import pytest

from sim.api import simulate_events
from slam.pipeline import Pipeline
from treeslam.config import load_config

CHECKPOINT_S = 1.2
GAP_S = 8.0


@pytest.fixture(scope="module")
def young_drive():
    """16 s of the young site (30 % slope) at the simulator's default speed: its events, in time order."""
    return list(simulate_events(site="young", duration=16.0, seed=5))


def test_a_gap_of_seconds_is_bridged_by_the_odometry_pose(young_drive):
    config = load_config(overrides={"slam": {"mode": "icp"}})
    t0 = young_drive[0][1]
    full, state, reference = Pipeline(config), None, {}
    for kind, t, msg in young_drive:
        result = full.handle(kind, t, msg)
        if result is not None:
            reference[t] = result.T_world_base[:3, 3]
        if state is None and kind == "scan" and t - t0 >= CHECKPOINT_S:
            state = full.state()
    resumed = Pipeline(config)
    resumed.restore(state)  # as the service does after a crash: every input of the next GAP_S seconds is lost
    errors, statuses = [], []
    for kind, t, msg in young_drive:
        if t - t0 <= CHECKPOINT_S + GAP_S:
            continue
        result = resumed.handle(kind, t, msg)
        if result is not None:
            errors.append(np.linalg.norm(result.T_world_base[:3, 3] - reference[t]))
            statuses.append(result.status)
    # constant velocity over the gap left the scans 1.3-2.9 m off (6-12 s gaps); the odometry's guess, which ICP
    # then corrects, keeps them within centimetres of the uninterrupted run's
    assert max(errors) < 0.08, f"max {max(errors):.3f} m"
    stats = resumed.stats()
    assert stats.get("input_gaps_bridged_by_odometry", 0) == 1
    assert statuses[0] == "ok" and stats.get("fallbacks", 0) == 0
