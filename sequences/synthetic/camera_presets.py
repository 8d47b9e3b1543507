"""Stereo event-camera presets (DSEC zurich_city_04, MVSEC indoor_flying) for the simulator.

The presets are YAML files shipped inside the package (``sequences/synthetic/presets/*.yaml``), so
they are found after a pip install. A preset file holds::

    name: <preset name>
    left / right:
      model: radtan | equidistant | none
      resolution_wh: [W, H]
      camera_matrix: [fx, fy, cx, cy]      # px
      distortion: [...]                    # OpenCV order
    T_left_right: 4x4 rows                 # p_left = T_left_right @ p_right
    virtual_P: 3x3 rows | optimal_new_camera_matrix

``virtual_P`` is the undistorted pinhole shared by the rig for DSIs and ground truth (docs/CONVENTIONS.md);
``optimal_new_camera_matrix`` means ``cv2.getOptimalNewCameraMatrix(K_left, D_left, (W, H), 0)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from core.errors import InputError
from geometry.camera import CameraModel, PinholeCamera, dsi_virtual_camera
from geometry.se3 import check_rigid

_PRESET_PACKAGE = "sequences.synthetic"
_PRESET_DIR = "presets"


@dataclass(frozen=True, eq=False)
class StereoCameraPreset:
    """A calibrated stereo event-camera rig.

    Attributes:
        name: preset name.
        left, right: sensor cameras (raw, distorted pixels).
        T_left_right: (4, 4) float64, the right camera in the left camera's frame
            (``p_left = T_left_right @ p_right``); ``norm(T_left_right[:3, 3])`` is the baseline [m].
        virtual_P: (3, 3) float64 undistorted pinhole of the rig's DSI / ground-truth view.
    """

    name: str
    left: CameraModel
    right: CameraModel
    T_left_right: np.ndarray
    virtual_P: np.ndarray

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_left_right[:3, 3]))

    def dsi_camera(self) -> PinholeCamera:
        """The DSI's virtual camera (``fx = fy = P[0, 0]``) at the left camera's resolution."""
        return dsi_virtual_camera(self.virtual_P, self.left.resolution_wh)


def camera_preset_names() -> list[str]:
    """Names of the presets shipped with the package."""
    folder = resources.files(_PRESET_PACKAGE).joinpath(_PRESET_DIR)
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def _matrix(value, shape: tuple[int, int], key: str, source: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != shape or not np.all(np.isfinite(m)):
        raise InputError(f"{source}: {key} must be a finite {shape[0]}x{shape[1]} matrix of numbers")
    return m


def _camera(data, side: str, source: str) -> CameraModel:
    if not isinstance(data, dict):
        raise InputError(
            f"{source}: missing section {side!r} (model, resolution_wh, camera_matrix, distortion)"
        )
    missing = [k for k in ("model", "resolution_wh", "camera_matrix", "distortion") if k not in data]
    if missing:
        raise InputError(f"{source}: section {side!r} lacks the keys {missing}")
    fx, fy, cx, cy = _matrix([data["camera_matrix"]], (1, 4), f"{side}.camera_matrix", source)[0]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    try:
        return CameraModel(K, data["distortion"], data["model"], tuple(data["resolution_wh"]))
    except InputError as exc:
        raise InputError(f"{source}: section {side!r}: {exc}") from exc


def _preset_path(name_or_path: str | Path) -> Path:
    text = str(name_or_path)
    path = Path(text).expanduser()
    if text.endswith((".yaml", ".yml")) or path.exists():
        if not path.is_file():
            raise InputError(f"camera preset file {path} does not exist")
        return path
    names = camera_preset_names()
    if text not in names:
        raise InputError(
            f"unknown camera preset {text!r}; known presets: {names}, or pass a path to a .yaml file"
        )
    with resources.as_file(resources.files(_PRESET_PACKAGE).joinpath(_PRESET_DIR, f"{text}.yaml")) as p:
        return Path(p)


def load_camera_preset(name_or_path: str | Path) -> StereoCameraPreset:
    """Load a stereo preset by name (see :func:`camera_preset_names`) or from a YAML file.

    Raises:
        InputError: unknown name, missing file, missing keys or invalid values (naming the file).
    """
    path = _preset_path(name_or_path)
    source = str(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"{source}: not valid YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise InputError(f"{source}: expected a mapping with left, right, T_left_right and virtual_P")
    left = _camera(data.get("left"), "left", source)
    right = _camera(data.get("right"), "right", source)
    if "T_left_right" not in data:
        raise InputError(f"{source}: missing key 'T_left_right' (4x4, p_left = T_left_right @ p_right)")
    T = check_rigid(
        _matrix(data["T_left_right"], (4, 4), "T_left_right", source), name=f"{source}: T_left_right"
    )
    vp = data.get("virtual_P")
    if vp is None:
        raise InputError(f"{source}: missing key 'virtual_P' (3x3 rows or 'optimal_new_camera_matrix')")
    if vp == "optimal_new_camera_matrix":
        P = np.asarray(left.optimal_new_camera_matrix(), dtype=np.float64)
    else:
        P = _matrix(vp, (3, 3), "virtual_P", source)
    T.flags.writeable = False
    P.flags.writeable = False
    return StereoCameraPreset(str(data.get("name", path.stem)), left, right, T, P)
