"""``treeslam map``: map a bag with the front end (icp mode) or the factor graph (graph mode)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def map_command(
    bag: Path = typer.Argument(..., help="ROS1 .bag or ROS2 bag folder (sqlite3 or mcap) with PointCloud2, Imu and Odometry."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder: trajectory.tum, map.ply, trees.csv, config.yaml, summary.json."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config (slam: and sensors: sections)."),
    mode: Optional[str] = typer.Option(None, "--mode", help="icp (the paper's ICP mapper) or graph (GTSAM back end); default from the config."),
    anchor: Optional[Path] = typer.Option(None, "--anchor", help="TUM trajectory (e.g. a simulation's truth/trajectory.tum): the first scan is placed at its pose, so outputs are in its frame."),
    force: bool = typer.Option(False, "--force", help="Overwrite a non-empty output folder."),
    no_trees: bool = typer.Option(False, "--no-trees", help="Skip DBH estimation on the finished map."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Map a bag: poses per scan, a 2 cm voxel map and the trees' DBH on it."""
    from slam.mapper import map_bag
    from treeslam.config import load_config
    from treeslam.outputs import prepare_output_dir
    from treeslam.progress import progress_bar

    overrides = {"slam": {"mode": mode}} if mode is not None else None
    cfg = load_config(config, overrides)
    anchor_poses = None
    if anchor is not None:
        from treeslam.tum import read_tum

        anchor_poses = read_tum(anchor)
    folder = prepare_output_dir(out, force=force)
    with progress_bar("map", unit="scan", enabled=not quiet) as on_progress:
        result = map_bag(bag, folder, cfg, on_progress=on_progress, estimate_trees=not no_trees, anchor=anchor_poses)
    s = result.stats
    typer.echo(
        f"mapped {s.get('scans', 0)} scans at {s.get('rate_hz', 0.0):.1f} Hz ({cfg.slam.mode} mode): "
        f"{s.get('fallbacks', 0)} odometry fallbacks, {s.get('skipped', 0)} skipped, {len(result.trees)} trees; outputs in {folder}"
    )
