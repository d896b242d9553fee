"""Shared pytest fixtures."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator so every test is reproducible."""
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def drifting_loop():
    """1.25 laps of a 10 m circle (78 s), the front end drifts 0.3 deg/m, no trees on 150 degrees of the far side."""
    from slam.graph.synthetic import loop_scenario

    return loop_scenario(front_yaw_drift_deg_per_m=0.3, detection_noise_m=0.03, gap_deg=150.0, n_trunks=40, seed=3)


def load_bench_script(name: str):
    """``bench/<name>.py`` imported as a module (the benchmarks are scripts, not a package), registered in
    ``sys.modules`` so that its dataclasses can look their module up."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
