"""``treeslam serve``, ``treeslam replay`` and ``treeslam trees``: thin commands over the service library."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def serve(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config (service: section; see configs/service.yaml)."),
    state_dir: Optional[Path] = typer.Option(None, "--state-dir", help="Folder for crash-safe state (overrides service.state.dir)."),
    listen: Optional[list[str]] = typer.Option(None, "--listen", help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)."),
    connect: Optional[list[str]] = typer.Option(None, "--connect", help="Zenoh endpoint to connect to (repeatable)."),
) -> None:
    """Run the Zenoh service until SIGINT/SIGTERM: ingest sensors, publish trees and pose, answer queries."""
    import signal
    import threading

    from service.serve import run_service
    from treeslam.config import load_config

    overrides: dict = {"service": {}}
    if state_dir is not None:
        overrides["service"]["state"] = {"dir": str(state_dir)}
    session: dict = {}
    if listen:
        session["listen"] = list(listen)
    if connect:
        session["connect"] = list(connect)
    if session:
        overrides["service"]["session"] = session
    cfg = load_config(config, overrides)
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    def on_ready(info: dict) -> None:
        typer.echo(
            f"treeslam serve: {info['prefix']} ready; inputs {', '.join(info['inputs'].values())}; "
            f"{info['stored_trees']} stored trees ({'resumed' if info['resumed'] else 'fresh pipeline'})",
            err=True,
        )

    status = run_service(cfg, stop, on_ready)
    typer.echo(
        f"treeslam serve: stopped after {status['handled']['lidar']} scans, {status['trees']} trees, "
        f"{status['dropped_scans']} dropped scans",
        err=True,
    )


def replay(
    bag: Path = typer.Argument(..., help="ROS1/ROS2 bag with PointCloud2, Imu and Odometry."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (trajectory.tum, map.ply, trees.csv, config.yaml, summary.json)."),
    rate: float = typer.Option(1.0, "--rate", help="Replay speed: 1.0 is real time."),
    fast: bool = typer.Option(False, "--fast", help="As fast as the pipeline goes (ignores --rate)."),
    serve_: bool = typer.Option(False, "--serve", help="Publish trees and pose and answer queries over Zenoh while replaying."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config."),
    force: bool = typer.Option(False, "--force", help="Overwrite a non-empty output folder."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Replay a bag through the service's own queues and handlers; write the same outputs as `treeslam map`."""
    from service.replay import replay_bag
    from treeslam.config import load_config
    from treeslam.progress import progress_bar

    cfg = load_config(config)
    with progress_bar("replay", unit="scan", enabled=not quiet) as on_progress:
        result = replay_bag(bag, cfg, out, rate=None if fast else rate, serve=serve_, force=force, on_progress=on_progress)
    status = result.status
    typer.echo(
        f"replayed {status['handled']['lidar']} scans in {result.wall_s:.1f} s: {len(result.map_result.trees)} trees; outputs in {out}"
    )


def trees(
    near: Optional[tuple[float, float]] = typer.Option(None, "--near", help="X Y in the map frame, metres."),
    radius: Optional[float] = typer.Option(None, "--radius", help="Only trees within this distance of --near, metres."),
    min_dbh: Optional[float] = typer.Option(None, "--min-dbh", help="Smallest DBH, metres."),
    max_dbh: Optional[float] = typer.Option(None, "--max-dbh", help="Largest DBH, metres."),
    status: Optional[str] = typer.Option(None, "--status", help="Comma-separated statuses, e.g. ok,tentative."),
    limit: Optional[int] = typer.Option(None, "--limit", help="At most this many trees."),
    connect: Optional[list[str]] = typer.Option(None, "--connect", help="Service endpoint, e.g. tcp/127.0.0.1:7447 (default: multicast scouting)."),
    prefix: str = typer.Option("treeslam/husky", "--prefix", help="The service's key prefix."),
    timeout: float = typer.Option(5.0, "--timeout", help="Seconds to wait for the reply."),
    as_json: bool = typer.Option(False, "--json", help="Print the JSON list instead of a table."),
) -> None:
    """Query a running service for trees and print a table (nearest first with --near)."""
    from service.client import TreeClient

    has_near = bool(near) and near[0] is not None
    with TreeClient(prefix=prefix, connect=list(connect or []), timeout=timeout) as client:
        found = client.query(
            near=tuple(near) if has_near else None, radius=radius, min_dbh=min_dbh, max_dbh=max_dbh, status=status, limit=limit
        )
    if as_json:
        typer.echo(json.dumps(found, indent=2))
        return
    typer.echo(format_tree_table(found, tuple(near) if has_near else None))


def format_tree_table(found: list[dict], near: tuple[float, float] | None = None) -> str:
    """A fixed-width table of tree payloads (DBH in cm)."""
    head = f"{'id':>5} {'x_m':>9} {'y_m':>9} {'dist_m':>7} {'dbh_cm':>7} {'sigma_cm':>8} {'obs':>4}  status"
    lines = [head]
    for t in found:
        dist = "" if near is None else f"{((t['x'] - near[0]) ** 2 + (t['y'] - near[1]) ** 2) ** 0.5:7.2f}"
        dbh = "" if t["dbh_m"] is None else f"{t['dbh_m'] * 100:7.1f}"
        sigma = "" if t["dbh_sigma_m"] is None else f"{t['dbh_sigma_m'] * 100:8.1f}"
        lines.append(f"{t['id']:>5} {t['x']:9.2f} {t['y']:9.2f} {dist:>7} {dbh:>7} {sigma:>8} {t['n_observations']:>4}  {t['status']}")
    lines.append(f"{len(found)} tree(s)")
    return "\n".join(lines)
