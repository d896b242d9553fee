"""Forest and sensor simulator: tapered stems, terrain, HDL-32 ray casting, IMU, wheel odometry, ROS bags.

Entry points: ``truth_map`` (a perfectly localised map with the trees' truth),
``simulate_events`` / ``Simulation.events`` (time-ordered sensor messages),
``write_run`` (bag + truth files, what ``treeslam simulate`` does).
"""

from sim.api import TruthMap, simulate_events, truth_map
from sim.forest import Forest, TreeTruth, build_forest
from sim.run import Simulation, write_run

__all__ = ["Forest", "Simulation", "TreeTruth", "TruthMap", "build_forest", "simulate_events", "truth_map", "write_run"]
