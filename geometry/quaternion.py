"""The only place where quaternions are converted.

Quaternions at file boundaries are ordered (x, y, z, w), scalar last, as in TUM trajectories and
Rerun; :func:`quat_wxyz_to_xyzw` and :func:`quat_xyzw_to_wxyz` adapt formats that store w first.
A TUM row is ``tx ty tz qx qy qz qw`` describing ``T_world_body``.
"""

from __future__ import annotations

import numpy as np

from core.errors import InputError
from geometry.se3 import check_rigid, make_pose
from geometry.so3 import _require_trailing_shape

# Quaternions shorter than this cannot be normalised reliably
_MIN_NORM = 1e-12


def quat_wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder quaternions (..., 4) from (w, x, y, z) to (x, y, z, w)."""
    return np.roll(_require_trailing_shape(q_wxyz, (4,), "q_wxyz"), -1, axis=-1)


def quat_xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder quaternions (..., 4) from (x, y, z, w) to (w, x, y, z)."""
    return np.roll(_require_trailing_shape(q_xyzw, (4,), "q_xyzw"), 1, axis=-1)


def _normalised(q: np.ndarray, name: str) -> np.ndarray:
    if not np.all(np.isfinite(q)):
        raise InputError(f"{name} contains NaN or infinite values; fix the source data.")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < _MIN_NORM):
        raise InputError(
            f"{name} contains a zero-norm quaternion, which is no rotation; use (0, 0, 0, 1) for identity."
        )
    return q / norm


def quat_xyzw_to_rotation(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) in (x, y, z, w) order, normalised first."""
    q = _normalised(_require_trailing_shape(q_xyzw, (4,), "q_xyzw"), "q_xyzw")
    x, y, z, w = (q[..., i] for i in range(4))
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def rotation_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in (x, y, z, w) order of rotation matrices ``R`` (..., 3, 3), with w >= 0.

    Shepperd's method: the component with the largest magnitude is computed from the diagonal and
    the others are divided by it, so no square root of a small, cancellation-prone number is taken.
    """
    R = _require_trailing_shape(R, (3, 3), "R")
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    diagonal = np.diagonal(R, axis1=-2, axis2=-1)
    trace = diagonal.sum(axis=-1)
    # Pivot 0..2: |x|, |y| or |z| is largest; pivot 3: |w| is largest
    pivot = np.argmax(np.concatenate([diagonal, trace[:, None]], axis=-1), axis=-1)
    q = np.empty((len(R), 4))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        rows = pivot == i
        Ri = R[rows]
        # Each entry is 4 q_i times the component it names
        q[rows, i] = 1.0 + 2.0 * Ri[:, i, i] - trace[rows]
        q[rows, j] = Ri[:, i, j] + Ri[:, j, i]
        q[rows, k] = Ri[:, i, k] + Ri[:, k, i]
        q[rows, 3] = Ri[:, k, j] - Ri[:, j, k]
    rows = pivot == 3
    Rw = R[rows]
    q[rows, 0] = Rw[:, 2, 1] - Rw[:, 1, 2]
    q[rows, 1] = Rw[:, 0, 2] - Rw[:, 2, 0]
    q[rows, 2] = Rw[:, 1, 0] - Rw[:, 0, 1]
    q[rows, 3] = 1.0 + trace[rows]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    # q and -q are the same rotation; fix the sign so that outputs are comparable
    q *= np.where(q[:, 3:] < 0.0, -1.0, 1.0)
    return q.reshape(*batch, 4)


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """TUM rows (N, 7) = ``tx ty tz qx qy qz qw`` of rigid transforms ``T`` (N, 4, 4)."""
    T = check_rigid(T, name="T")
    if T.ndim != 3:
        raise InputError(f"T must be a stack of poses (N, 4, 4); got {T.shape}. Use T[None] for one pose.")
    return np.concatenate([T[:, :3, 3], rotation_to_quat_xyzw(T[:, :3, :3])], axis=-1)


def tum_to_pose(rows: np.ndarray) -> np.ndarray:
    """Rigid transforms (N, 4, 4) of TUM rows (N, 7) = ``tx ty tz qx qy qz qw`` (timestamp removed)."""
    rows = _require_trailing_shape(rows, (7,), "rows")
    if rows.ndim != 2:
        raise InputError(f"rows must have shape (N, 7) without the timestamp column; got {rows.shape}.")
    if not np.all(np.isfinite(rows[:, :3])):
        raise InputError("rows contains NaN or infinite translations; fix the source data.")
    return make_pose(quat_xyzw_to_rotation(rows[:, 3:]), rows[:, :3])
