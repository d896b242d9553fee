"""The one exception hierarchy of treeslam.

Library code raises these; the CLI's single error boundary turns them into a
one-line message and a non-zero exit code. Anything else is a bug and keeps
its traceback.
"""


class TreeslamError(Exception):
    """Base of every error that is the user's input, not our bug."""

    exit_code = 2


class ConfigError(TreeslamError):
    """A config file or value is invalid or out of its physical range."""


class InputError(TreeslamError):
    """An input file (bag, map, CSV, trajectory) is missing, empty or malformed."""


class OutputExistsError(TreeslamError):
    """An output folder already holds a run and --force was not given."""


class ServiceError(TreeslamError):
    """The Zenoh service could not start or a query could not be answered."""
