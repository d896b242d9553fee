"""``treeslam simulate``: a forest, a drive through it, a ROS bag and the ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def simulate(
    site: Optional[str] = typer.Option(None, "--site", help="Forest preset: young, mixed, mature, maple, maple-leafoff (default: mature)."),
    trajectory: Optional[str] = typer.Option(None, "--trajectory", help="loop (around the site) or exhaustive (loop plus crossings) (default: loop)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the site and the sensor noise (default: the config's, 1)."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Seconds to simulate (default: one full lap)."),
    speed: Optional[float] = typer.Option(None, "--speed", help="Cruise speed, m/s (default: the config's, 0.5)."),
    fmt: str = typer.Option("ros1", "--format", help="Bag format: ros1 (DIR/sim.bag), ros2 or mcap (DIR/sim/)."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML config (every simulator key: configs/sim.yaml)."),
    force: bool = typer.Option(False, "--force", help="Overwrite a previous run in --out."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar on stderr."),
) -> None:
    """Simulate a forest drive: write a ROS bag, truth/trees.csv, truth/trajectory.tum, site.yaml, config.yaml."""
    from sim.bag import BAG_FORMATS
    from sim.run import make_config, write_run
    from treeslam.errors import ConfigError
    from treeslam.progress import progress_bar

    if fmt not in BAG_FORMATS:
        raise ConfigError(f"unknown bag format {fmt!r}; choose one of {', '.join(BAG_FORMATS)}")
    if duration is not None and duration <= 0:
        raise ConfigError(f"--duration must be > 0 seconds, got {duration}")
    cfg = make_config(config, site=site, trajectory=trajectory, seed=seed, duration_s=duration, speed_m_s=speed)
    with progress_bar("simulate", unit="scan", enabled=progress) as on_progress:
        summary = write_run(out, cfg, fmt=fmt, force=force, on_progress=on_progress)
    for line in summary.lines():
        typer.echo(line)
