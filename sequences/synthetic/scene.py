"""Analytic textured 3D scenes for the event simulator, stored as flat arrays that numba loops over.

A :class:`Scene` is a struct of arrays over ``P`` primitives of three kinds:

* **rectangle** (``KIND_RECT``): ``centre + s u + t v`` for ``|s| <= half[0]``, ``|t| <= half[1]``;
  two-sided (roads, facades, walls, floors, signs);
* **box** (``KIND_BOX``): an oriented box ``centre + R_world_prim @ q`` with ``|q_k| <= half[k]``
  (cars, boxes, furniture);
* **cylinder** (``KIND_CYL``): radius ``half[0]`` around the local w axis (the third column of
  ``R_world_prim``), ``|q_w| <= half[2]``, closed by flat caps (poles, trunks, wheels, barrels).

Every primitive has a procedural texture (:class:`Texture`) that gives the **log intensity** of a hit
point from its local 2D surface coordinates in metres: block noise at several octaves (sums of random
rectangles, optionally rotated per octave), thresholded value noise (blobs with sharp edges) and one
structured pattern (window grids with frames and doors, road markings, tile grids). Edges are
anti-aliased over the pixel footprint, and octaves finer than a pixel fade out, so that distant
texture does not flicker. A directional light adds a per-face shading term (flat for planar faces).

World frame of the generators: **z up**, the ground at ``z = 0``. ``street_scene`` runs along +x
(the road centre is the line y = 0, +y is the left side of a car driving along +x);
``street_scene_along`` lays the same street along a ground track: the track is cut into straight
pieces, each built like ``street_scene`` in its own local frame (:attr:`SceneBuilder.frame`, pitched
with the piece's slope) and trimmed where it meets its neighbours; ``room_scene`` is centred on the
origin. Cameras follow OpenCV axes (x right, y down, z forward);
:func:`camera_pose_looking` builds ``T_world_cam`` from a position and a viewing direction.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from core.errors import ConfigError, InputError
from geometry.se3 import make_pose
from geometry.trajectory import Trajectory

KIND_RECT = 0
KIND_BOX = 1
KIND_CYL = 2
KIND_NAMES = ("rect", "box", "cylinder")
# keep(kind, centre (3,), R_world_prim (3, 3), half (3,)) -> bool, on world geometry
KeepFilter = Callable[[int, np.ndarray, np.ndarray, np.ndarray], bool]

PATTERN_NONE = 0
PATTERN_WINDOWS = 1
PATTERN_ROAD = 2
PATTERN_GRID = 3
_PATTERNS = {"none": PATTERN_NONE, "windows": PATTERN_WINDOWS, "road": PATTERN_ROAD, "grid": PATTERN_GRID}
# Parameters of each pattern, in the order they are packed into the texture row.
PATTERN_PARAMS = {
    "none": (),
    # a grid of windows: cell period (u, v) [m], window size (u, v) [m], grid origin (u, v) [m],
    # glass darkness (log), frame width [m], probability of a door in the lowest row, columns, rows.
    "windows": (
        "period_u",
        "period_v",
        "width",
        "height",
        "origin_u",
        "origin_v",
        "glass_amp",
        "frame_width",
        "door_prob",
        "n_cols",
        "n_rows",
    ),
    # road markings, u along the road, v across it (0 at the centre): dashed centre line and two
    # solid edge lines at |v| = edge_v; amp is the log brightness of the paint over the asphalt.
    "road": ("dash_length", "dash_period", "line_width", "edge_v", "amp"),
    # tile joints: lines of width line_width every period (u, v); amp is their log brightness.
    "grid": ("period_u", "period_v", "line_width", "amp"),
}

# Texture row layout (float64): see _pack_texture.
TEX_BASE = 0
TEX_BLOCKS_AMP = 1
TEX_CELL_U = 2
TEX_CELL_V = 3
TEX_OCTAVES = 4
TEX_RATIO = 5
TEX_GAIN = 6
TEX_BLOB_AMP = 7
TEX_BLOB_SCALE = 8
TEX_BLOB_THRESHOLD = 9
TEX_PATTERN = 10
TEX_PARAMS = 11
N_TEX = 24
MAX_OCTAVES = 6


@dataclass(frozen=True)
class Texture:
    """A procedural log-intensity texture over a primitive's local surface coordinates (metres).

    ``log I(s, t) = base + blocks + blobs + pattern``, where

    * ``blocks`` sums ``blocks_octaves`` layers of random-valued rectangular cells; the coarsest has
      cells of ``blocks_cell`` (u, v) metres and values uniform in ``±blocks_amp / 2``; each further
      layer scales the cells by ``blocks_ratio`` and the amplitude by ``blocks_gain``. With
      ``blocks_rotate`` each layer's grid is rotated by a random angle (edges of every orientation);
      a very long cell along one axis gives stripes.
    * ``blobs`` is ``blob_amp`` inside the regions where smooth value noise of feature size
      ``blob_scale`` [m] exceeds ``blob_threshold`` (sharp, curved edges), 0 elsewhere.
    * ``pattern`` is one of :data:`PATTERN_PARAMS` (``"windows"``, ``"road"``, ``"grid"``) with its
      parameters as a dict.
    """

    base: float = 0.0
    blocks_amp: float = 0.0
    blocks_cell: tuple[float, float] = (1.0, 1.0)
    blocks_octaves: int = 3
    blocks_ratio: float = 0.5
    blocks_gain: float = 0.7
    blocks_rotate: bool = False
    blob_amp: float = 0.0
    blob_scale: float = 1.0
    blob_threshold: float = 0.5
    pattern: Literal["none", "windows", "road", "grid"] = "none"
    pattern_params: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        values = [self.base, self.blocks_amp, self.blob_amp, self.blob_scale, self.blob_threshold]
        if not np.all(np.isfinite(values)) or not np.all(np.isfinite(self.blocks_cell)):
            raise ConfigError(f"Texture values must be finite, got {self}")
        if min(self.blocks_cell) <= 0 or self.blob_scale <= 0:
            raise ConfigError(
                f"Texture blocks_cell and blob_scale must be > 0 m, got {self.blocks_cell}, {self.blob_scale}"
            )
        if not 0 <= int(self.blocks_octaves) <= MAX_OCTAVES:
            raise ConfigError(
                f"Texture blocks_octaves must lie in [0, {MAX_OCTAVES}], got {self.blocks_octaves}"
            )
        if not 0 < self.blocks_ratio < 1:
            raise ConfigError(f"Texture blocks_ratio must lie in (0, 1), got {self.blocks_ratio}")
        if self.pattern not in _PATTERNS:
            raise ConfigError(f"Texture pattern must be one of {sorted(_PATTERNS)}, got {self.pattern!r}")
        names = PATTERN_PARAMS[self.pattern]
        missing = [n for n in names if n not in self.pattern_params]
        extra = [n for n in self.pattern_params if n not in names]
        if missing or extra:
            raise ConfigError(
                f"Texture pattern {self.pattern!r} needs parameters {list(names)}; "
                f"missing {missing}, unknown {extra}"
            )

    @classmethod
    def uniform(cls, level: float) -> Texture:
        """A flat surface of constant log intensity ``level``."""
        return cls(base=float(level))


def _pack_texture(tex: Texture) -> np.ndarray:
    row = np.zeros(N_TEX)
    row[TEX_BASE] = tex.base
    row[TEX_BLOCKS_AMP] = tex.blocks_amp
    row[TEX_CELL_U], row[TEX_CELL_V] = tex.blocks_cell
    row[TEX_OCTAVES] = int(tex.blocks_octaves)
    row[TEX_RATIO] = tex.blocks_ratio
    row[TEX_GAIN] = tex.blocks_gain
    row[TEX_BLOB_AMP] = tex.blob_amp
    row[TEX_BLOB_SCALE] = tex.blob_scale
    row[TEX_BLOB_THRESHOLD] = tex.blob_threshold
    row[TEX_PATTERN] = _PATTERNS[tex.pattern]
    for i, name in enumerate(PATTERN_PARAMS[tex.pattern]):
        row[TEX_PARAMS + i] = float(tex.pattern_params[name])
    return row


@dataclass(frozen=True, eq=False)
class Scene:
    """Primitives as a struct of arrays (``P`` primitives); build one with :class:`SceneBuilder`.

    Attributes:
        kind: (P,) int64, ``KIND_RECT``, ``KIND_BOX`` or ``KIND_CYL``.
        centre: (P, 3) float64 world position [m].
        R_world_prim: (P, 3, 3) float64; columns are the local axes u, v, w in the world frame
            (w is a rectangle's normal and a cylinder's axis).
        half: (P, 3) float64 half extents [m] along u, v, w (rectangle: w = 0; cylinder: radius in
            u and v).
        texture: (P, N_TEX) float64 packed :class:`Texture` rows.
        seed: (P,) int64 texture seeds.
        octaves: (P, MAX_OCTAVES, 4) float64 per block octave: cos, sin of the grid rotation and
            the grid offset (u, v) in cells.
        shade: (P, 6) float64 log shading of the faces with outward normal -u, +u, -v, +v, -w, +w.
        light_local: (P, 3) float64 direction towards the light in each primitive's local frame
            (for the curved side of cylinders).
        ambient: ambient fraction of the light, in (0, 1].
        sky_log: log intensity where no primitive is hit.
    """

    kind: np.ndarray
    centre: np.ndarray
    R_world_prim: np.ndarray
    half: np.ndarray
    texture: np.ndarray
    seed: np.ndarray
    octaves: np.ndarray
    shade: np.ndarray
    light_local: np.ndarray
    ambient: float
    sky_log: float

    def __post_init__(self) -> None:
        p = len(self.kind)
        shapes = {
            "centre": (p, 3),
            "R_world_prim": (p, 3, 3),
            "half": (p, 3),
            "texture": (p, N_TEX),
            "seed": (p,),
            "octaves": (p, MAX_OCTAVES, 4),
            "shade": (p, 6),
            "light_local": (p, 3),
        }
        for name, shape in shapes.items():
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.int64 if name == "seed" else np.float64)
            if arr.shape != shape:
                raise InputError(f"Scene.{name} must have shape {shape} for {p} primitives, got {arr.shape}")
            if name != "seed" and not np.all(np.isfinite(arr)):
                raise InputError(f"Scene.{name} has NaN or infinite values")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        kind = np.ascontiguousarray(self.kind, dtype=np.int64)
        if p and (kind.min() < 0 or kind.max() > 2):
            raise InputError("Scene.kind must hold 0 (rect), 1 (box) or 2 (cylinder)")
        kind.flags.writeable = False
        object.__setattr__(self, "kind", kind)
        if not 0 < self.ambient <= 1:
            raise InputError(f"Scene.ambient must lie in (0, 1], got {self.ambient}")

    def __len__(self) -> int:
        return len(self.kind)

    def __repr__(self) -> str:
        counts = ", ".join(f"{np.count_nonzero(self.kind == k)} {n}" for k, n in enumerate(KIND_NAMES))
        return f"Scene({len(self)} primitives: {counts})"


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise InputError(f"{name} must be a finite non-zero 3-vector, got {v.tolist()}")
    return v / n


def _perpendicular(w: np.ndarray) -> np.ndarray:
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = helper - w * (helper @ w)
    return u / np.linalg.norm(u)


def rot_z(yaw: float) -> np.ndarray:
    """Rotation (3, 3) by ``yaw`` [rad] about the world z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class SceneBuilder:
    """Collects primitives and packs them into a :class:`Scene`.

    Args:
        seed: seeds the per-primitive texture seeds and block-grid rotations/offsets.
        light_dir: direction towards the light in the world frame (default: a high sun).
        ambient: ambient fraction of the light; faces turned away from the light get ``log(ambient)``.
        sky_log: log intensity of rays that hit nothing.
    """

    def __init__(
        self,
        seed: int = 0,
        light_dir: tuple[float, float, float] = (0.4, 0.3, 0.85),
        ambient: float = 0.45,
        sky_log: float = 1.2,
    ) -> None:
        self._rng = np.random.default_rng(seed)
        self._light = _unit(light_dir, "light_dir")
        self._ambient = float(ambient)
        self._sky = float(sky_log)
        self._rows: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, Texture]] = []
        self._frame: np.ndarray | None = None
        self._keep: KeepFilter | None = None
        self._group_depth = 0

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def frame(self) -> np.ndarray | None:
        """``T_world_local`` (4, 4) applied to the centres and axes of primitives added from now on.

        None (the default) adds them in world coordinates untouched, bit for bit.
        """
        return self._frame

    @frame.setter
    def frame(self, T_world_local) -> None:
        if T_world_local is None:
            self._frame = None
            return
        T = np.asarray(T_world_local, dtype=np.float64)
        R = T[:3, :3] if T.shape == (4, 4) else None
        if (
            R is None
            or not np.all(np.isfinite(T))
            or np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6
            or np.linalg.det(R) < 0
            or np.any(T[3] != (0.0, 0.0, 0.0, 1.0))
        ):
            raise InputError("SceneBuilder.frame must be a rigid (4, 4) transform T_world_local or None")
        self._frame = T.copy()

    @property
    def keep(self) -> KeepFilter | None:
        """Filter ``keep(kind, centre, R_world_prim, half) -> bool`` on the world geometry of new primitives.

        A primitive it rejects is not added; inside :meth:`group` one rejected part drops the whole
        group (a car without its wheels would float). None (the default) keeps everything.
        """
        return self._keep

    @keep.setter
    def keep(self, keep: KeepFilter | None) -> None:
        if keep is not None and not callable(keep):
            raise InputError(f"SceneBuilder.keep must be callable or None, got {type(keep).__name__}")
        self._keep = keep

    @contextmanager
    def group(self) -> Iterator[SceneBuilder]:
        """Primitives added in this block are kept or dropped together by :attr:`keep`."""
        start = len(self._rows)
        self._group_depth += 1
        try:
            yield self
        finally:
            self._group_depth -= 1
        if self._group_depth == 0 and self._keep is not None:
            if not all(self._keep(k, c, R, h) for k, c, R, h, _ in self._rows[start:]):
                del self._rows[start:]

    def add_rect(
        self, centre, axis_u, axis_v, half_u: float, half_v: float, texture: Texture
    ) -> SceneBuilder:
        """A rectangle ``centre + s axis_u + t axis_v``, |s| <= half_u, |t| <= half_v.

        ``axis_v`` is orthogonalised against ``axis_u``; the normal is ``axis_u x axis_v``.
        """
        u = _unit(axis_u, "axis_u")
        v = np.asarray(axis_v, dtype=np.float64) - u * (u @ np.asarray(axis_v, dtype=np.float64))
        v = _unit(v, "axis_v (orthogonal part)")
        R = np.stack([u, v, np.cross(u, v)], axis=1)
        return self._add(KIND_RECT, centre, R, (half_u, half_v, 0.0), texture)

    def add_box(
        self, centre, half_extents, texture: Texture, R_world_box=None, yaw: float = 0.0
    ) -> SceneBuilder:
        """An oriented box of half extents (3,) [m]; orientation ``R_world_box`` (3, 3) or a yaw about z."""
        R = rot_z(yaw) if R_world_box is None else np.asarray(R_world_box, dtype=np.float64)
        if R.shape != (3, 3) or np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 or np.linalg.det(R) < 0:
            raise InputError("R_world_box must be a (3, 3) rotation matrix")
        return self._add(KIND_BOX, centre, R, half_extents, texture)

    def add_cylinder(
        self,
        centre,
        radius: float,
        half_height: float,
        texture: Texture,
        axis=(0.0, 0.0, 1.0),
        seam_dir=None,
    ) -> SceneBuilder:
        """A closed cylinder around ``axis`` (default vertical) through ``centre``.

        The side's texture coordinate ``radius * angle`` wraps at the seam, which faces ``seam_dir``
        (a world direction, default arbitrary): point it away from where the cameras look from.
        """
        w = _unit(axis, "axis")
        u = _perpendicular(w)
        if seam_dir is not None:
            d = np.asarray(seam_dir, dtype=np.float64).reshape(3)
            d = d - w * (d @ w)
            if np.linalg.norm(d) > 1e-9:
                u = -d / np.linalg.norm(d)
        R = np.stack([u, np.cross(w, u), w], axis=1)
        return self._add(KIND_CYL, centre, R, (radius, radius, half_height), texture)

    def _add(self, kind: int, centre, R: np.ndarray, half, texture: Texture) -> SceneBuilder:
        c = np.asarray(centre, dtype=np.float64).reshape(3)
        h = np.asarray(half, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(h))) or np.any(h < 0):
            raise InputError(f"{KIND_NAMES[kind]}: centre and extents must be finite, extents >= 0")
        if (kind != KIND_RECT and np.any(h <= 0)) or (kind == KIND_RECT and np.any(h[:2] <= 0)):
            raise InputError(f"{KIND_NAMES[kind]} extents must be > 0, got {h.tolist()}")
        if not isinstance(texture, Texture):
            raise InputError(f"texture must be a Texture, got {type(texture).__name__}")
        if self._frame is not None:
            c = self._frame[:3, :3] @ c + self._frame[:3, 3]
            R = self._frame[:3, :3] @ R
        if self._group_depth == 0 and self._keep is not None and not self._keep(kind, c, R, h):
            return self
        self._rows.append((kind, c, R, h, texture))
        return self

    def build(self) -> Scene:
        p = len(self._rows)
        kind = np.array([r[0] for r in self._rows], dtype=np.int64)
        centre = np.array([r[1] for r in self._rows], dtype=np.float64).reshape(p, 3)
        R = np.array([r[2] for r in self._rows], dtype=np.float64).reshape(p, 3, 3)
        half = np.array([r[3] for r in self._rows], dtype=np.float64).reshape(p, 3)
        tex = np.array([_pack_texture(r[4]) for r in self._rows]).reshape(p, N_TEX)
        seed = self._rng.integers(0, 2**31 - 1, size=p, dtype=np.int64)
        octaves = np.zeros((p, MAX_OCTAVES, 4))
        angle = self._rng.uniform(-np.pi, np.pi, size=(p, MAX_OCTAVES))
        rotate = np.array([r[4].blocks_rotate for r in self._rows], dtype=bool)
        angle[~rotate] = 0.0
        octaves[:, :, 0] = np.cos(angle)
        octaves[:, :, 1] = np.sin(angle)
        octaves[:, :, 2:] = self._rng.uniform(0.0, 1.0, size=(p, MAX_OCTAVES, 2))
        light_local = np.einsum("pji,j->pi", R, self._light)  # R^T @ light
        normals = np.array([-1.0, 1.0])
        lit = np.maximum(0.0, light_local[:, :, None] * normals[None, None, :]).reshape(p, 6)
        shade = np.log(self._ambient + (1.0 - self._ambient) * lit)
        return Scene(kind, centre, R, half, tex, seed, octaves, shade, light_local, self._ambient, self._sky)


