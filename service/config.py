"""Config section ``service``: the Zenoh session, key expressions, queues and checkpoints."""

from treeslam.config_base import StrictModel


class ServiceConfig(StrictModel):
    """Zenoh service parameters."""
