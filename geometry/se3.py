"""Rigid transforms SE(3) as float64 (..., 4, 4) matrices.

``T_a_b`` maps coordinates in frame b to frame a: ``p_a = T_a_b @ p_b``. Tangent vectors are
``xi = (rho, phi)`` (..., 6): translation part first, then the rotation vector in radians.
Translations are in the caller's length unit (metres throughout the toolkit).
"""

from __future__ import annotations

import numpy as np

from core.errors import InputError
from geometry.so3 import (
    _require_trailing_shape,
    exp_so3,
    left_jacobian_inv_so3,
    left_jacobian_so3,
    log_so3,
)

_BOTTOM_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rigid transform (..., 4, 4) from rotations ``R`` (..., 3, 3) and translations ``t`` (..., 3).

    Leading dimensions of ``R`` and ``t`` broadcast against each other.
    """
    R = _require_trailing_shape(R, (3, 3), "R")
    t = _require_trailing_shape(t, (3,), "t")
    try:
        batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    except ValueError as exc:
        raise InputError(
            f"R {R.shape} and t {t.shape} have incompatible leading dimensions; give one pose per "
            "translation or a single R/t to broadcast."
        ) from exc
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Rigid transforms (..., 4, 4) of twists ``xi = (rho, phi)`` (..., 6)."""
    xi = _require_trailing_shape(xi, (6,), "xi")
    rho, phi = xi[..., :3], xi[..., 3:]
    t = (left_jacobian_so3(phi) @ rho[..., None])[..., 0]
    return make_pose(exp_so3(phi), t)


def log_se3(T: np.ndarray) -> np.ndarray:
    """Twists ``xi = (rho, phi)`` (..., 6) of rigid transforms ``T`` (..., 4, 4); |phi| lies in [0, π]."""
    T = _require_trailing_shape(T, (4, 4), "T")
    phi = log_so3(T[..., :3, :3])
    rho = (left_jacobian_inv_so3(phi) @ T[..., :3, 3, None])[..., 0]
    return np.concatenate([rho, phi], axis=-1)


def compose(T_a_b: np.ndarray, T_b_c: np.ndarray) -> np.ndarray:
    """``T_a_c = T_a_b @ T_b_c`` for (..., 4, 4) inputs with broadcasting leading dimensions."""
    T_a_b = _require_trailing_shape(T_a_b, (4, 4), "T_a_b")
    T_b_c = _require_trailing_shape(T_b_c, (4, 4), "T_b_c")
    return np.matmul(T_a_b, T_b_c)


def inverse(T_a_b: np.ndarray) -> np.ndarray:
    """Exact rigid inverse ``T_b_a`` (..., 4, 4) = [Rᵀ, -Rᵀ t]; assumes ``T_a_b`` is rigid."""
    T_a_b = _require_trailing_shape(T_a_b, (4, 4), "T_a_b")
    R_b_a = np.swapaxes(T_a_b[..., :3, :3], -1, -2)
    t_b_a = -(R_b_a @ T_a_b[..., :3, 3, None])[..., 0]
    return make_pose(R_b_a, t_b_a)


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Points ``p_a`` (N, 3) = ``T_a_b`` (4, 4) applied to points ``p_b`` (N, 3)."""
    T_a_b = _require_trailing_shape(T_a_b, (4, 4), "T_a_b")
    if T_a_b.ndim != 2:
        raise InputError(f"T_a_b must be a single (4, 4) pose; got {T_a_b.shape}. Loop or use compose().")
    p_b = _require_trailing_shape(p_b, (3,), "p_b")
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def _first_bad_index(bad: np.ndarray) -> str:
    """Describe where ``bad`` (batch shape, bool) first holds, for error messages."""
    if bad.ndim == 0:
        return ""
    return f" at index {tuple(int(i) for i in np.argwhere(bad)[0])}"


def check_rigid(T: np.ndarray, name: str = "pose", atol: float = 1e-6) -> np.ndarray:
    """Validate rigid transforms ``T`` (..., 4, 4) and return them as float64.

    Raises:
        InputError naming ``name`` if the shape is wrong, a value is not finite, the bottom row is not
        [0, 0, 0, 1], or the rotation block is not orthonormal with det +1, each within ``atol``.
    """
    T = _require_trailing_shape(T, (4, 4), name)
    batch_axes = (-2, -1)
    bad = ~np.all(np.isfinite(T), axis=batch_axes)
    if np.any(bad):
        raise InputError(f"{name} has NaN or infinite values{_first_bad_index(bad)}; fix the source data.")
    bad = np.max(np.abs(T[..., 3, :] - _BOTTOM_ROW), axis=-1) > atol
    if np.any(bad):
        raise InputError(
            f"{name} has a bottom row other than [0, 0, 0, 1]{_first_bad_index(bad)}; it must be a rigid "
            "homogeneous transform, not a projection or an affine map."
        )
    R = T[..., :3, :3]
    error = np.max(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)), axis=batch_axes)
    bad = error > atol
    if np.any(bad):
        raise InputError(
            f"{name} has a rotation block that is not orthonormal{_first_bad_index(bad)} "
            f"(max |RᵀR - I| = {np.max(error):.3g} > atol = {atol:g}); remove scale/shear or "
            "re-orthonormalise with geometry.project_to_so3."
        )
    bad = np.linalg.det(R) < 0.0
    if np.any(bad):
        raise InputError(
            f"{name} has a rotation block with determinant -1 (a reflection){_first_bad_index(bad)}; "
            "check the handedness of the source frame convention."
        )
    return T
