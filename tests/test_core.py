"""The shared core: config validation, SE(3) helpers, TUM files, output folders, the CLI boundary."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from treeslam.cli import main
from treeslam.config import dump_config, load_config
from treeslam.errors import ConfigError, InputError, OutputExistsError
from treeslam.geometry import interpolate_poses, invert_se3, se3_from_xyz_rpy, transform_points
from treeslam.outputs import prepare_output_dir
from treeslam.tum import read_tum, write_tum


def random_poses(rng, n):
    return np.stack([se3_from_xyz_rpy(rng.normal(size=3) * 5, rng.uniform(-np.pi, np.pi, 3)) for _ in range(n)])


def test_invert_se3_is_the_matrix_inverse(rng):
    poses = random_poses(rng, 20)
    np.testing.assert_allclose(invert_se3(poses), np.linalg.inv(poses), atol=1e-12)
    np.testing.assert_allclose(invert_se3(poses[0]) @ poses[0], np.eye(4), atol=1e-12)


def test_transform_points_single_and_per_point_poses_agree(rng):
    poses = random_poses(rng, 50)
    points = rng.normal(size=(50, 3))
    per_point = transform_points(poses, points)
    one_by_one = np.stack([transform_points(T, p[None])[0] for T, p in zip(poses, points)])
    np.testing.assert_allclose(per_point, one_by_one, atol=1e-12)


def test_interpolate_poses_hits_the_midpoint_of_a_pure_yaw_and_translation():
    a = se3_from_xyz_rpy([0, 0, 0], [0, 0, 0])
    b = se3_from_xyz_rpy([2, 0, 0], [0, 0, np.pi / 2])
    mid = interpolate_poses(np.array([0.0, 1.0]), np.stack([a, b]), np.array([0.5]))[0]
    np.testing.assert_allclose(mid, se3_from_xyz_rpy([1, 0, 0], [0, 0, np.pi / 4]), atol=1e-12)


def test_tum_round_trip(tmp_path, rng):
    poses = random_poses(rng, 30)
    stamps = np.arange(30) * 0.1 + 1.7e9
    write_tum(tmp_path / "t.tum", stamps, poses)
    got_stamps, got_poses = read_tum(tmp_path / "t.tum")
    np.testing.assert_allclose(got_stamps, stamps, atol=1e-6)
    np.testing.assert_allclose(got_poses, poses, atol=1e-8)


@pytest.mark.parametrize(
    "text, message",
    [("", "empty"), ("1 2 3\n", "8 columns"), ("0 0 0 0 0 0 0 nan\n", "NaN"), ("a b c\n", "not a TUM")],
)
def test_tum_bad_files_raise_input_error(tmp_path, text, message):
    (tmp_path / "bad.tum").write_text(text)
    with pytest.raises(InputError, match=message):
        read_tum(tmp_path / "bad.tum")


def test_config_defaults_round_trip_through_yaml(tmp_path):
    config = load_config()
    path = dump_config(config, tmp_path)
    assert load_config(path) == config


def test_config_rejects_unknown_keys_and_bad_values(tmp_path):
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({"sensors": {"topicz": {}}}))
    with pytest.raises(ConfigError, match="sensors.topicz"):
        load_config(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("sensors: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "d.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_configs_default_yaml_spells_out_exactly_the_defaults():
    """configs/default.yaml is documentation: it must not drift from the models."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
    assert yaml.safe_load(path.read_text()) == load_config().model_dump(mode="json")


def test_prepare_output_dir_refuses_a_previous_run(tmp_path):
    out = prepare_output_dir(tmp_path / "run")
    (out / "trajectory.tum").write_text("x")
    with pytest.raises(OutputExistsError, match="--force"):
        prepare_output_dir(out)
    assert prepare_output_dir(out, force=True) == out


def test_cli_turns_our_errors_into_one_line(tmp_path, capsys):
    code = main(["config", "--config", str(tmp_path / "nope.yaml")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("treeslam: error: config file not found") and err.count("\n") == 1


def test_align_rigid_recovers_a_known_transform(rng):
    from treeslam.geometry import align_rigid

    T = se3_from_xyz_rpy([3.0, -2.0, 0.5], [0.05, -0.02, 1.3])
    source = rng.normal(size=(200, 3)) * 10
    target = transform_points(T, source) + rng.normal(scale=1e-3, size=(200, 3))
    np.testing.assert_allclose(align_rigid(source, target), T, atol=1e-3)
