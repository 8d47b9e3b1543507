"""DSI files in the MC-EMVS / DERD-Net ``.npy`` layout, with an optional JSON sidecar.

dvs_mcemvs writes DSIs as float32 C-order ``(D, H, W)`` (``cnpy``) with plane 0 the farthest for its
inverse-depth build and the nearest (zmin) for its linear build; DERD-Net reads the inverse-depth
files. Our in-memory layout is always far-first (docs/CONVENTIONS.md), so inverse-depth DSIs are
written as they are and linear ones are flipped at this boundary. The ``.npy`` holds no geometry;
the sidecar ``<file>.json`` records it so that our tools can read a DSI back on its own.

Unlike dataset formats (``sequences``), this format lives with the type it stores: the layer below
mapping cannot know a ``Dsi``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from core.atomic import atomic_output
from core.errors import InputError
from geometry.camera import PinholeCamera
from mapping.depth_planes import DepthPlanes
from mapping.dsi import Dsi, DsiGrid

SIDECAR_VERSION = 1


def sidecar_path(path: Path) -> Path:
    return Path(path).with_suffix(".json")


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp, tmp.open("wb") as f:
        write(f)


def write_dsi_npy(path: str | Path, dsi: Dsi, *, sidecar: bool = True) -> Path:
    """Write ``dsi`` as an MC-EMVS-layout ``.npy`` (and its geometry as ``.json`` when sidecar)."""
    path = Path(path)
    if path.suffix != ".npy":
        raise InputError(f"DSI files end in .npy, got {path}")
    planes = dsi.grid.planes
    votes = dsi.votes if planes.spacing == "inverse" else dsi.votes[::-1]
    _atomic_write(path, lambda f: np.save(f, np.ascontiguousarray(votes, dtype=np.float32)))
    if sidecar:
        cam = dsi.grid.camera
        meta = {
            "version": SIDECAR_VERSION,
            "layout": "mcemvs: (D, H, W) float32; plane 0 = farthest (inverse) / nearest (linear)",
            "zmin_m": planes.zmin_m,
            "zmax_m": planes.zmax_m,
            "num_planes": planes.num_planes,
            "spacing": planes.spacing,
            "camera": {
                "fx": cam.fx,
                "fy": cam.fy,
                "cx": cam.cx,
                "cy": cam.cy,
                "resolution_wh": cam.resolution_wh,
            },
            "T_world_rv": dsi.grid.T_world_rv.tolist(),
        }
        text = json.dumps(meta, indent=2).encode()
        _atomic_write(sidecar_path(path), lambda f: f.write(text))
    return path


def read_dsi_npy(path: str | Path, grid: DsiGrid | None = None) -> Dsi:
    """Read an MC-EMVS-layout ``.npy`` DSI.

    Args:
        path: the ``.npy`` file.
        grid: the geometry the file was made with; when None it is read from the sidecar ``.json``
            (files made by dvs_mcemvs have none: pass the grid, e.g. planes 1-6.5 m for MVSEC).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"DSI file {path} does not exist")
    if grid is None:
        grid = _read_sidecar(path)
    try:
        votes = np.load(path, mmap_mode=None, allow_pickle=False)
    except ValueError as exc:
        raise InputError(f"{path} is not a readable .npy array: {exc}") from exc
    if votes.ndim != 3 or votes.shape != grid.shape:
        raise InputError(
            f"{path} holds an array of shape {votes.shape}, but the grid expects (D, H, W) = {grid.shape}; "
            "check the number of planes and the camera resolution"
        )
    if not np.issubdtype(votes.dtype, np.floating):
        raise InputError(f"{path} holds {votes.dtype} values; a DSI is float32")
    votes = votes.astype(np.float32, copy=False)
    if grid.planes.spacing == "linear":
        votes = votes[::-1]
    return Dsi(np.ascontiguousarray(votes), grid)


def _read_sidecar(path: Path) -> DsiGrid:
    meta_path = sidecar_path(path)
    if not meta_path.is_file():
        raise InputError(
            f"{path} has no sidecar {meta_path.name}; pass the DSI grid (planes, camera, pose) explicitly"
        )
    try:
        meta = json.loads(meta_path.read_text())
        cam = meta["camera"]
        camera = PinholeCamera(cam["fx"], cam["fy"], cam["cx"], cam["cy"], tuple(cam["resolution_wh"]))
        planes = DepthPlanes(meta["zmin_m"], meta["zmax_m"], meta["num_planes"], meta["spacing"])
        return DsiGrid(camera, planes, np.array(meta["T_world_rv"], dtype=np.float64))
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise InputError(f"{meta_path} is not a valid DSI sidecar: {exc!r}") from exc