def camera_pose_looking(position, forward, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_cam`` (4, 4) of an OpenCV camera at ``position`` looking along ``forward``.

    The camera's z axis is ``forward``, its y axis points away from ``up`` (image "down"), x = y × z.
    """
    z = _unit(forward, "forward")
    up_v = _unit(up, "up")
    y = -(up_v - z * (z @ up_v))
    y = _unit(y, "up (orthogonal to forward)")
    x = np.cross(y, z)
    return make_pose(np.stack([x, y, z], axis=1), np.asarray(position, dtype=np.float64))


# --------------------------------------------------------------------------------------------------
# Scene generators


def _facade_texture(rng: np.random.Generator, width: float, height: float, origin_u: float) -> Texture:
    period_u = rng.uniform(2.4, 3.6)
    period_v = rng.uniform(2.9, 3.5)
    n_cols = max(1, int((width - 1.0) // period_u))
    n_rows = max(1, int((height - 0.8) // period_v))
    margin = 0.5 * (width - n_cols * period_u)
    return Texture(
        base=rng.uniform(-0.6, 0.6),
        blocks_amp=rng.uniform(0.25, 0.5),
        blocks_cell=(rng.uniform(3.0, 7.0), rng.uniform(2.0, 5.0)),
        blocks_octaves=4,
        blocks_ratio=0.43,
        blocks_gain=0.75,
        blob_amp=rng.choice([0.0, rng.uniform(-0.35, 0.35)]),
        blob_scale=rng.uniform(1.0, 3.0),
        blob_threshold=rng.uniform(0.55, 0.7),
        pattern="windows",
        pattern_params={
            "period_u": period_u,
            "period_v": period_v,
            "width": period_u * rng.uniform(0.4, 0.6),
            "height": period_v * rng.uniform(0.4, 0.55),
            "origin_u": origin_u + margin,
            "origin_v": 0.3,
            "glass_amp": rng.uniform(0.6, 1.1),
            "frame_width": rng.uniform(0.06, 0.15),
            "door_prob": 0.3,
            "n_cols": n_cols,
            "n_rows": n_rows,
        },
    )


def _object_texture(rng: np.random.Generator, cell: float, rotate: bool = True) -> Texture:
    return Texture(
        base=rng.uniform(-0.8, 0.6),
        blocks_amp=rng.uniform(0.5, 1.0),
        blocks_cell=(cell * rng.uniform(0.7, 1.4), cell * rng.uniform(0.7, 1.4)),
        blocks_octaves=3,
        blocks_ratio=0.45,
        blocks_gain=0.7,
        blocks_rotate=rotate,
        blob_amp=rng.uniform(-0.5, 0.5),
        blob_scale=cell * rng.uniform(0.5, 1.0),
        blob_threshold=rng.uniform(0.5, 0.65),
    )


def _add_car(
    b: SceneBuilder, rng: np.random.Generator, x: float, y: float, yaw: float, z: float = 0.0
) -> None:
    length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)
    R = rot_z(yaw)
    fwd, left = R[:, 0], R[:, 1]
    paint = Texture(
        base=rng.uniform(-1.0, 0.8),
        blocks_amp=0.25,
        blocks_cell=(1.2, 0.5),
        blocks_octaves=2,
        blob_amp=rng.uniform(-0.3, 0.3),
        blob_scale=0.6,
        blob_threshold=0.65,
    )
    base = np.array([x, y, z])
    b.add_box(base + np.array([0.0, 0.0, 0.65]), (length / 2, width / 2, 0.4), paint, R_world_box=R)
    cabin = Texture(base=-1.0, blocks_amp=0.5, blocks_cell=(0.8, 0.35), blocks_octaves=2, blocks_rotate=True)
    off = rng.uniform(-0.4, 0.1)
    b.add_box(
        base + off * fwd + [0, 0, 1.3],
        (length * rng.uniform(0.24, 0.3), width / 2 - 0.08, 0.26),
        cabin,
        R_world_box=R,
    )
    tyre = Texture(base=-1.4, blocks_amp=0.4, blocks_cell=(0.15, 0.15), blocks_octaves=1, blocks_rotate=True)
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = base + sx * (length / 2 - 0.8) * fwd + sy * (width / 2 - 0.05) * left + [0, 0, 0.32]
            b.add_cylinder(c, 0.32, 0.1, tyre, axis=left)


@dataclass(frozen=True)
class _StreetStyle:
    """Cross-section and furniture of a street (see :func:`street_scene` for the meaning)."""

    road_half_width_m: float = 4.5
    sidewalk_width_m: float = 3.0
    building_height_m: tuple[float, float] = (8.0, 22.0)
    car_density: float = 0.6
    pole_spacing_m: float = 18.0
    tree_prob: float = 0.5

    def __post_init__(self) -> None:
        if not self.road_half_width_m > 0 or not self.sidewalk_width_m > 0:
            raise ConfigError("street_scene: length_m, road_half_width_m and sidewalk_width_m must be > 0")
        if not 0 <= self.car_density <= 1 or not 0 <= self.tree_prob <= 1 or not self.pole_spacing_m > 0:
            raise ConfigError(
                "street_scene: car_density and tree_prob must lie in [0, 1], pole_spacing_m > 0"
            )
        lo, hi = self.building_height_m
        if not 0 < lo <= hi:
            raise ConfigError(f"street_scene: building_height_m must be 0 < min <= max, got {(lo, hi)}")


def _street_segment(
    b: SceneBuilder,
    rng: np.random.Generator,
    style: _StreetStyle,
    road_x: tuple[float, float],
    ground_x: dict[float, tuple[float, float]],
    object_x: dict[float, tuple[float, float]],
    *,
    clip_buildings: bool = False,
    close_end: bool = True,
    ground_z: float = 0.0,
    keep: KeepFilter | None = None,
) -> None:
    """Add one straight street to ``b`` in its local frame (:attr:`SceneBuilder.frame`): road along +x
    at z = ``ground_z`` centred on y = 0, +y the left side.

    Args:
        road_x: (x0, x1) [m] of the road surface.
        ground_x: per side (-1.0 right, +1.0 left) the (x0, x1) [m] of sidewalk and kerb.
        object_x: per side the (x0, x1) [m] over which buildings, cars and poles are laid out.
        clip_buildings: cut the last building of a side at its x1 (else it overshoots, as in
            :func:`street_scene`).
        close_end: a building across the street at the road's x1.
        keep: :attr:`SceneBuilder.keep` for everything but road, sidewalks and kerbs.
    """
    rw = style.road_half_width_m
    sw = style.sidewalk_width_m
    ps = style.pole_spacing_m
    ex, ey, ez = np.eye(3)
    road = Texture(
        base=-0.45,
        blocks_amp=0.2,
        blocks_cell=(0.9, 0.9),
        blocks_octaves=3,
        blocks_ratio=0.4,
        blocks_rotate=True,
        blob_amp=-0.3,
        blob_scale=1.5,
        blob_threshold=0.62,
        pattern="road",
        pattern_params={
            "dash_length": 3.0,
            "dash_period": 9.0,
            "line_width": 0.15,
            "edge_v": rw - 0.35,
            "amp": 1.3,
        },
    )
    x0, x1 = road_x
    b.keep = None
    b.add_rect(((x0 + x1) / 2, 0.0, ground_z), ex, ey, (x1 - x0) / 2, rw, road)
    kerb_h = 0.14
    for side in (-1.0, 1.0):
        b.keep = None
        walk = Texture(
            base=rng.uniform(-0.3, 0.2),
            blocks_amp=0.2,
            blocks_cell=(2.0, 2.0),
            blocks_octaves=3,
            blob_amp=-0.25,
            blob_scale=1.0,
            blob_threshold=0.65,
            pattern="grid",
            pattern_params={"period_u": 0.6, "period_v": 0.6, "line_width": 0.03, "amp": -0.35},
        )
        ga, gb = ground_x[side]
        yc = side * (rw + sw / 2)
        b.add_rect(((ga + gb) / 2, yc, ground_z + kerb_h), ex, ey, (gb - ga) / 2, sw / 2, walk)
        kerb = Texture(base=0.3, blocks_amp=0.3, blocks_cell=(1.0, 1.0), blocks_octaves=2)
        b.add_rect(((ga + gb) / 2, side * rw, ground_z + kerb_h / 2), ex, ez, (gb - ga) / 2, kerb_h / 2, kerb)
        b.keep = keep
        oa, ob = object_x[side]
        # buildings
        x = oa
        front = rw + sw
        prev_y = None
        while x < ob:
            width = rng.uniform(8.0, 26.0)
            height = rng.uniform(*style.building_height_m)
            setback = front + rng.choice([0.0, 0.0, rng.uniform(0.5, 3.0)])
            if clip_buildings:
                width = min(width, ob - x)
                if width < 1.0:
                    break
            y_face = side * setback
            xc = x + width / 2
            tex = _facade_texture(rng, width, height, origin_u=-width / 2)
            # u along +x, v up; the facade's normal is irrelevant (two-sided)
            b.add_rect((xc, y_face, ground_z + height / 2), ex, ez, width / 2, height / 2, tex)
            if prev_y is not None and abs(prev_y - y_face) > 1e-6:
                # side wall closing the step between two setbacks
                ya, yb = sorted((abs(prev_y), abs(y_face)))
                wall = _object_texture(rng, 2.0, rotate=False)
                b.add_rect(
                    (x, side * (ya + yb) / 2, ground_z + height / 2), ey, ez, (yb - ya) / 2, height / 2, wall
                )
            # the ground strip between sidewalk and a set-back facade
            if setback > front + 1e-6:
                strip = _object_texture(rng, 1.0)
                b.add_rect(
                    (xc, side * (front + setback) / 2, ground_z + kerb_h),
                    ex,
                    ey,
                    width / 2,
                    (setback - front) / 2,
                    strip,
                )
            prev_y = y_face
            x += width
        # parked cars along the kerb
        x = oa + rng.uniform(0.0, 4.0)
        while x < ob - 5.0:
            slot = rng.uniform(5.2, 6.5)
            if rng.random() < style.car_density:
                yaw = 0.0 if side < 0 else np.pi
                with b.group():
                    _add_car(b, rng, x + slot / 2, side * (rw - 1.25), yaw + rng.normal(0.0, 0.03), ground_z)
            x += slot
        # poles, lamps, signs, trees, bins
        x = oa + rng.uniform(0.0, ps)
        while x < ob:
            y_pole = side * (rw + 0.6)
            h = rng.uniform(3.5, 8.0)
            r = rng.uniform(0.05, 0.14)
            metal = Texture(
                base=rng.uniform(-1.0, 0.3), blocks_amp=0.4, blocks_cell=(0.3, h / 3), blocks_octaves=2
            )
            with b.group():
                b.add_cylinder((x, y_pole, ground_z + h / 2), r, h / 2, metal)
                if rng.random() < 0.5:
                    b.add_box(
                        (x, y_pole - side * 0.5, ground_z + h), (0.25, 0.6, 0.1), _object_texture(rng, 0.3)
                    )
                else:
                    sign = Texture(
                        base=rng.uniform(-0.5, 0.9), blocks_amp=1.2, blocks_cell=(0.3, 0.3), blocks_octaves=1
                    )
                    b.add_rect((x - 0.05, y_pole, ground_z + h - 0.5), ey, ez, 0.35, 0.35, sign)
            if rng.random() < style.tree_prob:
                xt = x + ps / 2
                trunk = Texture(base=-0.9, blocks_amp=0.5, blocks_cell=(0.2, 0.5), blocks_octaves=3)
                ht = rng.uniform(2.5, 3.5)
                with b.group():
                    b.add_cylinder((xt, y_pole, ground_z + ht / 2), rng.uniform(0.12, 0.22), ht / 2, trunk)
                    leaves = Texture(
                        base=rng.uniform(-0.9, -0.2),
                        blocks_amp=0.6,
                        blocks_cell=(0.5, 0.5),
                        blocks_octaves=3,
                        blocks_rotate=True,
                        blob_amp=0.7,
                        blob_scale=0.5,
                        blob_threshold=0.55,
                    )
                    for _ in range(2):
                        s = rng.uniform(1.0, 1.8)
                        c = (
                            xt + rng.normal(0, 0.3),
                            y_pole + rng.normal(0, 0.3),
                            ground_z + ht + s * rng.uniform(0.6, 1.0),
                        )
                        b.add_box(
                            c, (s, s * rng.uniform(0.8, 1.0), s * 0.8), leaves, yaw=rng.uniform(0, np.pi)
                        )
            if rng.random() < 0.4:
                xb = x + rng.uniform(2.0, 6.0)
                b.add_box(
                    (xb, side * (rw + 1.2), ground_z + kerb_h + 0.45),
                    (0.3, 0.3, 0.45),
                    _object_texture(rng, 0.25),
                    yaw=rng.uniform(0, 1),
                )
            x += ps * rng.uniform(0.7, 1.3)
    if close_end:
        # a building closing the street beyond its end
        half_w = rw + sw + 20.0
        end = _facade_texture(rng, 2 * half_w, 25.0, origin_u=-half_w)
        b.add_rect((x1, 0.0, ground_z + 12.5), ey, ez, half_w, 12.5, end)
    b.keep = None


def street_scene(
    seed: int = 0,
    length_m: float = 150.0,
    road_half_width_m: float = 4.5,
    sidewalk_width_m: float = 3.0,
    building_height_m: tuple[float, float] = (8.0, 22.0),
    car_density: float = 0.6,
    pole_spacing_m: float = 18.0,
    tree_prob: float = 0.5,
) -> Scene:
    """A DSEC-like street along +x from x = 0 to x = ``length_m`` (world z up, road at z = 0).

    The road (with markings) spans |y| <= ``road_half_width_m``; raised sidewalks follow, then rows
    of buildings with windowed facades (doors in the lowest row), random widths, setbacks and
    heights on both sides, and a building that closes the street beyond its end. Parked cars stand
    along both kerbs (``car_density`` is the fraction of occupied slots), poles with lamps or signs
    and trees (trunk and a crown of boxes) on the sidewalks, and bins and bollards in between. A
    camera 1.4 m above the road centre sees these objects at about 4 to 50 m.
    """
    if not length_m > 0:
        raise ConfigError("street_scene: length_m, road_half_width_m and sidewalk_width_m must be > 0")
    style = _StreetStyle(
        road_half_width_m, sidewalk_width_m, tuple(building_height_m), car_density, pole_spacing_m, tree_prob
    )
    rng = np.random.default_rng(seed)
    b = SceneBuilder(seed=int(rng.integers(2**31)), light_dir=(0.5, -0.4, 0.75), sky_log=1.3)
    x0, x1 = -40.0, length_m + 60.0
    ranges = {-1.0: (x0, x1), 1.0: (x0, x1)}
    _street_segment(b, rng, style, (x0, x1), ranges, ranges)
    return b.build()


def simplify_path(
    path_xyz: np.ndarray,
    tolerance_m: float = 1.0,
    vertical_tolerance_m: float = 0.1,
    min_piece_m: float = 8.0,
) -> np.ndarray:
    """Vertices (K, 3) of a polyline that follows ``path_xyz`` (N, 3) [m] (z up) with few straight pieces.

    Douglas–Peucker keeps every point within ``tolerance_m`` horizontally and about
    ``vertical_tolerance_m`` vertically of the polyline (z is scaled by their ratio, so a road that
    follows the pieces stays under a camera that follows the path); then vertices are removed, the
    one that bends the polyline least first, until every piece is at least ``min_piece_m`` long
    (which may exceed the tolerances on tight wiggles). The first and last points are always kept.
    """
    p = np.asarray(path_xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2 or not np.all(np.isfinite(p)):
        raise InputError(f"path_xyz must be a finite (N, 3) array with N >= 2, got shape {p.shape}")
    if not tolerance_m > 0 or not vertical_tolerance_m > 0 or not min_piece_m >= 0:
        raise ConfigError("simplify_path: tolerance_m and vertical_tolerance_m must be > 0, min_piece_m >= 0")
    q = p * np.array([1.0, 1.0, tolerance_m / vertical_tolerance_m])
    keep = np.zeros(len(q), dtype=bool)
    keep[[0, -1]] = True
    stack = [(0, len(q) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, d = q[i], q[j] - q[i]
        rel = q[i + 1 : j] - a
        n2 = d @ d
        if n2 > 1e-18:
            t = np.clip(rel @ d / n2, 0.0, 1.0)
            dist = np.linalg.norm(rel - t[:, None] * d, axis=1)
        else:
            dist = np.linalg.norm(rel, axis=1)
        k = int(np.argmax(dist))
        if dist[k] > tolerance_m:
            m = i + 1 + k
            keep[m] = True
            stack += [(i, m), (m, j)]
    idx = list(np.flatnonzero(keep))
    while len(idx) > 2:
        lengths = np.linalg.norm(np.diff(p[idx, :2], axis=0), axis=1)
        short = int(np.argmin(lengths))
        if lengths[short] >= min_piece_m:
            break
        # drop the interior vertex at either end of the shortest piece whose removal deviates least
        candidates = [v for v in (short, short + 1) if 0 < v < len(idx) - 1]
        cost = []
        for v in candidates:
            a, c = q[idx[v - 1]], q[idx[v + 1]]
            d = c - a
            t = np.clip((q[idx[v]] - a) @ d / max(d @ d, 1e-18), 0.0, 1.0)
            cost.append(np.linalg.norm(q[idx[v]] - a - t * d))
        del idx[candidates[int(np.argmin(cost))]]
    return p[idx]


def _piece_frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``T_world_local`` (4, 4): origin a, x along a -> b (with its slope), z the up direction tilted back."""
    x = (b - a) / np.linalg.norm(b - a)
    z = np.array([0.0, 0.0, 1.0]) - x * x[2]
    z /= np.linalg.norm(z)
    return make_pose(np.stack([x, np.cross(z, x), z], axis=1), a)


def _footprint_hits_corridor(
    centre: np.ndarray,
    R: np.ndarray,
    half: np.ndarray,
    corridor: tuple[np.ndarray, np.ndarray, float, float, float],
) -> bool:
    """Whether the ground-plane shadow of a primitive's box overlaps a corridor rectangle.

    The shadow of a box is the zonogon ``c + sum_j s_j g_j`` (|s_j| <= 1, g_j its half axes in xy),
    so a separating-axis test over the corridor's two axes and the g_j's normals is exact.
    """
    origin, axis, a, b, w = corridor
    g = (R * half[None, :])[:2].T  # (3, 2) half axes projected to the ground
    normal = np.array([-axis[1], axis[0]])
    centre_c = origin + axis * (a + b) / 2
    axes = [axis, normal] + [np.array([-v[1], v[0]]) / n for v in g if (n := np.hypot(*v)) > 1e-9]
    d = centre[:2] - centre_c
    for n in axes:
        reach = np.abs(g @ n).sum() + abs(n @ axis) * (b - a) / 2 + abs(n @ normal) * w
        if abs(n @ d) > reach:
            return False
    return True


def _resample_track(xy: np.ndarray, step_m: float) -> np.ndarray:
    """Points (M, 2) along the polyline ``xy`` (N, 2) about ``step_m`` apart, both ends kept."""
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    if s[-1] < 1e-9:
        return xy[[0, -1]]
    t = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step_m)) + 1))
    keep = np.r_[True, np.diff(s) > 0]  # np.interp needs increasing abscissae (a car standing still)
    return np.stack([np.interp(t, s[keep], xy[keep, 0]), np.interp(t, s[keep], xy[keep, 1])], axis=1)


