"""The ``treeslam`` command line: thin commands over the libraries, one error boundary.

Each package keeps its own subcommands in ``<package>/cli.py``; this module
only registers them and turns ``TreeslamError`` into a one-line message.
"""

from __future__ import annotations

import logging
import sys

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


# --- subcommands, one line per command, kept by the package that owns them ---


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
