"""Generate a synthetic stereo event sequence on disk, in the DSEC layout plus a ``groundtruth/`` folder.

Layout written (read back by :func:`sequences.dsec.sequence.open_dsec_sequence`)::

    <root>/sequence.yaml                     protocol, depth range, DSI windows, virtual_P, generator
    <root>/calibration/cam_to_cam.yaml       the rig as DSEC writes it (cam0 left, cam3 right)
    <root>/events/{left,right}/events.h5     DSEC events (x, y raw pixels; t relative to t_offset)
    <root>/disparity/event/NNNNNN.png        DSEC disparity in the rectified left view (every 2nd index)
    <root>/disparity/timestamps.txt
    <root>/groundtruth/poses_left.tum        T_world_left at ``pose_rate_hz``
    <root>/groundtruth/depth/NNNNNN.npy      metric depth [m] in the DSI frame, NaN = no surface
    <root>/groundtruth/depth/timestamps.txt

The folder is written under a temporary name and renamed at the end, so an interrupted run never
leaves a folder that looks complete.

Driving along a recorded trajectory
-----------------------------------
A street sequence can follow any camera path instead of the built-in weave: set
``SyntheticSequenceSpec.trajectory_file`` to a TUM file of ``T_world_cam`` (the left camera) or to a
DSEC LiDAR-IMU odometry bag of ``T_world_lidar`` plus ``calibration_dir`` (a folder with the
drive's ``cam_to_cam.yaml`` and ``cam_to_lidar.yaml``; the left camera is
``T_world_lidar · T_lidar_cam0``). ``trajectory_start_s`` skips that far past the file's first pose
and ``duration_s`` of it is simulated. :func:`scene_alignment` moves the poses into a gravity-aligned
scene frame (z up, first heading +x, the road under the first pose at the origin); the ground track,
the camera positions ``camera_height_m`` below, becomes the road centre of
:func:`~sequences.synthetic.scene.street_scene_along`, and the times are re-based to START_US.
``groundtruth/poses_left.tum`` holds the poses in that scene frame. The files' bytes enter the
cache key, so editing a file regenerates. From the command line::

    slam-data generate synthetic_street --trajectory lidar_imu_odometry_pose.bag \\
        --calibration-dir zurich_city_04/ --trajectory-start 131 --duration 10 --out zc04_sim
    slam-data generate synthetic_street --trajectory drive.tum --out my_drive
"""

from __future__ import annotations

import hashlib
import shutil
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from core.errors import ConfigError, InputError
from geometry.camera import CameraModel
from geometry.se3 import make_pose
from geometry.trajectory import Trajectory
from sequences.dsec.calibration import load_dsec_calibration
from sequences.dsec.calibration_writer import write_dsec_calibration
from sequences.dsec.disparity import depth_to_disparity_rectified, disparity_png_name, write_disparity_png
from sequences.dsec.events import DsecEventWriter
from sequences.dsec.poses import left_camera_trajectory, read_pose_bag
from sequences.synthetic.camera_presets import StereoCameraPreset, load_camera_preset
from sequences.synthetic.esim import EventSimConfig, EventSimulator, ground_truth_depth, stereo_rngs
from sequences.synthetic.scene import (
    Scene,
    room_scene,
    room_trajectory,
    street_scene,
    street_scene_along,
    street_trajectory,
)
from sequences.tum import read_tum, write_tum

GENERATOR_VERSION = 2  # bump when the output of the same spec changes (invalidates caches)
START_US = 1_000_000  # simulated clock of the first event; DSEC-like t_offset
_PROTOCOLS = {
    # depth range (DERD-Net), DSI windows (duration, step, reference view), GT rate
    "dsec": {"depth_range_m": [4.0, 50.0], "dsi_windows": [200_000, 100_000, "end"], "gt_rate_hz": 10.0},
    "mvsec": {"depth_range_m": [1.0, 6.5], "dsi_windows": [1_000_000, 50_000, "middle"], "gt_rate_hz": 20.0},
}