def street_scene_along(
    path_xyz: np.ndarray,
    seed: int = 0,
    *,
    tolerance_m: float = 1.0,
    vertical_tolerance_m: float = 0.1,
    min_piece_m: float = 8.0,
    behind_m: float = 20.0,
    ahead_m: float = 60.0,
    heading: tuple[float, float] | None = None,
    clearance_m: float = 1.5,
    road_half_width_m: float = 4.5,
    sidewalk_width_m: float = 3.0,
    building_height_m: tuple[float, float] = (8.0, 22.0),
    car_density: float = 0.6,
    pole_spacing_m: float = 18.0,
    tree_prob: float = 0.5,
) -> Scene:
    """A street like :func:`street_scene` whose road centre follows a ground track (world z up).

    Args:
        path_xyz: (N, 3) ground-track points [m] in driving order, e.g. a camera's positions
            lowered by its height above the road; the road surface passes through them.
        seed: layout seed.
        tolerance_m, vertical_tolerance_m, min_piece_m: how the track is cut into straight pieces
            (:func:`simplify_path`); each piece becomes one street segment, pitched with its slope.
        behind_m, ahead_m: the first piece is extended backwards and the last forwards by these [m]
            (the street ends there in a closing building).
        heading: (dx, dy) driving direction used when the track is shorter than ``min_piece_m``
            (a car standing still); default from the first to the last point, else +x.
        clearance_m: no object comes closer than this to the track [m] (horizontally).
        road_half_width_m ...: the cross-section and furniture, as in :func:`street_scene`.

    At a joint the road of each piece is extended just enough to close the wedge on the outer side
    of the turn, sidewalks and building rows on the outer side are lengthened to meet, and those on
    the inner side are shortened to end where they would run into the next piece. A building, car,
    pole, tree or bin whose ground shadow reaches into the road of any other piece, or within
    ``clearance_m`` of the track, is left out, so a camera that follows the track never drives into
    an object.
    """
    style = _StreetStyle(
        road_half_width_m, sidewalk_width_m, tuple(building_height_m), car_density, pole_spacing_m, tree_prob
    )
    for name, v in (("behind_m", behind_m), ("ahead_m", ahead_m), ("clearance_m", clearance_m)):
        if not v >= 0:
            raise ConfigError(f"street_scene_along: {name} must be >= 0, got {v}")
    vertices = simplify_path(path_xyz, tolerance_m, vertical_tolerance_m, min_piece_m)
    span = np.linalg.norm(vertices[-1, :2] - vertices[0, :2])
    if len(vertices) == 2 and span < max(min_piece_m, 0.5):
        # too short to give a direction of its own: one piece of min_piece_m along the heading
        if heading is not None:
            h = np.array([heading[0], heading[1], 0.0], dtype=np.float64)
        elif span > 0.5:
            h = np.append(vertices[-1, :2] - vertices[0, :2], 0.0)
        else:
            h = np.array([1.0, 0.0, 0.0])
        h = _unit(h, "heading")
        vertices = np.stack([vertices[0], vertices[0] + h * max(min_piece_m, span, 1.0)])
    n = len(vertices) - 1
    frames = [_piece_frame(vertices[k], vertices[k + 1]) for k in range(n)]
    lengths = [float(np.linalg.norm(vertices[k + 1] - vertices[k])) for k in range(n)]
    # signed turn at each interior vertex (+ left), tan of half of it, capped for hairpins
    turn = np.zeros(n + 1)
    for k in range(1, n):
        a, c = frames[k - 1][:2, 0], frames[k][:2, 0]
        turn[k] = np.arctan2(a[0] * c[1] - a[1] * c[0], a @ c)
    tan_half = np.minimum(np.tan(np.abs(turn) / 2), 2.5)
    rw, front = style.road_half_width_m, style.road_half_width_m + style.sidewalk_width_m
    corridors = []
    for k in range(n):
        axis = frames[k][:2, 0] / np.linalg.norm(frames[k][:2, 0])
        start = -behind_m if k == 0 else -rw * tan_half[k]
        end = lengths[k] + (ahead_m if k == n - 1 else rw * tan_half[k + 1])
        corridors.append((frames[k][:2, 3], axis, start, end, rw))
    own = np.arange(n)
    # A tube of clearance_m around the track itself, for every piece: where the pieces cut a tight
    # corner (min_piece_m), the track strays from the piece's centre line towards the parked cars.
    track = _resample_track(np.asarray(path_xyz, dtype=np.float64)[:, :2], 1.0)
    for a, c in itertools.pairwise(track):
        length = np.linalg.norm(c - a)
        axis = (c - a) / length if length > 1e-9 else np.array([1.0, 0.0])
        corridors.append((a, axis, -clearance_m, length + clearance_m, clearance_m))
    own = np.r_[own, np.full(len(track) - 1, -1)]  # the piece whose own road a corridor is (-1: none)
    # bounding circles of the corridors, to test each primitive only against those nearby
    circle_c = np.array([o + ax * (x0 + x1) / 2 for o, ax, x0, x1, _ in corridors])
    circle_r = np.array([np.hypot((x1 - x0) / 2, w) for _, _, x0, x1, w in corridors])

    def ends(k: int, side: float, inner_cut: float, outer_add: float) -> tuple[float, float]:
        """(x0, x1) along piece k for one side: shorter on the inner side of a turn, longer outside."""
        x0 = -behind_m if k == 0 else (-outer_add if side * turn[k] < 0 else inner_cut) * tan_half[k]
        if k == n - 1:
            x1 = lengths[k] + ahead_m
        else:
            x1 = lengths[k] + (outer_add if side * turn[k + 1] < 0 else -inner_cut) * tan_half[k + 1]
        return x0, max(x1, x0 + 0.5)

    rng = np.random.default_rng(seed)
    b = SceneBuilder(seed=int(rng.integers(2**31)), light_dir=(0.5, -0.4, 0.75), sky_log=1.3)
    for k in range(n):

        def keep(kind, centre, R, half, k=k) -> bool:
            near = np.linalg.norm(circle_c - centre[:2], axis=1) <= circle_r + np.linalg.norm(half)
            near &= own != k  # a piece's own road holds its parked cars
            hits = (_footprint_hits_corridor(centre, R, half, corridors[j]) for j in np.flatnonzero(near))
            return not any(hits)

        b.frame = frames[k]
        road_x = (corridors[k][2] - (0.2 if k else 0.0), corridors[k][3] + (0.2 if k < n - 1 else 0.0))
        ground = {s: ends(k, s, rw, front) for s in (-1.0, 1.0)}
        objects = {s: ends(k, s, front, front) for s in (-1.0, 1.0)}
        # alternate pieces 1 cm apart, so that overlapping road ends never z-fight
        _street_segment(
            b,
            rng,
            style,
            road_x,
            ground,
            objects,
            clip_buildings=True,
            close_end=k == n - 1,
            ground_z=0.01 * (k % 2),
            keep=keep,
        )
    b.frame = None
    return b.build()


