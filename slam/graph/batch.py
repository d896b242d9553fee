"""The final batch re-optimisation of a windowed graph (``isam2.final_batch``, ``GraphBackend.smooth``).

ISAM2 marginalises keyframe states older than ``isam2.window_s``: their poses
freeze at their last estimate, so a loop longer than the window moves only the
landmarks and the poses still in the window. ``FactorLog`` keeps every factor
given to ISAM2 (the marginalised ones too; they are small) and the last estimate
of every marginalised state; ``FactorLog.optimise`` runs Levenberg-Marquardt over
all of them once, started from that estimate and ISAM2's, which is full
smoothing. The robust kernels stay in the factors. Nothing here is saved in a
checkpoint: ``restore`` replays the inputs, which gives the same factors again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np

MAX_ITERATIONS = 50
"""Most Levenberg-Marquardt iterations of the final batch."""
RELATIVE_TOLERANCE = 1e-3
"""The batch stops when an iteration lowers the error by less than this fraction (GTSAM's default 1e-5 took 5
iterations on the synthetic 2.5-lap loop where 1e-3 took 3, and moved no pose by more than 0.6 mm)."""


@dataclass
class BatchResult:
    """What one batch gave: the optimised values and what it cost (``seconds``, wall clock)."""

    values: gtsam.Values
    seconds: float
    iterations: int
    factors: int
    error_before: float
    error_after: float


class FactorLog:
    """Every factor given to ISAM2, and the last estimate of every state ISAM2 marginalised."""

    def __init__(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.frozen = gtsam.Values()

    def add(self, graph: gtsam.NonlinearFactorGraph) -> None:
        """Keep the factors of one ISAM2 update (shared with ISAM2, not copied)."""
        self.graph.push_back(graph)

    def freeze(self, isam: gtsam.ISAM2, keys: list[int]) -> None:
        """Keep ISAM2's current estimate of ``keys`` (X, Z: Pose3; V: vector; B: IMU bias), about to be marginalised."""
        for key in keys:
            kind = chr(gtsam.Symbol(key).chr())
            if kind in "xz":
                self.frozen.insert(key, isam.calculateEstimatePose3(key))
            elif kind == "b":
                self.frozen.insert(key, isam.calculateEstimateConstantBias(key))
            else:
                self.frozen.insert(key, isam.calculateEstimateVector(key))

    def optimise(self, isam: gtsam.ISAM2, max_iterations: int = MAX_ITERATIONS,
                 relative_tolerance: float = RELATIVE_TOLERANCE) -> BatchResult:
        """Levenberg-Marquardt over every factor, from the frozen states and ISAM2's estimate of the live ones
        (at most ``max_iterations``, until an iteration lowers the error by less than ``relative_tolerance``).

        Raises ``RuntimeError`` (GTSAM's) when the system cannot be solved.
        """
        started = time.perf_counter()
        initial = gtsam.Values(self.frozen)
        initial.insert(isam.calculateEstimate())
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(relative_tolerance)
        optimizer = gtsam.LevenbergMarquardtOptimizer(self.graph, initial, params)
        values = optimizer.optimize()
        return BatchResult(values=values, seconds=time.perf_counter() - started, iterations=int(optimizer.iterations()),
                           factors=int(self.graph.size()), error_before=float(self.graph.error(initial)),
                           error_after=float(self.graph.error(values)))

