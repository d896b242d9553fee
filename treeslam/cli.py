"""The ``treeslam`` command line: thin commands over the libraries, one error boundary.

Each package keeps its own subcommands in ``<package>/cli.py``; this module
only registers them and turns ``TreeslamError`` into a one-line message.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Optional

import typer

from treeslam import __version__
from treeslam.errors import TreeslamError

app = typer.Typer(
    name="treeslam",
    help="Forest lidar SLAM with per-tree diameter (DBH) estimation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"treeslam {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log progress details to stderr."),
    version: bool = typer.Option(False, "--version", callback=_version_callback, is_eager=True, help="Print the version."),
) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


@app.command("config")
def config_command(
    config: Path = typer.Option(None, "--config", "-c", help="YAML config to validate; the defaults when omitted."),
) -> None:
    """Validate a config and print the effective config (every key, defaults filled in) as YAML."""
    import yaml

    from treeslam.config import load_config

    effective = load_config(config)
    typer.echo(DEFAULT_CONFIG_HEADER + yaml.safe_dump(effective.model_dump(mode="json"), sort_keys=False), nl=False)


DEMO_SPEED_M_S = 1.0
"""The demo drives at the paper's hard case, 1 m/s, where deskewing matters."""


@app.command("demo")
def demo_command(
    site: str = typer.Option("mature", "--site", help="Forest preset: young, mixed, mature, maple, maple-leafoff."),
    trajectory: str = typer.Option("loop", "--trajectory", help="loop or exhaustive."),
    speed: float = typer.Option(DEMO_SPEED_M_S, "--speed", help="Cruise speed, m/s."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Seconds to drive (default: one full lap)."),
    seed: int = typer.Option(1, "--seed", help="Seed of the site and the sensor noise."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config (see configs/default.yaml)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default: runs/demo-DATE-TIME)."),
    force: bool = typer.Option(False, "--force", help="Overwrite a previous run in --out."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars on stderr."),
) -> None:
    """Simulate a forest, replay it through the service, and print every tree's DBH beside the truth."""
    import time

    from sim.run import make_config
    from treeslam.demo import format_summary, format_tree_table, run_demo
    from treeslam.errors import ConfigError
    from treeslam.progress import progress_bar

    if duration is not None and duration <= 0:
        raise ConfigError(f"--duration must be > 0 seconds, got {duration}")
    cfg = make_config(config, site=site, trajectory=trajectory, speed_m_s=speed, duration_s=duration, seed=seed)
    out = out if out is not None else Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    typer.echo(f"demo: site {site}, {trajectory} at {speed} m/s, seed {seed}; writing {out}", err=True)
    with progress_bar("simulate", unit="scan", enabled=progress) as on_sim, progress_bar("map", unit="scan", enabled=progress) as on_map:
        result = run_demo(out, cfg, force=force, on_sim_progress=on_sim, on_map_progress=on_map)
    for line in format_tree_table(result) + [""] + format_summary(result):
        typer.echo(line)


DEFAULT_CONFIG_HEADER = (
    "# treeslam effective config. `treeslam config` prints it; configs/default.yaml is its output\n"
    "# with no --config. Units: metres, seconds, radians unless a key says _deg or _cm.\n"
)

# --- subcommands, one line per command, kept by the package that owns them ---
from sim import cli as sim_cli  # noqa: E402

app.command("simulate")(sim_cli.simulate)
from service import cli as service_cli  # noqa: E402
from slam import cli as slam_cli  # noqa: E402

app.command("map")(slam_cli.map_command)
app.command("serve")(service_cli.serve)
app.command("replay")(service_cli.replay)
app.command("trees")(service_cli.trees)
from dbh import cli as dbh_cli  # noqa: E402

app.command("dbh")(dbh_cli.dbh)
app.command("evaluate-dbh")(dbh_cli.evaluate_dbh)


def main(argv: list[str] | None = None) -> int:
    """Entry point: the one place that turns our errors into one-line messages.

    Typer handles usage errors itself (exit 2 with its help text); a
    ``TreeslamError`` from any command becomes ``treeslam: error: ...``.
    """
    try:
        app(args=argv, prog_name="treeslam")
    except SystemExit as exc:  # typer ends every command, successful or not, with SystemExit
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except TreeslamError as exc:
        typer.echo(f"treeslam: error: {exc}", err=True)
        return exc.exit_code
    except KeyboardInterrupt:
        typer.echo("treeslam: interrupted", err=True)
        return 130
    return 0


def run() -> None:
    """Console-script wrapper: exit with ``main``'s code."""
    sys.exit(main())


if __name__ == "__main__":
    run()
