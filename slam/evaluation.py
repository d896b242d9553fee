"""Trajectory error against ground truth with evo (APE and RPE), for tests and benchmarks.

evo is a test/benchmark dependency (the ``test`` extra), imported lazily.
"""

from __future__ import annotations

import numpy as np

from treeslam.geometry import quat_from_se3


def _evo_trajectory(stamps: np.ndarray, poses: np.ndarray):
    from evo.core.trajectory import PoseTrajectory3D

    q = quat_from_se3(poses)  # x, y, z, w
    return PoseTrajectory3D(positions_xyz=poses[:, :3, 3], orientations_quat_wxyz=q[:, [3, 0, 1, 2]], timestamps=np.asarray(stamps, float))


def trajectory_errors(stamps, poses, truth_stamps, truth_poses, rpe_delta_m: float = 1.0, max_diff_s: float = 0.01) -> dict:
    """APE (translation, after an SE(3) Umeyama alignment) and RPE (translation per ``rpe_delta_m`` travelled), metres.

    Returns ``ape_rmse, ape_max, rpe_rmse``, ``matched`` (poses associated with truth within ``max_diff_s``)
    and ``alignment`` (4,4), the SE(3) that maps the estimate's frame onto the truth's.
    """
    from evo.core import metrics, sync
    from evo.core.metrics import PoseRelation, Unit

    ref = _evo_trajectory(np.asarray(truth_stamps), np.asarray(truth_poses))
    est = _evo_trajectory(np.asarray(stamps), np.asarray(poses))
    ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff_s)
    rotation, translation, _ = est.align(ref, correct_scale=False)
    ape = metrics.APE(PoseRelation.translation_part)
    ape.process_data((ref, est))
    alignment = np.eye(4)
    alignment[:3, :3], alignment[:3, 3] = rotation, translation
    out = {"ape_rmse": float(ape.get_statistic(metrics.StatisticsType.rmse)), "ape_max": float(ape.get_statistic(metrics.StatisticsType.max)),
           "matched": int(ref.num_poses), "alignment": alignment}
    try:
        rpe = metrics.RPE(PoseRelation.translation_part, delta=rpe_delta_m, delta_unit=Unit.meters, all_pairs=False)
        rpe.process_data((ref, est))
        out["rpe_rmse"] = float(rpe.get_statistic(metrics.StatisticsType.rmse))
    except Exception:  # too short a run for one delta
        out["rpe_rmse"] = float("nan")
    return out
