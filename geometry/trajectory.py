"""A timestamped trajectory of rigid poses, interpolated by lerp (translation) and slerp (rotation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import InputError
from geometry.se3 import check_rigid, compose, inverse, make_pose
from geometry.so3 import exp_so3, log_so3


class TrajectoryRangeError(InputError):
    """A requested time lies outside the time range that a trajectory covers."""


def format_us_as_s(t_us: int) -> str:
    """Integer microseconds as seconds with six decimals, formatted exactly (no float rounding)."""
    sign = "-" if t_us < 0 else ""
    seconds, micros = divmod(abs(int(t_us)), 1_000_000)
    return f"{sign}{seconds}.{micros:06d}"


def format_time_range_s(t0_us: int, t1_us: int) -> str:
    """A closed time range given in microseconds, as ``[t0 s, t1 s]`` for messages."""
    return f"[{format_us_as_s(t0_us)} s, {format_us_as_s(t1_us)} s]"


def _as_int64_us(values: np.ndarray | int, name: str) -> np.ndarray:
    """Timestamps as int64 microseconds; floats are accepted only when they hold integral values."""
    arr = np.asarray(values)
    is_int = np.issubdtype(arr.dtype, np.integer)
    if not (is_int or np.issubdtype(arr.dtype, np.floating)):
        raise InputError(f"{name} must hold integer microseconds; got dtype {arr.dtype}.")
    if not is_int:
        bad = ~np.isfinite(arr) | (arr != np.round(arr)) | (np.abs(arr) >= 2.0**63)
        if np.any(bad):
            where = tuple(int(i) for i in np.argwhere(bad)[0]) if arr.ndim else ()
            element = f"{name}[{', '.join(map(str, where))}]" if where else name
            raise InputError(
                f"{name} must hold integral microseconds; {element} = {float(arr[where])}. Convert "
                "seconds with np.round(t_s * 1e6).astype(np.int64)."
            )
    return arr.astype(np.int64)


def _as_scalar_us(value: int, name: str) -> int:
    arr = _as_int64_us(value, name)
    if arr.ndim != 0:
        raise InputError(f"{name} must be a single timestamp in microseconds; got shape {arr.shape}.")
    return int(arr)


def _require_strictly_increasing(t_us: np.ndarray) -> None:
    bad = np.flatnonzero(np.diff(t_us) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(
            f"t_us must be strictly increasing; t_us[{i}] = {t_us[i]} is not greater than "
            f"t_us[{i - 1}] = {t_us[i - 1]}. Sort the poses by time and drop duplicate timestamps."
        )


def _read_only(arr: np.ndarray) -> np.ndarray:
    copy = np.array(arr, copy=True)
    copy.flags.writeable = False
    return copy


@dataclass(frozen=True, eq=False, repr=False)
class Trajectory:
    """Poses ``T_world_body`` (N, 4, 4) float64 at strictly increasing times ``t_us`` (N,) int64 [µs].

    Both arrays are stored as read-only copies. Between knots, translation is interpolated linearly
    and rotation by slerp, ``R = R0 exp(d log(R0ᵀ R1))`` with ``d = (t - t0) / (t1 - t0)``.
    """

    t_us: np.ndarray
    T_world_body: np.ndarray

    def __post_init__(self) -> None:
        t_us = _as_int64_us(self.t_us, "t_us")
        if t_us.ndim != 1 or t_us.size == 0:
            raise InputError(f"t_us must be a non-empty 1-D array of timestamps; got shape {t_us.shape}.")
        _require_strictly_increasing(t_us)
        poses = check_rigid(self.T_world_body, name="T_world_body")
        if poses.shape != (t_us.size, 4, 4):
            raise InputError(
                f"T_world_body must have shape ({t_us.size}, 4, 4), one pose per timestamp; got {poses.shape}"
            )
        # Frozen dataclass: fields can only be replaced through object.__setattr__
        object.__setattr__(self, "t_us", _read_only(t_us))
        object.__setattr__(self, "T_world_body", _read_only(poses))

    def __len__(self) -> int:
        return int(self.t_us.size)

    def __repr__(self) -> str:
        return f"Trajectory({len(self)} poses, {self.time_range_s})"

    @property
    def start_us(self) -> int:
        return int(self.t_us[0])

    @property
    def end_us(self) -> int:
        return int(self.t_us[-1])

    @property
    def time_range_s(self) -> str:
        """The covered time range formatted for messages, e.g. ``[1.000000 s, 2.500000 s]``."""
        return format_time_range_s(self.start_us, self.end_us)

    @property
    def positions(self) -> np.ndarray:
        """Body origins in the world frame, (N, 3) read-only view."""
        return self.T_world_body[:, :3, 3]

    def covers(self, t0_us: int, t1_us: int) -> bool:
        """Whether the closed range [t0_us, t1_us] lies inside [start_us, end_us]."""
        t0_us, t1_us = self._interval(t0_us, t1_us)
        return self.start_us <= t0_us and t1_us <= self.end_us

    def interpolate(self, t_us: np.ndarray | int) -> np.ndarray:
        """Poses T_world_body at times ``t_us`` [µs]: (M,) -> (M, 4, 4), a scalar -> (4, 4).

        Queries at knots return the stored poses exactly.

        Raises:
            TrajectoryRangeError: a time lies outside [start_us, end_us].
        """
        query = _as_int64_us(t_us, "t_us")
        if query.ndim > 1:
            raise InputError(f"t_us must be a scalar or a 1-D array; got shape {query.shape}.")
        flat = np.atleast_1d(query)
        self._require_covered(flat)
        poses = self._interpolate_covered(flat)
        return poses[0] if query.ndim == 0 else poses

    def right_multiply(self, T_body_cam: np.ndarray) -> Trajectory:
        """Trajectory of ``T_world_cam = T_world_body @ T_body_cam`` (4, 4) at the same knots.

        The constant transform is applied to the knots, so interpolating the result differs slightly
        from interpolating this trajectory and then multiplying (slerp of the camera, not the body,
        rotation). This is intended and matches MC-EMVS, which applies the body-to-camera transform to
        its control poses before interpolating.
        """
        T_body_cam = self._single_pose(T_body_cam, "T_body_cam")
        return Trajectory(self.t_us, compose(self.T_world_body, T_body_cam))

    def left_multiply(self, T_new_world: np.ndarray) -> Trajectory:
        """Trajectory of ``T_new_body = T_new_world @ T_world_body``, re-expressed in frame ``new``."""
        T_new_world = self._single_pose(T_new_world, "T_new_world")
        return Trajectory(self.t_us, compose(T_new_world, self.T_world_body))

    def relative_to_first(self) -> Trajectory:
        """The trajectory expressed in the first body frame, so that its first pose is the identity."""
        return self.left_multiply(inverse(self.T_world_body[0]))

    def slice_time(self, t0_us: int, t1_us: int) -> Trajectory:
        """The knots with times in the closed range [t0_us, t1_us].

        Raises:
            TrajectoryRangeError: no knot lies in the range.
        """
        t0_us, t1_us = self._interval(t0_us, t1_us)
        keep = (self.t_us >= t0_us) & (self.t_us <= t1_us)
        if not np.any(keep):
            raise TrajectoryRangeError(
                f"No pose lies in the requested time range {format_time_range_s(t0_us, t1_us)}; the "
                f"trajectory covers {self.time_range_s} with {len(self)} poses."
            )
        return Trajectory(self.t_us[keep], self.T_world_body[keep])

    @staticmethod
    def _interval(t0_us: int, t1_us: int) -> tuple[int, int]:
        t0_us, t1_us = _as_scalar_us(t0_us, "t0_us"), _as_scalar_us(t1_us, "t1_us")
        if t0_us > t1_us:
            raise InputError(f"t0_us ({t0_us}) must not exceed t1_us ({t1_us}); swap them.")
        return t0_us, t1_us

    @staticmethod
    def _single_pose(T: np.ndarray, name: str) -> np.ndarray:
        T = check_rigid(T, name=name)
        if T.shape != (4, 4):
            raise InputError(f"{name} must be a single (4, 4) pose; got shape {T.shape}.")
        return T

    def _require_covered(self, query: np.ndarray) -> None:
        if query.size and (query.min() < self.start_us or query.max() > self.end_us):
            raise TrajectoryRangeError(
                f"Requested times {format_time_range_s(query.min(), query.max())} are outside the "
                f"trajectory's time range {self.time_range_s}; check covers() first or clip the queries."
            )

    def _interpolate_covered(self, query: np.ndarray) -> np.ndarray:
        """Interpolate (M,) query times known to lie inside the range -> (M, 4, 4)."""
        if len(self) == 1:
            return np.repeat(self.T_world_body, query.size, axis=0)
        knot = np.searchsorted(self.t_us, query, side="right") - 1  # last knot at or before each query
        i0 = np.minimum(knot, len(self) - 2)  # the last knot interpolates from the segment before it
        t0, t1 = self.t_us[i0], self.t_us[i0 + 1]
        d = (query - t0) / (t1 - t0)  # int64 differences are exact; only the division rounds
        R0, R1 = self.T_world_body[i0, :3, :3], self.T_world_body[i0 + 1, :3, :3]
        R = R0 @ exp_so3(d[:, None] * log_so3(np.swapaxes(R0, -1, -2) @ R1))
        p0, p1 = self.T_world_body[i0, :3, 3], self.T_world_body[i0 + 1, :3, 3]
        poses = make_pose(R, p0 + d[:, None] * (p1 - p0))
        # At d = 1 (the last knot) the slerp only approximates R1; return stored knots bit for bit
        at_knot = self.t_us[knot] == query
        poses[at_knot] = self.T_world_body[knot[at_knot]]
        return poses