@dataclass(frozen=True)
class SyntheticSequenceSpec:
    """Everything that determines a generated sequence (and so its cache key).

    Attributes:
        scene: ``"street"`` (DSEC-like) or ``"room"`` (MVSEC indoor_flying-like).
        camera_preset: a preset name (``dsec_zurich_city_04``, ``mvsec_indoor_flying``) or YAML path.
        protocol: the dataset protocol the sequence follows (depth range, DSI windows, GT rate).
        duration_s: length of the event stream [s].
        seed: seeds the scene layout, the trajectory, thresholds and noise.
        resolution_scale: scales both sensors (and the DSI pinhole), e.g. 0.25 for tiny test data.
        pose_rate_hz: rate of the ground-truth poses written to ``poses_left.tum``.
        speed_mps: driving (street) or flying (room) speed; None keeps the scene's default.
        gt_max_depth_m: ground-truth depth beyond this is left out (NaN), like the range of DSEC's
            LiDAR (a Velodyne VLP-16, about 100 m); None keeps everything the renderer hits.
        events: simulator parameters (its own ``seed`` is replaced by ``seed``).
        trajectory_file: drive along this recorded path instead of the built-in one (street only):
            a TUM file of ``T_world_left`` [s, m], or a ``.bag`` of ``T_world_lidar`` (DSEC LiDAR-IMU
            odometry, needs ``calibration_dir``). See the module docstring.
        calibration_dir: folder with ``cam_to_cam.yaml`` and ``cam_to_lidar.yaml`` for a bag.
        trajectory_start_s: start this many seconds after the file's first pose.
        camera_height_m: height of the camera above the road along a recorded path [m].
    """

    scene: Literal["street", "room"]
    camera_preset: str
    protocol: Literal["dsec", "mvsec"]
    duration_s: float
    seed: int = 0
    resolution_scale: float = 1.0
    pose_rate_hz: float = 200.0
    speed_mps: float | None = None
    gt_max_depth_m: float | None = None
    events: EventSimConfig = field(default_factory=EventSimConfig)
    trajectory_file: str | None = None
    calibration_dir: str | None = None
    trajectory_start_s: float = 0.0
    camera_height_m: float = 1.4

    def __post_init__(self) -> None:
        if self.scene not in ("street", "room"):
            raise ConfigError(f"scene must be 'street' or 'room', got {self.scene!r}")
        if self.protocol not in _PROTOCOLS:
            raise ConfigError(f"protocol must be one of {sorted(_PROTOCOLS)}, got {self.protocol!r}")
        if not self.duration_s > 0:
            raise ConfigError(f"duration_s must be > 0, got {self.duration_s}")
        if not 0.05 <= self.resolution_scale <= 1.0:
            raise ConfigError(f"resolution_scale must be in [0.05, 1], got {self.resolution_scale}")
        if not self.pose_rate_hz >= 10:
            raise ConfigError(f"pose_rate_hz must be >= 10, got {self.pose_rate_hz}")
        if self.trajectory_file is None:
            if self.calibration_dir is not None or self.trajectory_start_s != 0.0:
                raise ConfigError("calibration_dir and trajectory_start_s need a trajectory_file")
            return
        if self.scene != "street":
            raise ConfigError(f"trajectory_file needs scene 'street', got {self.scene!r}")
        if self.speed_mps is not None:
            raise ConfigError("speed_mps does not apply with a trajectory_file (the file sets the speed)")
        if not np.isfinite(self.trajectory_start_s) or self.trajectory_start_s < 0:
            raise ConfigError(f"trajectory_start_s must be >= 0 s, got {self.trajectory_start_s}")
        if not 0.3 <= self.camera_height_m <= 5.0:
            raise ConfigError(f"camera_height_m must lie in [0.3, 5] m, got {self.camera_height_m}")
        _trajectory_inputs(self)  # fail early on missing files

    def to_dict(self) -> dict:
        """The spec as plain data; with a trajectory file, the SHA-256 of the files' bytes too."""
        d = asdict(self)
        d["events"] = {k: v for k, v in d["events"].items() if k != "seed"}
        if self.trajectory_file is None:
            # specs without a recorded path keep the keys they had before these fields existed
            for k in ("trajectory_file", "calibration_dir", "trajectory_start_s", "camera_height_m"):
                del d[k]
        else:
            h = hashlib.sha256()
            for path in _trajectory_inputs(self):
                h.update(path.name.encode() + b"\0" + path.read_bytes())
            d["trajectory_sha256"] = h.hexdigest()
        return d


