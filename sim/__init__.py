"""Forest and sensor simulator: tapered stems, terrain, HDL-32 ray casting, IMU, wheel odometry, ROS bags.

Entry points: ``truth_map`` (a perfectly localised map with the trees' truth),
``simulate_events`` / ``Simulation.events`` (time-ordered sensor messages),
``write_run`` (bag + truth files, what ``treeslam simulate`` does).

They are imported lazily, so ``treeslam.config`` can import ``sim.config``
(this package's config section) without a circular import.
"""

from importlib import import_module

_EXPORTS = {
    "TruthMap": "sim.api", "simulate_events": "sim.api", "truth_map": "sim.api",
    "Forest": "sim.forest", "TreeTruth": "sim.forest", "build_forest": "sim.forest",
    "Simulation": "sim.run", "write_run": "sim.run",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