def street_trajectory(
    duration_s: float,
    speed_mps: float = 7.0,
    height_m: float = 1.4,
    start_x_m: float = 5.0,
    lateral_amplitude_m: float = 0.6,
    turn_period_s: float = 6.0,
    seed: int = 0,
    knot_interval_us: int = 10_000,
) -> Trajectory:
    """``T_world_cam`` of a forward-looking camera driving along the street scene's +x axis.

    The camera stays ``height_m`` above the road and weaves gently across the lane (sinusoid of
    ``lateral_amplitude_m`` and period ``turn_period_s``, random phase); it looks along the direction
    of travel (yaw rates of a few degrees per second) with a small pitch/roll wobble of car bodies.
    """
    if not duration_s > 0 or not speed_mps >= 0 or not turn_period_s > 0:
        raise ConfigError("street_trajectory: duration_s and turn_period_s must be > 0, speed_mps >= 0")
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi)
    n = max(2, int(np.ceil(duration_s * 1e6 / knot_interval_us)) + 1)
    t_us = np.arange(n, dtype=np.int64) * knot_interval_us
    s = t_us / 1e6
    w = 2 * np.pi / turn_period_s
    x = start_x_m + speed_mps * s
    y = lateral_amplitude_m * np.sin(w * s + phase)
    dy = lateral_amplitude_m * w * np.cos(w * s + phase)
    yaw = np.arctan2(dy, max(speed_mps, 1e-3))
    pitch = 0.004 * np.sin(2 * np.pi * 0.7 * s + rng.uniform(0, 6))
    poses = np.empty((n, 4, 4))
    for i in range(n):
        fwd = np.array(
            [np.cos(yaw[i]) * np.cos(pitch[i]), np.sin(yaw[i]) * np.cos(pitch[i]), np.sin(pitch[i])]
        )
        poses[i] = camera_pose_looking((x[i], y[i], height_m), fwd)
    return Trajectory(t_us, poses)


