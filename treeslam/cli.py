"""The ``treeslam`` command line: thin commands over the libraries, one error boundary.

Each package keeps its own subcommands in ``<package>/cli.py``; this module
only registers them and turns ``TreeslamError`` into a one-line message.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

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