def _trajectory_inputs(spec: SyntheticSequenceSpec) -> list[Path]:
    """The files a recorded-path spec reads: the trajectory, then any calibration files."""
    path = Path(spec.trajectory_file).expanduser()
    if not path.is_file():
        raise InputError(f"trajectory_file {path} not found (a TUM file or a DSEC odometry .bag)")
    if path.suffix.lower() != ".bag":
        if spec.calibration_dir is not None:
            raise ConfigError(
                f"calibration_dir is for .bag trajectories (T_world_lidar); {path} is read as TUM "
                "T_world_left and needs none"
            )
        return [path]
    if spec.calibration_dir is None:
        raise ConfigError(
            f"{path} is a LiDAR-IMU odometry bag (T_world_lidar): pass calibration_dir (--calibration-dir), "
            "the folder with the drive's cam_to_cam.yaml and cam_to_lidar.yaml"
        )
    folder = Path(spec.calibration_dir).expanduser()
    files = [folder / "cam_to_cam.yaml", folder / "cam_to_lidar.yaml"]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise InputError(f"calibration_dir {folder}: missing {', '.join(missing)}")
    return [path, *files]


def load_trajectory_file(spec: SyntheticSequenceSpec) -> Trajectory:
    """``T_world_left`` of ``spec.trajectory_file`` on the file's own clock (frame of the file)."""
    path, *calib_files = _trajectory_inputs(spec)
    if not calib_files:
        return read_tum(path)
    calib = load_dsec_calibration(*calib_files)
    return left_camera_trajectory(read_pose_bag(path), calib)


def scene_alignment(T_world_cam: np.ndarray, camera_height_m: float = 1.4) -> np.ndarray:
    """``T_scene_world`` (4, 4) that makes camera poses (N, 4, 4) gravity-aligned for a street scene.

    "Up" is the mean of the cameras' -y axes (image up) in the world frame, which assumes the
    camera is mounted level on the car: mount pitch and roll (and the car's mean pitch on a slope)
    tilt the scene by as much, here about 1.5 degrees on zurich_city_04 (its odometry frame is close
    to gravity-aligned already). The scene frame has

    * z along that up direction,
    * x along the first camera's heading (``up × x_cam``, the horizontal forward direction),
    * its origin ``camera_height_m`` below the first camera along up (the road under it).

    Raises:
        InputError: the cameras' y axes cancel out (no consistent up), or the first camera looks
            straight up or down.
    """
    T = np.asarray(T_world_cam, dtype=np.float64)
    up = -T[:, :3, 1].sum(axis=0)
    if np.linalg.norm(up) < 0.5 * len(T):
        raise InputError(
            "scene_alignment: the cameras' -y axes do not agree on an up direction (is the trajectory "
            "T_world_cam with OpenCV axes, x right, y down, z forward?)"
        )
    up /= np.linalg.norm(up)
    forward = np.cross(up, T[0, :3, 0])
    if np.linalg.norm(forward) < 0.1:
        raise InputError("scene_alignment: the first camera's x axis is vertical; no heading defined")
    forward /= np.linalg.norm(forward)
    R = np.stack([forward, np.cross(up, forward), up])  # rows: scene axes in world coordinates
    ground0 = T[0, :3, 3] - camera_height_m * up
    return make_pose(R, -R @ ground0)


def _scaled_camera(camera: CameraModel, s: float) -> CameraModel:
    """The same lens on a sensor scaled by s (pixel centres at integers: c' = (c + 0.5) s - 0.5)."""
    if s == 1.0:
        return camera
    W, H = camera.resolution_wh
    K = camera.K.copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return CameraModel(K, camera.distortion, camera.model, (round(W * s), round(H * s)))


