"""The depth planes of a DSI.

Layout (see docs/CONVENTIONS.md): plane index 0 is the FARTHEST plane and inverse depth grows with
the index. This is the layout of MC-EMVS/DERD-Net ``.npy`` DSIs built with inverse-depth planes, so
those files are read without flipping and argmax ties resolve to the far plane as in MC-EMVS.

Inverse spacing (the default, as in the papers): ``rho_k = 1/zmax + k (1/zmin - 1/zmax) / D``, so
``Z_0 = zmax`` and the nearest plane stops one step short of zmin. Linear spacing mirrors MC-EMVS's
linear build ``Z = zmin + j (zmax - zmin) / D`` (j = 0..D-1), stored far-first: ``Z_k = Z_{j = D-1-k}``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from core.errors import ConfigError

PlaneSpacing = Literal["inverse", "linear"]

MAX_PLANES = 512


@dataclass(frozen=True, eq=False)
class DepthPlanes:
    """D fronto-parallel planes of the reference view.

    Attributes:
        zmin_m, zmax_m: the depth range [m].
        num_planes: D.
        spacing: ``"inverse"`` (uniform in 1/Z) or ``"linear"`` (uniform in Z).
    """

    zmin_m: float
    zmax_m: float
    num_planes: int
    spacing: PlaneSpacing = "inverse"

    def __post_init__(self) -> None:
        zmin, zmax, d = float(self.zmin_m), float(self.zmax_m), self.num_planes
        for name, value in (("zmin_m", zmin), ("zmax_m", zmax)):
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(f"{name} must be a finite positive depth [m], got {name}={value}")
        if zmin >= zmax:
            raise ConfigError(f"zmin_m must be smaller than zmax_m, got zmin_m={zmin}, zmax_m={zmax}")
        if not isinstance(d, int | np.integer) or not 2 <= d <= MAX_PLANES:
            raise ConfigError(f"num_planes (D) must be an integer in [2, {MAX_PLANES}], got {d!r}")
        if self.spacing not in ("inverse", "linear"):
            raise ConfigError(f"plane spacing must be 'inverse' or 'linear', got {self.spacing!r}")
        object.__setattr__(self, "zmin_m", zmin)
        object.__setattr__(self, "zmax_m", zmax)
        object.__setattr__(self, "num_planes", int(d))

    @property
    def depths_m(self) -> np.ndarray:
        """(D,) float64 plane depths [m], farthest first."""
        return self.index_to_depth(np.arange(self.num_planes))

    def index_to_depth(self, index: np.ndarray) -> np.ndarray:
        """Depth [m] of (possibly fractional) plane indices, interpolated in the spacing's own unit."""
        k = np.asarray(index, dtype=np.float64)
        if self.spacing == "inverse":
            step = (1.0 / self.zmin_m - 1.0 / self.zmax_m) / self.num_planes
            return 1.0 / (1.0 / self.zmax_m + k * step)
        step = (self.zmax_m - self.zmin_m) / self.num_planes
        return self.zmin_m + (self.num_planes - 1 - k) * step

    def spacing_at(self, depth_m: np.ndarray) -> np.ndarray:
        """Distance [m] between neighbouring planes around depth_m (the depth resolution there)."""
        z = np.asarray(depth_m, dtype=np.float64)
        if self.spacing == "linear":
            return np.full_like(z, (self.zmax_m - self.zmin_m) / self.num_planes)
        step = (1.0 / self.zmin_m - 1.0 / self.zmax_m) / self.num_planes
        return z * z * step  # |dZ/d(rho)| * d(rho)
