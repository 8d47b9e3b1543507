"""Point clouds as binary little-endian PLY files (x, y, z float32 [m] plus float32 scalar fields).

The format every point-cloud viewer reads (CloudCompare, MeshLab, Open3D, PCL); scalar fields such as
``depth`` or ``confidence`` become per-vertex properties of the same name.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from core.atomic import atomic_output
from core.errors import InputError

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def write_ply(path: Path, points: np.ndarray, fields: dict[str, np.ndarray] | None = None) -> None:
    """Write ``points`` (N, 3) [m] and optional per-point ``fields`` (name -> (N,)) atomically."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"PLY points must be (N, 3), got {points.shape}")
    fields = dict(fields or {})
    for name, values in fields.items():
        if not _NAME.match(name) or name in ("x", "y", "z"):
            raise InputError(f"PLY field name {name!r} must be an identifier other than x, y, z")
        if np.shape(values) != (len(points),):
            raise InputError(f"PLY field {name!r} has shape {np.shape(values)}, expected ({len(points)},)")
    names = ["x", "y", "z", *fields]
    vertices = np.empty(len(points), dtype=[(n, "<f4") for n in names])
    for axis, n in enumerate("xyz"):
        vertices[n] = points[:, axis]
    for name, values in fields.items():
        vertices[name] = values
    header = "ply\nformat binary_little_endian 1.0\n"
    header += f"element vertex {len(points)}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    with atomic_output(Path(path)) as tmp, open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())


def read_ply(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read a file written by :func:`write_ply`: points (N, 3) float32 and the scalar fields."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(f"{path} is not a PLY file")
    lines = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise InputError(f"{path}: only binary little-endian PLY files are read")
    count = next(int(line.split()[2]) for line in lines if line.startswith("element vertex"))
    names = [line.split()[2] for line in lines if line.startswith("property float ")]
    vertices = np.frombuffer(data, dtype=[(n, "<f4") for n in names], count=count, offset=end + 11)
    points = np.stack([vertices[n] for n in "xyz"], axis=1)
    return points, {n: vertices[n].copy() for n in names if n not in ("x", "y", "z")}