def _scaled_matrix(P: np.ndarray, s: float) -> np.ndarray:
    P = np.array(P, np.float64)
    P[0, 0] *= s
    P[1, 1] *= s
    P[0, 2] = (P[0, 2] + 0.5) * s - 0.5
    P[1, 2] = (P[1, 2] + 0.5) * s - 0.5
    return P


def rig_for(spec: SyntheticSequenceSpec) -> StereoCameraPreset:
    """The camera preset of ``spec``, scaled to its resolution."""
    preset = load_camera_preset(spec.camera_preset)
    s = spec.resolution_scale
    return replace(
        preset,
        left=_scaled_camera(preset.left, s),
        right=_scaled_camera(preset.right, s),
        virtual_P=_scaled_matrix(preset.virtual_P, s),
    )


def _recorded_scene_and_trajectory(
    spec: SyntheticSequenceSpec, duration_s: float
) -> tuple[Scene, Trajectory]:
    full = load_trajectory_file(spec)
    t0 = full.start_us + round(spec.trajectory_start_s * 1e6)
    t1 = t0 + round(duration_s * 1e6)
    if not full.covers(t0, t1):
        raise InputError(
            f"{spec.trajectory_file} covers {full.time_range_s} "
            f"({(full.end_us - full.start_us) / 1e6:.3f} s); "
            f"trajectory_start_s = {spec.trajectory_start_s} and duration_s = {spec.duration_s} "
            f"(+0.05 s of margin) need {(t1 - full.start_us) / 1e6:.3f} s of it"
        )
    inside = full.t_us[(full.t_us > t0) & (full.t_us < t1)]
    t_us = np.concatenate([[t0], inside, [t1]])
    T = full.interpolate(t_us)
    window = Trajectory(t_us - t0 + START_US, T).left_multiply(scene_alignment(T, spec.camera_height_m))
    track = window.positions - np.array([0.0, 0.0, spec.camera_height_m])
    heading = window.T_world_body[0, :2, 2]  # used only when the car (nearly) stands still
    return street_scene_along(track, seed=spec.seed, heading=tuple(heading)), window


def scene_and_trajectory(spec: SyntheticSequenceSpec) -> tuple[Scene, Trajectory]:
    """The scene and ``T_world_left`` on the simulated clock (starting at START_US)."""
    duration_s = spec.duration_s + 0.05  # poses slightly beyond the last event
    if spec.trajectory_file is not None:
        return _recorded_scene_and_trajectory(spec, duration_s)
    speed = {} if spec.speed_mps is None else {"speed_mps": spec.speed_mps}
    if spec.scene == "street":
        scene = street_scene(seed=spec.seed)
        trajectory = street_trajectory(duration_s, seed=spec.seed, **speed)
    else:
        scene = room_scene(seed=spec.seed)
        trajectory = room_trajectory(duration_s, seed=spec.seed, **speed)
    return scene, Trajectory(trajectory.t_us + START_US, trajectory.T_world_body)


def _simulate_camera_to_file(
    path: Path,
    scene: Scene,
    camera: CameraModel,
    trajectory: Trajectory,
    config: EventSimConfig,
    rng: np.random.Generator,
    t1_us: int,
    label: str,
    progress: bool,
) -> int:
    """ESIM along the trajectory in 50 ms chunks, each appended to ``events.h5`` (bounded memory).

    Returns the number of events written.
    """
    sim = EventSimulator(scene, camera, config, rng)
    sim.reset(trajectory, START_US)
    ends = np.append(np.arange(START_US + 50_000, t1_us, 50_000), t1_us)
    with DsecEventWriter(path, t_offset_us=START_US) as writer:
        for t_end in tqdm(ends, desc=f"simulating {label}", unit="chunk", disable=not progress, leave=False):
            writer.append(sim.advance(trajectory, int(t_end)))
        return writer.num_events


def _write_text_lines(path: Path, values: np.ndarray) -> None:
    path.write_text("".join(f"{int(v)}\n" for v in values), encoding="utf-8")


