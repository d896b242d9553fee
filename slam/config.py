"""Config section ``slam``: front end (deskew, ICP, local map) and GTSAM back end."""

from treeslam.config_base import StrictModel


class SlamConfig(StrictModel):
    """Mapping parameters."""
