"""Config section ``sim``: forest site, trajectory and sensor models of the simulator."""

from treeslam.config_base import StrictModel


class SimConfig(StrictModel):
    """Simulator parameters."""
