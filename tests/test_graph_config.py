"""GraphConfig limits and the noise models built from it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam.graph.config import GraphConfig
from slam.graph.noise import NoiseModels
from treeslam.config import config_from_dict, load_config
from treeslam.errors import ConfigError
from treeslam.geometry import se3_from_xyz_rpy

ROOT = Path(__file__).resolve().parents[1]


def test_the_graph_yaml_spells_out_the_defaults_and_selects_graph_mode():
    config = load_config(ROOT / "configs" / "slam-graph.yaml")
    assert config.slam.mode == "graph"
    assert config.slam.graph == GraphConfig()


@pytest.mark.parametrize("key, value", [("keyframe", {"distance_m": 0}), ("imu", {"gravity": 3.0}),
                                         ("landmark", {"confirm_after": 0}), ("loop", {"min_inliers": 2}),
                                         ("robust_kernel", "tukey"), ("unknown_key", 1)])
def test_bad_values_name_their_key(key, value):
    with pytest.raises(ConfigError, match=f"slam.graph.{key}"):
        config_from_dict({"slam": {"graph": {key: value}}})


def _sigmas(model) -> np.ndarray:
    return np.sqrt(np.diag(np.linalg.inv(model.information())))


def test_wheel_noise_is_tight_forward_loose_sideways_and_grows_with_distance_slope_and_time():
    noise = NoiseModels(GraphConfig())
    step = se3_from_xyz_rpy([1.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    flat = _sigmas(noise.wheel_between(step))
    assert flat[3] < flat[4] and flat[3] < flat[5]  # forward tighter than lateral and vertical
    assert flat[2] < flat[0]  # yaw tighter than roll/pitch
    longer = _sigmas(noise.wheel_between(se3_from_xyz_rpy([2.0, 0.0, 0.0], [0, 0, 0])))
    np.testing.assert_allclose(longer[3:], 2 * flat[3:])
    sloped = _sigmas(noise.wheel_between(step, slope_rad=np.radians(15)))
    np.testing.assert_allclose(sloped[3:] / flat[3:], 1 + GraphConfig().wheel.slope_slip_gain * np.tan(np.radians(15)))
    standing = _sigmas(noise.wheel_between(np.eye(4), dt=10.0))
    assert standing[2] == pytest.approx(GraphConfig().wheel.yaw_sigma_per_s * 10.0)
    assert standing[3] == pytest.approx(GraphConfig().wheel.floor_sigma_m)


def test_icp_information_is_scaled_and_floored():
    """A registration's information becomes a covariance floored per axis: roll and pitch (the ground holds them) by
    ``icp_min_sigma_tilt_rad``, yaw by ``icp_min_sigma_rad``, translation by ``icp_min_sigma_m``."""
    config = GraphConfig.model_validate({"icp_min_sigma_tilt_rad": 3e-4, "icp_min_sigma_rad": 2e-3, "icp_min_sigma_m": 0.01})
    floor = np.array([3e-4, 3e-4, 2e-3, 0.01, 0.01, 0.01])  # rad x3 (roll, pitch, yaw), m x3
    huge = NoiseModels(config).icp_between(np.eye(6) * 1e12)
    np.testing.assert_allclose(_sigmas(huge), floor, rtol=1e-3)
    weak = _sigmas(NoiseModels(config).icp_between(np.eye(6) * 100.0))
    np.testing.assert_allclose(weak, np.sqrt(1 / (100.0 * config.icp_information_scale) + floor**2))
    degenerate = np.diag([1e6, 1e6, 1e6, 1e6, 1e6, 0.0])  # a corridor: no information along z
    assert _sigmas(NoiseModels(config).icp_between(degenerate))[5] > 100.0