def _sample_trajectory(trajectory: Trajectory, t0_us: int, t1_us: int, rate_hz: float) -> Trajectory:
    step = round(1e6 / rate_hz)
    t = np.arange(t0_us, t1_us + 1, step, dtype=np.int64)
    return Trajectory(t, trajectory.interpolate(t))


def generate_synthetic_sequence(
    spec: SyntheticSequenceSpec, root: str | Path, *, name: str | None = None, progress: bool = True
) -> Path:
    """Simulate ``spec`` and write it to ``root`` (which must not exist yet).

    Returns:
        ``root``. The folder appears only when everything has been written.
    """
    root = Path(root)
    if root.exists():
        raise InputError(f"{root} already exists; remove it or choose another folder")
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root.parent, prefix=f".{root.name}.partial-"))
    try:
        _write_sequence(spec, staging, name or root.name, progress)
        staging.rename(root)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return root


def _write_sequence(spec: SyntheticSequenceSpec, root: Path, name: str, progress: bool) -> None:
    protocol = _PROTOCOLS[spec.protocol]
    rig = rig_for(spec)
    scene, trajectory = scene_and_trajectory(spec)
    t1_us = START_US + round(spec.duration_s * 1e6)
    config = replace(spec.events, seed=spec.seed)

    for sub in ("calibration", "events/left", "events/right", "disparity/event", "groundtruth/depth"):
        (root / sub).mkdir(parents=True)
    calib = load_dsec_calibration(
        write_dsec_calibration(
            root / "calibration" / "cam_to_cam.yaml", rig.left, rig.right, rig.T_left_right
        )
    )

    rng_left, rng_right = stereo_rngs(spec.seed)
    cams = {
        "left": (rig.left, trajectory, rng_left),
        "right": (rig.right, trajectory.right_multiply(rig.T_left_right), rng_right),
    }
    num_events = {}
    for side, (camera, traj, rng) in cams.items():
        path = root / "events" / side / "events.h5"
        num_events[side] = _simulate_camera_to_file(
            path, scene, camera, traj, config, rng, t1_us, side, progress
        )

    write_tum(
        root / "groundtruth" / "poses_left.tum",
        _sample_trajectory(trajectory, START_US, t1_us, spec.pose_rate_hz),
        header="T_world_left of the synthetic sequence (timestamps in s on the events' clock)",
    )

    # Ground truth at the protocol's rate: metric depth in the DSI frame, and DSEC disparity PNGs.
    dsi_camera = rig.dsi_camera()
    gt_step = round(1e6 / protocol["gt_rate_hz"])
    gt_times = np.arange(START_US, t1_us + 1, gt_step, dtype=np.int64)
    for i, t in enumerate(tqdm(gt_times, desc="ground truth", unit="map", disable=not progress, leave=False)):
        depth = ground_truth_depth(scene, dsi_camera, trajectory, np.array([t]))[0]
        if spec.gt_max_depth_m is not None:
            depth[depth > spec.gt_max_depth_m] = np.nan
        np.save(root / "groundtruth" / "depth" / f"{i:06d}.npy", depth)
        disparity = depth_to_disparity_rectified(depth, calib, camera=dsi_camera)
        write_disparity_png(root / "disparity" / "event" / disparity_png_name(i), disparity)
    _write_text_lines(root / "groundtruth" / "depth" / "timestamps.txt", gt_times)
    _write_text_lines(root / "disparity" / "timestamps.txt", gt_times)

    duration_us, step_us, reference = protocol["dsi_windows"]
    info = {
        "name": name,
        "protocol": spec.protocol,
        "depth_range_m": protocol["depth_range_m"],
        "dsi_windows": {"duration_us": duration_us, "step_us": step_us, "reference": reference},
        "virtual_P": rig.virtual_P.tolist(),
        "generator": {"version": GENERATOR_VERSION, "opencv": cv2.__version__, **spec.to_dict()},
        "num_events": num_events,
    }
    (root / "sequence.yaml").write_text(yaml.safe_dump(info, sort_keys=False), encoding="utf-8")