def room_scene(
    seed: int = 0,
    size_m: tuple[float, float, float] = (10.0, 8.0, 3.2),
    n_boxes: int = 14,
    n_furniture: int = 4,
    n_posters: int = 10,
) -> Scene:
    """An MVSEC indoor_flying-like room centred on the origin (world z up, floor at z = 0).

    Textured walls, floor (tiles) and ceiling bound a room of ``size_m`` (x, y, height); inside stand
    stacked boxes, tables (top and legs), shelves and barrels at 1 to about 6.5 m from the centre,
    and posters hang on the walls. A camera near the centre at about 1.3 m height sees them all.
    """
    lx, ly, lz = (float(v) for v in size_m)
    if min(lx, ly, lz) <= 2.0:
        raise ConfigError(f"room_scene: size_m must exceed 2 m in each direction, got {size_m}")
    if min(n_boxes, n_furniture, n_posters) < 0:
        raise ConfigError("room_scene: object counts must be >= 0")
    rng = np.random.default_rng(seed)
    b = SceneBuilder(seed=int(rng.integers(2**31)), light_dir=(0.2, 0.3, 1.0), ambient=0.6, sky_log=0.0)
    ex, ey, ez = np.eye(3)
    floor = Texture(
        base=-0.3,
        blocks_amp=0.5,
        blocks_cell=(1.2, 1.2),
        blocks_octaves=3,
        blob_amp=-0.3,
        blob_scale=0.8,
        blob_threshold=0.6,
        pattern="grid",
        pattern_params={"period_u": 0.5, "period_v": 0.5, "line_width": 0.02, "amp": -0.5},
    )
    b.add_rect((0, 0, 0), ex, ey, lx / 2, ly / 2, floor)
    ceiling = Texture(
        base=0.4,
        blocks_amp=0.3,
        blocks_cell=(2.0, 2.0),
        blocks_octaves=2,
        pattern="grid",
        pattern_params={"period_u": 1.2, "period_v": 0.6, "line_width": 0.04, "amp": -0.6},
    )
    b.add_rect((0, 0, lz), ex, ey, lx / 2, ly / 2, ceiling)
    walls = [((lx / 2, 0, lz / 2), ey, ly / 2), ((-lx / 2, 0, lz / 2), ey, ly / 2)]
    walls += [((0, ly / 2, lz / 2), ex, lx / 2), ((0, -ly / 2, lz / 2), ex, lx / 2)]
    for centre, axis, half in walls:
        wall = Texture(
            base=rng.uniform(-0.2, 0.5),
            blocks_amp=0.6,
            blocks_cell=(rng.uniform(1.0, 2.5), rng.uniform(0.6, 1.5)),
            blocks_octaves=4,
            blocks_ratio=0.45,
            blob_amp=rng.uniform(-0.5, 0.5),
            blob_scale=0.7,
            blob_threshold=0.6,
        )
        b.add_rect(centre, axis, ez, half, lz / 2, wall)
        for _ in range(n_posters // 4 + (rng.random() < (n_posters % 4) / 4)):
            w, h = rng.uniform(0.4, 1.4), rng.uniform(0.4, 1.2)
            along = rng.uniform(-half + w, half - w)
            normal_in = -np.sign(np.asarray(centre)) * (np.abs(np.asarray(centre)) > 1e-9)
            normal_in[2] = 0.0
            c = np.asarray(centre, dtype=np.float64) + along * axis + normal_in * 0.01
            c[2] = rng.uniform(0.9, lz - 0.9)
            b.add_rect(c, axis, ez, w / 2, h / 2, _object_texture(rng, 0.25))

    def free_spot(min_r: float, max_r: float) -> tuple[float, float]:
        for _ in range(100):
            x, y = rng.uniform(-lx / 2 + 0.6, lx / 2 - 0.6), rng.uniform(-ly / 2 + 0.6, ly / 2 - 0.6)
            if min_r <= np.hypot(x, y) <= max_r:
                return x, y
        return lx / 2 - 0.8, 0.0

    for _ in range(n_boxes):
        x, y = free_spot(1.5, 6.5)
        yaw = rng.uniform(0, np.pi)
        z = 0.0
        for _ in range(int(rng.integers(1, 4))):
            h = rng.uniform(0.2, 0.45)
            hx, hy = rng.uniform(0.2, 0.5), rng.uniform(0.2, 0.5)
            b.add_box((x, y, z + h), (hx, hy, h), _object_texture(rng, 0.2), yaw=yaw + rng.normal(0, 0.2))
            z += 2 * h
    for i in range(n_furniture):
        x, y = free_spot(1.8, 5.5)
        yaw = rng.uniform(0, np.pi)
        R = rot_z(yaw)
        if i % 2 == 0:  # table
            hx, hy, top = rng.uniform(0.5, 0.9), rng.uniform(0.35, 0.6), rng.uniform(0.7, 0.8)
            wood = _object_texture(rng, 0.3, rotate=False)
            b.add_box((x, y, top), (hx, hy, 0.03), wood, yaw=yaw)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    c = np.array([x, y, top / 2]) + R @ [sx * (hx - 0.05), sy * (hy - 0.05), 0]
                    b.add_box(
                        c, (0.03, 0.03, top / 2 - 0.015), Texture.uniform(rng.uniform(-1.2, -0.5)), yaw=yaw
                    )
        else:  # shelf with stripes of books
            hx, hy, hz = rng.uniform(0.4, 0.8), 0.18, rng.uniform(0.7, 1.0)
            books = Texture(
                base=rng.uniform(-0.5, 0.3),
                blocks_amp=1.2,
                blocks_cell=(0.08, 50.0),
                blocks_octaves=1,
                blob_amp=-0.6,
                blob_scale=0.3,
                blob_threshold=0.6,
            )
            b.add_box((x, y, hz), (hx, hy, hz), books, yaw=yaw)
    for _ in range(max(1, n_boxes // 4)):
        x, y = free_spot(1.5, 6.0)
        h = rng.uniform(0.4, 0.6)
        barrel = Texture(
            base=rng.uniform(-1.0, 0.5), blocks_amp=0.8, blocks_cell=(0.4, 0.25), blocks_octaves=2
        )
        b.add_cylinder((x, y, h), rng.uniform(0.2, 0.35), h, barrel)
    return b.build()


def room_trajectory(
    duration_s: float,
    height_m: float = 1.3,
    radius_m: float = 0.8,
    speed_mps: float = 0.6,
    yaw_rate_dps: float = 25.0,
    seed: int = 0,
    knot_interval_us: int = 10_000,
) -> Trajectory:
    """``T_world_cam`` of a camera flying slowly near the room centre (indoor_flying-like).

    The camera moves on a smooth random loop of about ``radius_m`` around the centre at
    ``height_m`` (mean speed ``speed_mps``) while its heading oscillates with peak yaw rates of about
    ``yaw_rate_dps`` and pitches gently.
    """
    if not duration_s > 0:
        raise ConfigError("room_trajectory: duration_s must be > 0")
    rng = np.random.default_rng(seed)
    n = max(2, int(np.ceil(duration_s * 1e6 / knot_interval_us)) + 1)
    t_us = np.arange(n, dtype=np.int64) * knot_interval_us
    s = t_us / 1e6
    w = speed_mps / max(radius_m, 1e-3)
    ph = rng.uniform(0, 2 * np.pi, size=4)
    x = radius_m * np.sin(w * s + ph[0])
    y = radius_m * 0.7 * np.sin(1.7 * w * s + ph[1])
    z = height_m + 0.15 * np.sin(0.9 * w * s + ph[2])
    amp = np.deg2rad(yaw_rate_dps) / max(w * 0.8, 1e-3)
    yaw = ph[3] + amp * np.sin(0.8 * w * s)
    pitch = 0.1 * np.sin(1.3 * w * s + ph[1])
    poses = np.empty((n, 4, 4))
    for i in range(n):
        fwd = np.array(
            [np.cos(yaw[i]) * np.cos(pitch[i]), np.sin(yaw[i]) * np.cos(pitch[i]), np.sin(pitch[i])]
        )
        poses[i] = camera_pose_looking((x[i], y[i], z[i]), fwd)
    return Trajectory(t_us, poses)
