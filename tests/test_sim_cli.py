"""``treeslam simulate`` through the real entry point: a run, and one-line errors for bad input."""

from __future__ import annotations

import pytest

from treeslam import cli


def main(argv):
    """The real entry point; typer ends a successful command with SystemExit(0), errors return their code."""
    try:
        return cli.main(argv)
    except SystemExit as exc:
        return exc.code


def _error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("treeslam: error: ")
    return err[0]


def test_simulate_writes_the_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--site", "mature", "--trajectory", "exhaustive", "--seed", "3", "--duration", "0.3",
                 "--speed", "0.8", "--format", "mcap", "--no-progress", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "3 scans" in stdout and "61 imu" in stdout
    assert (out / "sim" / "metadata.yaml").is_file() and (out / "site.yaml").is_file() and (out / "config.yaml").is_file()
    assert "speed_m_s: 0.8" in (out / "config.yaml").read_text()
    # the folder now holds a run: refused without --force, replaced with it
    assert main(["simulate", "--duration", "0.2", "--no-progress", "--out", str(out)]) == 2
    assert "already holds a run" in _error_line(capsys)
    assert main(["simulate", "--duration", "0.2", "--no-progress", "--force", "--out", str(out)]) == 0
    assert (out / "sim.bag").is_file() and not (out / "sim").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--site", "pine"], "unknown site preset 'pine'"),
        (["--duration", "0"], "--duration must be > 0"),
        (["--duration", "-3"], "--duration must be > 0"),
        (["--speed", "5"], "sim.speed_m_s"),
        (["--speed", "0"], "sim.speed_m_s"),
        (["--trajectory", "zigzag"], "sim.trajectory"),
        (["--format", "zip"], "unknown bag format 'zip'"),
        (["--seed", "-1"], "sim.seed"),
    ],
)
def test_bad_input_is_one_line_and_non_zero(tmp_path, capsys, args, message):
    assert main(["simulate", *args, "--duration" if "--duration" not in args else "--no-progress",
                 *(["0.2"] if "--duration" not in args else []), "--out", str(tmp_path / "x")]) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "x").exists()  # refused before anything is written


def test_bad_config_value_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("sim:\n  lidar:\n    range_sigma_m: -0.1\n")
    assert main(["simulate", "--config", str(cfg), "--duration", "0.2", "--out", str(tmp_path / "x")]) == 2
    assert "sim.lidar.range_sigma_m" in _error_line(capsys)
    cfg.write_text("sim:\n  lidar:\n    beams: 64\n")
    assert main(["simulate", "--config", str(cfg), "--duration", "0.2", "--out", str(tmp_path / "x")]) == 2
    assert "sim.lidar.beams" in _error_line(capsys)


def test_configs_sim_yaml_spells_out_the_defaults():
    from pathlib import Path

    from treeslam.config import TreeslamConfig, load_config

    root = Path(__file__).resolve().parents[1]
    assert load_config(root / "configs" / "sim.yaml") == TreeslamConfig()
    quiet = load_config(root / "configs" / "sim-quiet.yaml").sim
    assert quiet.lidar.range_sigma_m == 0.0 and quiet.imu.accel_bias_sigma == 0.0 and quiet.odom.slip_flat == 0.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"site": "pine"}, "unknown site preset 'pine'"),
        ({"site": "mature", "duration": 0.0}, "sim.duration_s"),
        ({"site": "mature", "speed": -1.0}, "sim.speed_m_s"),
        ({"site": "mature", "trajectory": "spiral"}, "sim.trajectory"),
        ({"site": "mature", "duration": 1.0, "scan_stride": 0}, "scan_stride must be >= 1"),
    ],
)
def test_library_bad_input_raises_config_error(kwargs, message):
    from sim import truth_map
    from treeslam.errors import ConfigError

    with pytest.raises(ConfigError, match=message.replace("(", r"\(")) as info:
        truth_map(**kwargs)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("first", ["treeslam.config", "sim.run", "treeslam.cli"])
def test_any_import_order_works(first):
    """treeslam.config imports sim.config: importing either first must not be circular."""
    import subprocess
    import sys

    code = f"import {first}; from treeslam.config import load_config; from sim import truth_map, Simulation"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).returncode == 0
