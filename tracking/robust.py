"""Robust losses ρ(r) and IRLS weights w(r) = ρ'(r)/r for template residuals r = E - M (unitless, ~[-1, 1]).

A one-sided *gate* (EVO's ``r >= 0.95``: an event where the map has nothing) gives weight 0 and a
constant loss ρ(gate), so the cost stays a continuous function of the pose.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from core.errors import ConfigError

RobustLoss = Literal["huber", "tukey", "none"]


def robust_loss(r: np.ndarray, kind: RobustLoss, scale: float, gate: float | None = None) -> np.ndarray:
    """Per-residual loss ρ(r) (same shape as r); ρ ≈ r²/2 near 0."""
    a = np.abs(r)
    if kind == "none":
        rho = 0.5 * r * r
    elif kind == "huber":
        rho = np.where(a <= scale, 0.5 * r * r, scale * (a - 0.5 * scale))
    elif kind == "tukey":
        c2 = scale * scale / 6.0
        rho = np.where(a <= scale, c2 * (1.0 - (1.0 - (r / scale) ** 2) ** 3), c2)
    else:
        raise ConfigError(f"robust loss must be 'huber', 'tukey' or 'none', got {kind!r}")
    if gate is not None:
        rho = np.where(r >= gate, robust_loss(np.array([gate]), kind, scale)[0], rho)
    return rho


def robust_weights(r: np.ndarray, kind: RobustLoss, scale: float, gate: float | None = None) -> np.ndarray:
    """IRLS weights w(r) = ρ'(r)/r in [0, 1] (same shape as r)."""
    a = np.abs(r)
    if kind == "none":
        w = np.ones_like(r)
    elif kind == "huber":
        w = np.minimum(1.0, scale / np.maximum(a, 1e-12))
    elif kind == "tukey":
        w = np.where(a <= scale, (1.0 - (r / scale) ** 2) ** 2, 0.0)
    else:
        raise ConfigError(f"robust loss must be 'huber', 'tukey' or 'none', got {kind!r}")
    if gate is not None:
        w = np.where(r >= gate, 0.0, w)
    return w
