"""Config section ``dbh``: diameter estimation and trunk segmentation."""

from treeslam.config_base import StrictModel


class DbhConfig(StrictModel):
    """DBH estimation parameters; defaults are the paper's best method."""
