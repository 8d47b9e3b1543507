"""The rotation group SO(3): hat/vee, exponential and logarithm maps, left Jacobians, projection.

Every function broadcasts over leading dimensions ``...``. Rotation vectors ``phi`` are axis times
angle, in radians. Rotation matrices are float64 ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np

from core.errors import InputError

# Below this angle (rad) closed-form coefficients such as sin(θ)/θ are replaced by their Taylor
# series: the closed forms divide by powers of θ, and the series truncated after θ⁴ is exact to
# better than 1e-18 here.
_SMALL_ANGLE = 1e-3

# Within this distance (rad) of π, log_so3 reads the axis from the symmetric part of R, because the
# skew part that carries sin(θ)·axis vanishes at π.
_NEAR_PI = 1e-2


def _require_trailing_shape(x: np.ndarray, trailing: tuple[int, ...], name: str) -> np.ndarray:
    """Return ``x`` as float64 after checking that its shape ends with ``trailing`` (package-internal)."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a numeric array; conversion to float64 failed: {exc}") from exc
    if arr.ndim < len(trailing) or arr.shape[arr.ndim - len(trailing) :] != trailing:
        dims = ", ".join(str(d) for d in trailing)
        raise InputError(f"{name} must have shape (..., {dims}); got {arr.shape}. Reshape it accordingly.")
    return arr


def _transpose(M: np.ndarray) -> np.ndarray:
    return np.swapaxes(M, -1, -2)


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of ``w`` (..., 3) -> (..., 3, 3), so that ``hat(w) @ v == cross(w, v)``."""
    w = _require_trailing_shape(w, (3,), "w")
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = np.zeros_like(x)
    rows = [
        np.stack([zero, -z, y], axis=-1),
        np.stack([z, zero, -x], axis=-1),
        np.stack([-y, x, zero], axis=-1),
    ]
    return np.stack(rows, axis=-2)


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`: (..., 3, 3) -> (..., 3). Reads only the lower-left skew entries."""
    W = _require_trailing_shape(W, (3, 3), "W")
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def _rodrigues_coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return sin(θ)/θ, (1 - cos θ)/θ² and (θ - sin θ)/θ³ for angles ``theta`` (...)."""
    small = theta < _SMALL_ANGLE
    t = np.where(small, 1.0, theta)  # placeholder keeps the unused closed-form branch finite
    t2 = theta * theta
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(t) / t)
    # 2 sin²(θ/2) equals 1 - cos θ without the cancellation of the latter
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * np.sin(0.5 * t) ** 2 / (t * t))
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (t - np.sin(t)) / t**3)
    return a, b, c


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of rotation vectors ``phi`` (..., 3) [rad], by Rodrigues' formula."""
    phi = _require_trailing_shape(phi, (3,), "phi")
    a, b, _ = _rodrigues_coefficients(np.linalg.norm(phi, axis=-1))
    W = hat(phi)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def left_jacobian_so3(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian J(phi) (..., 3, 3) of SO(3) for ``phi`` (..., 3); maps rho to t in exp_se3."""
    phi = _require_trailing_shape(phi, (3,), "phi")
    _, b, c = _rodrigues_coefficients(np.linalg.norm(phi, axis=-1))
    W = hat(phi)
    return np.eye(3) + b[..., None, None] * W + c[..., None, None] * (W @ W)


def left_jacobian_inv_so3(phi: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian (..., 3, 3) for ``phi`` (..., 3); valid for angles below 2π."""
    phi = _require_trailing_shape(phi, (3,), "phi")
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < _SMALL_ANGLE
    half = np.where(small, 1.0, 0.5 * theta)
    # d = (1 - (θ/2) cot(θ/2)) / θ²; the cotangent form stays finite at θ = π, unlike 1/sin θ
    closed = (1.0 - half * np.cos(half) / np.sin(half)) / (4.0 * half * half)
    t2 = theta * theta
    d = np.where(small, 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0, closed)
    W = hat(phi)
    return np.eye(3) - 0.5 * W + d[..., None, None] * (W @ W)


def _axis_near_pi(R: np.ndarray, sin_axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Rotation vectors (K, 3) for rotations R (K, 3, 3) whose angle ``theta`` (K,) is close to π."""
    # (R + Rᵀ)/2 - cos θ I = (1 - cos θ) a aᵀ; its column with the largest diagonal is the best
    # conditioned multiple of the axis a.
    B = 0.5 * (R + _transpose(R)) - np.cos(theta)[:, None, None] * np.eye(3)
    k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
    column = B[np.arange(len(B)), :, k]
    axis = column / np.linalg.norm(column, axis=-1, keepdims=True)
    # The symmetric part fixes a only up to sign; sin(θ)·a from the skew part decides it (at exactly π
    # both signs describe the same rotation).
    sign = np.where(np.sum(axis * sin_axis, axis=-1) < 0.0, -1.0, 1.0)
    return (sign * theta)[:, None] * axis


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) of rotation matrices ``R`` (..., 3, 3); the angle is in [0, π].

    Accurate for angles near 0 and near π. At exactly π the sign of the axis is arbitrary.
    """
    R = _require_trailing_shape(R, (3, 3), "R")
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    sin_axis = 0.5 * vee(R - _transpose(R))  # sin(θ) · axis
    sin_theta = np.linalg.norm(sin_axis, axis=-1)
    cos_theta = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    # atan2 stays accurate at both ends, where arccos(cos θ) loses half the digits
    theta = np.arctan2(sin_theta, cos_theta)
    small = theta < _SMALL_ANGLE
    near_pi = theta > np.pi - _NEAR_PI
    safe_sin = np.where(small | near_pi, 1.0, sin_theta)
    t2 = theta * theta
    scale = np.where(small, 1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0, theta / safe_sin)
    phi = scale[:, None] * sin_axis
    if np.any(near_pi):
        phi[near_pi] = _axis_near_pi(R[near_pi], sin_axis[near_pi], theta[near_pi])
    return phi.reshape(*batch, 3)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius norm, det +1) to each matrix ``M`` (..., 3, 3), via the SVD."""
    M = _require_trailing_shape(M, (3, 3), "M")
    U, _, Vt = np.linalg.svd(M)
    # Flipping the last singular direction turns a nearest reflection into the nearest rotation
    sign = np.where(np.linalg.det(U @ Vt) < 0.0, -1.0, 1.0)
    U[..., :, 2] *= sign[..., None]
    return U @ Vt
