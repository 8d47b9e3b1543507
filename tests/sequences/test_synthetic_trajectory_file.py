"""Synthetic street sequences along a recorded trajectory (TUM file or DSEC odometry bag)."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from core.errors import ConfigError, InputError
from geometry.se3 import inverse, make_pose
from geometry.trajectory import Trajectory
from sequences import registry
from sequences.dsec import DsecEventFile, left_camera_trajectory, load_dsec_calibration, read_pose_bag
from sequences.synthetic.generate import (
    START_US,
    SyntheticSequenceSpec,
    generate_synthetic_sequence,
    rig_for,
    scene_and_trajectory,
)
from sequences.synthetic.scene import camera_pose_looking, rot_z
from sequences.tum import read_tum, write_tum

REAL = Path("/work/shared/reference/dsec/zurich_city_04")
T0_FILE_US = 1_000_000_000  # the file's clock: 1000 s
SPEED, YAW_RATE, CLIMB, PSI0 = 8.0, np.deg2rad(13.0), 0.04, 0.3


def _drive(t_s: np.ndarray) -> np.ndarray:
    """T_W0_cam (N, 4, 4) in a gravity-aligned frame W0: a left curve at 13°/s, 8 m/s, 4 % climb.

    The camera looks horizontally, so its -y axis is exactly W0's z at every pose.
    """
    psi = PSI0 + YAW_RATE * t_s
    x = 3.0 + SPEED / YAW_RATE * (np.sin(psi) - np.sin(PSI0))
    y = -2.0 - SPEED / YAW_RATE * (np.cos(psi) - np.cos(PSI0))
    z = 1.4 + 5.0 + CLIMB * SPEED * t_s
    return np.array(
        [camera_pose_looking((x[i], y[i], z[i]), (np.cos(p), np.sin(p), 0.0)) for i, p in enumerate(psi)]
    )


# the file's world frame: W0 turned and shifted arbitrarily (not gravity-aligned)
_axis = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
_K = np.array([[0, -_axis[2], _axis[1]], [_axis[2], 0, -_axis[0]], [-_axis[1], _axis[0], 0]])
G = make_pose(np.eye(3) + np.sin(0.8) * _K + (1 - np.cos(0.8)) * _K @ _K, (100.0, -50.0, 20.0))


@pytest.fixture(scope="module")
def tum_file(tmp_path_factory):
    t_us = T0_FILE_US + np.arange(201, dtype=np.int64) * 10_000  # 2 s at 100 Hz
    path = tmp_path_factory.mktemp("traj") / "drive.tum"
    write_tum(path, Trajectory(t_us, G @ _drive((t_us - T0_FILE_US) / 1e6)))
    return path


def _spec(path, **kw) -> SyntheticSequenceSpec:
    base = {"seed": 1, "resolution_scale": 0.2, "gt_max_depth_m": 100.0, "trajectory_file": str(path)}
    return SyntheticSequenceSpec("street", "dsec_zurich_city_04", "dsec", 0.3, **{**base, **kw})


def test_tum_trajectory_is_simulated_in_the_documented_scene_frame(tum_file, tmp_path):
    spec = _spec(tum_file, trajectory_start_s=0.5)
    root = generate_synthetic_sequence(spec, tmp_path / "seq", progress=False)
    poses = read_tum(root / "groundtruth" / "poses_left.tum")
    assert poses.start_us == START_US and poses.end_us >= START_US + 300_000
    # Scene frame: z = W0's up, x = the heading 0.5 s in, origin 1.4 m below the camera there.
    psi = PSI0 + YAW_RATE * 0.5
    p0 = _drive(np.array([0.5]))[0, :3, 3]
    R = rot_z(psi).T
    T_scene_file = make_pose(R, -R @ (p0 - (0.0, 0.0, 1.4))) @ inverse(G)
    file_traj = read_tum(tum_file)
    expected = T_scene_file @ file_traj.interpolate(poses.t_us - START_US + T0_FILE_US + 500_000)
    np.testing.assert_allclose(poses.T_world_body, expected, atol=1e-6)
    np.testing.assert_allclose(poses.T_world_body[0], camera_pose_looking((0, 0, 1.4), (1, 0, 0)), atol=1e-6)
    left = DsecEventFile(root / "events" / "left" / "events.h5", sensor_wh=rig_for(spec).left.resolution_wh)
    assert left.num_events > 1000


def test_the_files_bytes_enter_the_cache_key(tum_file, tmp_path):
    copy = tmp_path / "drive.tum"
    copy.write_bytes(tum_file.read_bytes())
    key = registry.spec_key(_spec(copy))
    assert registry.spec_key(_spec(copy)) == key
    traj = read_tum(copy)
    T = traj.T_world_body.copy()
    T[-1, 0, 3] += 0.01  # one pose moves by 1 cm
    write_tum(copy, Trajectory(traj.t_us, T))
    assert registry.spec_key(_spec(copy)) != key
    assert registry.spec_key(_spec(copy, trajectory_start_s=0.1)) != registry.spec_key(_spec(copy))


def test_registered_specs_keep_their_cache_keys():
    # folder names of caches generated before recorded trajectories existed
    assert registry.spec_key(registry.SYNTHETIC["synthetic_street_train1"]) == "ba8500258f10"
    assert registry.spec_key(registry.SYNTHETIC["synthetic_street_train2"]) == "fe4679e7eccc"


def test_training_layouts_are_distinct_and_never_the_held_out_street():
    # the held-out street measures generalisation only while no training drive shares its seed
    street = registry.SYNTHETIC["synthetic_street"]
    train = [s for name, s in registry.SYNTHETIC.items() if name.startswith("synthetic_street_train")]
    seeds = [s.seed for s in train]
    assert len(train) == 24
    assert len(set(seeds)) == len(seeds)
    assert street.seed not in seeds


def test_bad_trajectory_inputs_name_the_file_or_parameter(tum_file, tmp_path):
    with pytest.raises(InputError, match=r"nowhere\.tum"):
        _spec(tmp_path / "nowhere.tum")
    bag = tmp_path / "pose.bag"
    bag.write_bytes(b"")
    with pytest.raises(ConfigError, match="calibration_dir"):
        _spec(bag)
    with pytest.raises(InputError, match=r"cam_to_lidar\.yaml"):
        (tmp_path / "cam_to_cam.yaml").write_text("{}")
        _spec(bag, calibration_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="calibration_dir"):
        _spec(tum_file, calibration_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="speed_mps"):
        _spec(tum_file, speed_mps=5.0)
    with pytest.raises(ConfigError, match="street"):
        replace(_spec(tum_file), scene="room")
    with pytest.raises(ConfigError, match="trajectory_start_s"):
        _spec(tum_file, trajectory_start_s=-1.0)
    with pytest.raises(InputError, match=r"drive\.tum.*trajectory_start_s = 1\.9"):
        scene_and_trajectory(_spec(tum_file, trajectory_start_s=1.9))  # 2 s in the file


@pytest.mark.skipif(not REAL.is_dir(), reason=f"real DSEC zurich_city_04 files not found at {REAL}")
def test_real_zurich_city_04a_drive_generates(tmp_path):
    bag = REAL / "lidar_imu_odometry_pose.bag"
    spec = _spec(bag, calibration_dir=str(REAL), trajectory_start_s=131.0)
    root = generate_synthetic_sequence(spec, tmp_path / "zc04", progress=False)
    poses = read_tum(root / "groundtruth" / "poses_left.tum")
    np.testing.assert_allclose(poses.T_world_body[0, :3, 3], (0.0, 0.0, 1.4), atol=1e-9)
    # a rigid move: the distance driven in 0.3 s is the bag's
    cam = left_camera_trajectory(
        read_pose_bag(bag), load_dsec_calibration(REAL / "cam_to_cam.yaml", REAL / "cam_to_lidar.yaml")
    )
    t0 = cam.start_us + 131_000_000
    p = cam.interpolate(np.array([t0, t0 + 300_000]))[:, :3, 3]
    q = poses.interpolate(np.array([START_US, START_US + 300_000]))[:, :3, 3]
    assert np.linalg.norm(q[1] - q[0]) == pytest.approx(np.linalg.norm(p[1] - p[0]), abs=1e-6)
    assert np.linalg.norm(p[1] - p[0]) > 1.0  # the car is moving there
    left = DsecEventFile(root / "events" / "left" / "events.h5", sensor_wh=rig_for(spec).left.resolution_wh)
    assert left.num_events > 1000
