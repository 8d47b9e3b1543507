"""TUM trajectory files: one pose per line, ``t tx ty tz qx qy qz qw``.

``t`` is in seconds, the translation in metres and the quaternion in (x, y, z, w) order; each row is
``T_world_body``. Lines starting with ``#`` and blank lines are skipped. Timestamps are converted
from their decimal text to int64 microseconds exactly, never through a float, so that stamps such
as ``1504645177.500001`` survive a read/write round trip bit for bit.
"""

from __future__ import annotations

import os
import re
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path

import numpy as np

from core.atomic import atomic_output
from core.errors import InputError
from geometry.quaternion import pose_to_tum, tum_to_pose
from geometry.trajectory import Trajectory, format_us_as_s

_N_COLUMNS = 8
# A plain decimal number, optionally in scientific notation (as numpy.savetxt's default writes it)
_DECIMAL = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")
_ONE_MICROSECOND = Decimal(1)
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


def parse_seconds_to_us(text: str) -> int:
    """Exact int64 microseconds of a decimal seconds string, rounded half away from zero.

    ``"36472.345988"`` -> ``36472345988``; ``"36339.715178999"`` -> ``36339715179``. Decimal
    arithmetic is exact, so no digit is lost to binary floating point.

    Raises:
        ValueError: ``text`` is not a finite decimal number, or does not fit int64 µs.
    """
    if not _DECIMAL.fullmatch(text):
        raise ValueError(f"{text!r} is not a decimal number of seconds")
    micros = int((Decimal(text) * 1_000_000).quantize(_ONE_MICROSECOND, rounding=ROUND_HALF_UP))
    if not _INT64_MIN <= micros <= _INT64_MAX:
        raise ValueError(f"{text!r} s is outside the int64 microsecond range (about ±292,000 years)")
    return micros


def _parse_line(fields: list[str], path: Path, line_no: int) -> tuple[int, list[float]]:
    if len(fields) != _N_COLUMNS:
        raise InputError(
            f"{path}, line {line_no}: expected {_N_COLUMNS} columns 't tx ty tz qx qy qz qw', got "
            f"{len(fields)}. Fix that line or comment it out with '#'."
        )
    try:
        t_us = parse_seconds_to_us(fields[0])
        values = [float(v) for v in fields[1:]]
    except ValueError as exc:
        raise InputError(f"{path}, line {line_no}: {exc}; every column must be a number.") from exc
    if not all(np.isfinite(values)):
        raise InputError(f"{path}, line {line_no}: NaN or infinite value in {' '.join(fields[1:])}.")
    if not any(values[3:]):
        raise InputError(
            f"{path}, line {line_no}: the quaternion is zero, which is no rotation; use 0 0 0 1 for identity."
        )
    return t_us, values


def _require_increasing(t_us: list[int], line_nos: list[int], path: Path) -> None:
    for i in range(1, len(t_us)):
        if t_us[i] <= t_us[i - 1]:
            kind = "repeats" if t_us[i] == t_us[i - 1] else "is earlier than"
            raise InputError(
                f"{path}, line {line_nos[i]}: timestamp {format_us_as_s(t_us[i])} s {kind} the one on "
                f"line {line_nos[i - 1]} ({format_us_as_s(t_us[i - 1])} s). TUM poses must be sorted by "
                "strictly increasing time; sort the file and drop duplicate stamps."
            )


def read_tum(path: str | os.PathLike) -> Trajectory:
    """Read a TUM trajectory file.

    Args:
        path: text file with lines ``t tx ty tz qx qy qz qw`` (t [s], translation [m], quaternion
            (x, y, z, w), any norm: it is normalised).

    Returns:
        Trajectory of ``T_world_body`` (N, 4, 4) at ``t_us`` (N,) int64 µs.

    Raises:
        InputError: the file is missing or unreadable, a line does not have 8 numeric columns, or the
            stamps are not strictly increasing; the message names the file and the line.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a folder" if path.is_dir() else "not found"
        raise InputError(
            f"TUM trajectory file {what}: {path}. Expected a text file of lines 't tx ty tz qx qy qz qw' "
            "(t [s], position [m], quaternion x y z w)."
        )
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"Cannot read TUM trajectory {path}: {exc}; it must be UTF-8 text.") from exc
    t_us: list[int] = []
    rows: list[list[float]] = []
    line_nos: list[int] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        t, values = _parse_line(stripped.split(), path, line_no)
        t_us.append(t)
        rows.append(values)
        line_nos.append(line_no)
    if not rows:
        raise InputError(f"{path} holds no poses; expected lines 't tx ty tz qx qy qz qw'.")
    _require_increasing(t_us, line_nos, path)
    try:
        poses = tum_to_pose(np.array(rows, dtype=np.float64))
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from exc
    return Trajectory(np.array(t_us, dtype=np.int64), poses)


def format_tum(trajectory: Trajectory, header: str | None = None) -> str:
    """The text of a TUM file: optional ``#`` header lines, then ``%d.%06d`` seconds and ``%.9f`` values."""
    lines = []
    if header:
        lines += [ln if ln.startswith("#") else f"# {ln}" for ln in header.splitlines()]
    rows = pose_to_tum(trajectory.T_world_body)
    for t, row in zip(trajectory.t_us.tolist(), rows, strict=True):
        lines.append(" ".join([format_us_as_s(t), *(f"{v:.9f}" for v in row)]))
    return "\n".join(lines) + "\n"


def write_tum(path: str | os.PathLike, trajectory: Trajectory, header: str | None = None) -> None:
    """Write ``trajectory`` as a TUM file, atomically.

    The text goes to a temporary file in the same folder, which then replaces ``path`` in one
    ``os.replace``, so readers never see a half-written file. Stamps are written exactly
    (``%d.%06d`` s), so :func:`read_tum` gives back the same µs; values use ``%.9f``.

    Args:
        path: output file.
        trajectory: poses ``T_world_body``.
        header: optional comment text; each of its lines is written prefixed with ``#``.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"Cannot write {path}: the folder {path.parent} does not exist; create it first.")
    text = format_tum(trajectory, header)
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
