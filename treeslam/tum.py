"""TUM trajectory files: one line per pose, ``stamp tx ty tz qx qy qz qw``.

Stamps are seconds; translations metres; the pose is the vehicle's base frame
in the world (or map) frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from treeslam.errors import InputError
from treeslam.geometry import quat_from_se3


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write stamps (N,) and poses (N,4,4) as a TUM file."""
    stamps = np.asarray(stamps, float)
    poses = np.asarray(poses, float).reshape(-1, 4, 4)
    if len(stamps) != len(poses):
        raise ValueError("stamps and poses differ in length")
    rows = np.column_stack([stamps, poses[:, :3, 3], quat_from_se3(poses)]) if len(poses) else np.zeros((0, 8))
    np.savetxt(path, rows, fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file into stamps (N,) seconds and poses (N,4,4)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"trajectory file not found: {path}")
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path}: not a TUM trajectory ({exc})") from None
    if rows.size == 0:
        raise InputError(f"{path}: trajectory is empty")
    if rows.shape[1] != 8:
        raise InputError(f"{path}: expected 8 columns (stamp tx ty tz qx qy qz qw), found {rows.shape[1]}")
    if not np.all(np.isfinite(rows)):
        raise InputError(f"{path}: trajectory holds NaN or inf values")
    from scipy.spatial.transform import Rotation

    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    poses[:, 3, 3] = 1.0
    return rows[:, 0], poses
