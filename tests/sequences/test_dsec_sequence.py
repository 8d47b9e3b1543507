import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from core.errors import InputError
from events import EventArray
from geometry import Trajectory, inverse, make_pose, rotation_to_quat_xyzw
from sequences.dsec import load_dsec_calibration, write_disparity_png, write_dsec_events
from sequences.dsec.disparity import disparity_png_name
from sequences.dsec.sequence import open_dsec_sequence, read_sequence_yaml
from sequences.sequence import DEFAULT_DSI_WINDOWS
from sequences.tum import write_tum

REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "dsec" / "zurich_city_04"
T_OFFSET_US = 36_470_599_680  # zurich_city_04_a's first event on the DSEC clock
WH = (64, 48)
F_RECT, CX_RECT, CY_RECT, BASELINE = 62.0, 31.0, 23.0, 0.5


def _rot(rotvec):
    return Rotation.from_rotvec(rotvec).as_matrix()


def _rows(a):
    return np.asarray(a, dtype=float).tolist()


def synthetic_cam_to_cam(distortion_model="radtan") -> dict:
    """A small 64x48 event-camera rig in the cam_to_cam.yaml layout, with a ~0.5 m baseline."""
    cam = {
        "camera_type": "event",
        "camera_model": "pinhole",
        "camera_matrix": [60.0, 60.5, 32.3, 24.1],
        "distortion_coeffs": [-0.05, 0.02, 0.001, -0.0005],
        "resolution": list(WH),
    }
    if distortion_model is not None:
        cam["distortion_model"] = distortion_model
    rect = {"camera_matrix": [F_RECT, F_RECT, CX_RECT, CY_RECT], "resolution": list(WH)}
    Q = [[1, 0, 0, -CX_RECT], [0, 1, 0, -CY_RECT], [0, 0, 0, F_RECT], [0, 0, 1 / BASELINE, 0]]
    return {
        "intrinsics": {
            "cam0": cam,
            "cam3": dict(cam, camera_matrix=[59.5, 60.0, 31.8, 23.7]),
            "camRect0": rect,
        },
        "extrinsics": {
            "T_10": _rows(make_pose(_rot([0, 0, 0.01]), [-0.04, 0.001, -0.01])),
            "T_21": _rows(make_pose(_rot([0.005, 0, 0]), [-0.40, 0.0, 0.0])),
            "T_32": _rows(make_pose(_rot([0, -0.003, 0]), [-0.06, 0.002, 0.01])),
            "R_rect0": _rows(_rot([0.004, 0.012, -0.002])),
            "R_rect1": _rows(_rot([0.0, -0.005, 0.01])),
            "R_rect3": _rows(_rot([0.003, -0.008, 0.001])),
        },
        "disparity_to_depth": {"cams_03": Q},
    }


CAM_TO_LIDAR = {"T_lidar_camRect1": _rows(make_pose(_rot([-1.2, 1.2, -1.2]), [0.448, 0.255, -0.215]))}


def trajectory(t0_us, t1_us, step_us=50_000):
    t_us = np.arange(t0_us, t1_us + 1, step_us, dtype=np.int64)
    s = (t_us - t_us[0]) / 1e6
    R = _rot(np.outer(s, [0.05, 0.3, -0.1]))
    return Trajectory(t_us, make_pose(R, np.stack([0.5 * s, 0.02 * s, 7.0 * s], axis=1)))


def random_events(rng, n, t0_us, span_us):
    t = t0_us + np.sort(rng.integers(0, span_us, size=n))
    return EventArray(t, rng.integers(0, WH[0], n), rng.integers(0, WH[1], n), rng.choice([-1, 1], n), WH)


def make_sequence(root: Path, *, right=True, poses=True, cam_to_cam=None, seed=0) -> dict:
    """A DSEC-layout folder: calibration, events (0.5 s) and TUM poses covering them; returns the truth."""
    rng = np.random.default_rng(seed)
    (root / "calibration").mkdir(parents=True)
    tree = synthetic_cam_to_cam() if cam_to_cam is None else cam_to_cam
    (root / "calibration" / "cam_to_cam.yaml").write_text(yaml.safe_dump(tree))
    (root / "calibration" / "cam_to_lidar.yaml").write_text(yaml.safe_dump(CAM_TO_LIDAR))
    wh = tuple(tree["intrinsics"]["cam0"]["resolution"])
    truth = {"events": {}}
    for camera, n in (("left", 3000), ("right", 2000)) if right else (("left", 3000),):
        ev = random_events(rng, n, T_OFFSET_US + 1_000, 500_000)
        ev = EventArray(ev.t_us, ev.x % wh[0], ev.y % wh[1], ev.p, wh)
        (root / "events" / camera).mkdir(parents=True)
        write_dsec_events(root / "events" / camera / "events.h5", ev, T_OFFSET_US, chunk_events=512)
        truth["events"][camera] = ev
    truth["trajectory"] = trajectory(T_OFFSET_US - 50_000, T_OFFSET_US + 450_000)
    if poses:
        (root / "groundtruth").mkdir()
        write_tum(root / "groundtruth" / "poses_left.tum", truth["trajectory"])
    return truth


@pytest.fixture(scope="module")
def stereo(tmp_path_factory):
    root = tmp_path_factory.mktemp("dsec") / "synthetic_tiny"
    truth = make_sequence(root)
    return root, truth


def assert_same_events(a, b):
    for name in ("t_us", "x", "y", "p"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


# -- events, poses, rig ---------------------------------------------------------------------------


def test_events_read_back_for_a_window(stereo):
    root, truth = stereo
    with open_dsec_sequence(root) as seq:
        assert seq.cameras == ("left", "right") and seq.rig.is_stereo
        for camera, written in truth["events"].items():
            source = seq.events[camera]
            assert source.sensor_wh == WH and source.num_events == len(written)
            assert source.time_range_us == (written.start_us, written.end_us)
            t0, t1 = T_OFFSET_US + 100_000, T_OFFSET_US + 300_000
            window = source.read(t0, t1)
            assert_same_events(window, written.slice_time(t0, t1))
            assert window.t_us.dtype == np.int64 and len(window) > 500
            assert_same_events(source.read(0, 2**62), written)


def test_trajectory_equals_the_tum_poses_and_right_follows_the_extrinsic(stereo):
    root, truth = stereo
    seq = open_dsec_sequence(root)
    expected = truth["trajectory"]
    np.testing.assert_array_equal(seq.trajectory.t_us, expected.t_us)
    np.testing.assert_allclose(seq.trajectory.T_world_body, expected.T_world_body, atol=1e-8)
    assert "poses_left.tum" in seq.pose_source
    calib = load_dsec_calibration(root / "calibration" / "cam_to_cam.yaml")
    # T_left_right = inverse(T_32 T_21 T_10), written out here from the yaml
    ext = synthetic_cam_to_cam()["extrinsics"]
    T_left_right = np.linalg.inv(np.array(ext["T_32"]) @ np.array(ext["T_21"]) @ np.array(ext["T_10"]))
    np.testing.assert_allclose(seq.rig.T_left_cam["right"], T_left_right, atol=1e-12)
    np.testing.assert_allclose(seq.rig.T_left_cam["right"], calib.T_left_right, atol=1e-15)
    right = seq.camera_trajectory("right")
    np.testing.assert_allclose(right.T_world_body, seq.trajectory.T_world_body @ T_left_right, atol=1e-12)
    assert seq.rig.baseline_m == pytest.approx(0.5, abs=0.02)
    seq.close()


def test_defaults_are_the_dsec_protocol(stereo):
    root, truth = stereo
    seq = open_dsec_sequence(root)
    assert seq.name == "synthetic_tiny" and seq.dataset == "dsec"
    assert seq.depth_range_m == (4.0, 50.0)
    assert seq.dsi_windows == DEFAULT_DSI_WINDOWS["dsec"]
    assert seq.metadata == {} and seq.depth_gt is None
    calib = load_dsec_calibration(root / "calibration" / "cam_to_cam.yaml")
    np.testing.assert_array_equal(seq.rig.virtual_P, calib.virtual_P)
    # Events [t_offset + ~1 ms, + ~0.5 s], poses [t_offset - 50 ms, t_offset + 450 ms]
    start = max(ev.start_us for ev in truth["events"].values())
    assert seq.time_range_us == (start, T_OFFSET_US + 450_000)
    refs = seq.dsi_reference_times()
    np.testing.assert_array_equal(refs, start + 200_000 + np.arange(3) * 100_000)
    assert open_dsec_sequence(root, name="other").name == "other"


def test_monocular_without_right_events(tmp_path):
    truth = make_sequence(tmp_path / "mono", right=False)
    seq = open_dsec_sequence(tmp_path / "mono")
    assert seq.cameras == ("left",) and not seq.rig.is_stereo and seq.rig.baseline_m == 0.0
    assert_same_events(seq.events["left"].read(0, 2**62), truth["events"]["left"])
    with pytest.raises(InputError, match="no camera 'right'"):
        seq.camera_trajectory("right")


def test_event_sources_pickle_and_reopen_after_close(stereo):
    root, truth = stereo
    seq = open_dsec_sequence(root)
    t0, t1 = T_OFFSET_US + 50_000, T_OFFSET_US + 60_000
    copy = pickle.loads(pickle.dumps(seq))
    assert_same_events(copy.events["right"].read(t0, t1), truth["events"]["right"].slice_time(t0, t1))
    seq.close()
    assert_same_events(seq.events["left"].read(t0, t1), truth["events"]["left"].slice_time(t0, t1))
    seq.close()
    copy.close()


def test_poses_from_a_trajectory_or_another_tum_file(stereo, tmp_path):
    root, truth = stereo
    shifted = truth["trajectory"].left_multiply(make_pose(np.eye(3), [1.0, 2.0, 3.0]))
    seq = open_dsec_sequence(root, poses=shifted)
    assert seq.trajectory is shifted and "given" in seq.pose_source
    write_tum(tmp_path / "estimate.txt", shifted)
    seq = open_dsec_sequence(root, poses=tmp_path / "estimate.txt")
    np.testing.assert_allclose(seq.trajectory.positions, shifted.positions, atol=1e-8)
    assert "estimate.txt" in seq.pose_source


# -- LiDAR-IMU pose bag ---------------------------------------------------------------------------


def write_pose_bag(path: Path, T_world_lidar: Trajectory) -> Path:
    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    msgtype = "geometry_msgs/msg/PoseStamped"
    quats = rotation_to_quat_xyzw(T_world_lidar.T_world_body[:, :3, :3])
    with Writer(path) as writer:
        conn = writer.add_connection("/pose", msgtype, typestore=store)
        for i, (t_us, T, q) in enumerate(
            zip(T_world_lidar.t_us, T_world_lidar.T_world_body, quats, strict=True)
        ):
            stamp = types["builtin_interfaces/msg/Time"](
                sec=int(t_us) // 10**6, nanosec=int(t_us) % 10**6 * 1000
            )
            header = types["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="0")
            position = types["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3])
            orientation = types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
            pose = types["geometry_msgs/msg/Pose"](position=position, orientation=orientation)
            msg = types[msgtype](header=header, pose=pose)
            writer.write(conn, int(t_us) * 1000, store.serialize_ros1(msg, msgtype))
    return path


def test_poses_from_a_lidar_bag_go_through_the_hand_eye(stereo, tmp_path):
    root, _ = stereo
    T_world_lidar = trajectory(T_OFFSET_US - 100_000, T_OFFSET_US + 600_000, step_us=100_000)
    bag = write_pose_bag(tmp_path / "pose.bag", T_world_lidar)
    seq = open_dsec_sequence(root, poses=bag)
    tree = synthetic_cam_to_cam()
    # T_lidar_cam0 = T_lidar_camRect1 · R_rect1 · T_10, composed here from the yaml values
    T_lidar_cam0 = (
        np.array(CAM_TO_LIDAR["T_lidar_camRect1"])
        @ make_pose(np.array(tree["extrinsics"]["R_rect1"]), np.zeros(3))
        @ np.array(tree["extrinsics"]["T_10"])
    )
    np.testing.assert_array_equal(seq.trajectory.t_us, T_world_lidar.t_us)
    np.testing.assert_allclose(
        seq.trajectory.T_world_body, T_world_lidar.T_world_body @ T_lidar_cam0, atol=1e-9
    )
    assert "pose.bag" in seq.pose_source and "hand-eye" in seq.pose_source


def test_a_bag_without_cam_to_lidar_says_what_is_missing(tmp_path):
    make_sequence(tmp_path / "seq")
    (tmp_path / "seq" / "calibration" / "cam_to_lidar.yaml").unlink()
    bag = write_pose_bag(tmp_path / "pose.bag", trajectory(T_OFFSET_US, T_OFFSET_US + 500_000))
    with pytest.raises(InputError, match=r"pose bag .*needs.*calibration/cam_to_lidar\.yaml.*missing"):
        open_dsec_sequence(tmp_path / "seq", poses=bag)


# -- depth ground truth ---------------------------------------------------------------------------


def plane_depth(calib, camera, z_rect):
    """Depth Z [m] at every pixel of ``camera`` (left frame) of the plane z = z_rect in camRect0."""
    rays = camera.pixel_rays() + np.array([0.5 / camera.fx, 0.5 / camera.fy, 0.0])  # pixel cell centres
    return z_rect / (rays @ calib.R_rect0[2])  # (R_rect0 · Z r)_z = z_rect


CALIBRATIONS = [
    pytest.param(None, id="synthetic"),
    pytest.param(REFERENCE / "cam_to_cam.yaml", id="zurich_city_04"),
]


@pytest.mark.parametrize("cam_to_cam", CALIBRATIONS)
def test_disparity_of_a_fronto_parallel_plane_gives_its_depth(tmp_path, cam_to_cam):
    if cam_to_cam is not None and not cam_to_cam.is_file():
        pytest.skip(f"DSEC reference calibration {cam_to_cam} is not available")
    tree = None if cam_to_cam is None else yaml.safe_load(cam_to_cam.read_text())
    root = tmp_path / "seq"
    make_sequence(root, right=False, cam_to_cam=tree)
    calib = load_dsec_calibration(root / "calibration" / "cam_to_cam.yaml")
    z_rect = 10.0 if cam_to_cam else 4.0
    # Constant disparity d = f b / Z in the rectified view is the plane z_rect = Z there
    d = calib.disparity_focal_px * calib.disparity_baseline_m / z_rect
    w, h = calib.rect_resolution_wh
    (root / "disparity" / "event").mkdir(parents=True)
    stamps = [T_OFFSET_US + 100_000, T_OFFSET_US + 200_000]
    for i in range(2):
        write_disparity_png(root / "disparity" / "event" / disparity_png_name(i), np.full((h, w), d))
    (root / "disparity" / "timestamps.txt").write_text("".join(f"{t}\n" for t in stamps))

    seq = open_dsec_sequence(root)
    assert len(seq.depth_gt) == 2
    t, depth = seq.depth_gt.nearest(T_OFFSET_US + 190_000, max_dt_us=50_000)
    assert t == stamps[1]
    camera = seq.rig.dsi_camera
    assert depth.shape == camera.shape_hw and depth.dtype == np.float32
    valid = np.isfinite(depth)
    assert valid.mean() > 0.7
    expected = plane_depth(calib, camera, z_rect)
    # The plane is tilted in the left frame by R_rect0 (depth varies ~1 % across the image); PNG steps
    # of 1/256 px and int() pixel assignment keep the error below 0.05 %
    np.testing.assert_allclose(depth[valid], expected[valid], rtol=5e-4)
    assert abs(np.median(depth[valid] / expected[valid]) - 1) < 1e-4


def test_npy_depth_is_preferred_and_loaded_lazily(tmp_path):
    root = tmp_path / "seq"
    make_sequence(root, right=False)
    folder = root / "groundtruth" / "depth"
    folder.mkdir()
    stamps = [T_OFFSET_US + 100_000, T_OFFSET_US + 200_000, T_OFFSET_US + 300_000]
    maps = []
    for i in range(3):
        depth = np.full((WH[1], WH[0]), 5.0 + i, np.float32)
        depth[0, :4] = [np.nan, 0.0, -1.0, np.inf]  # no ground truth, in every spelling
        depth[10, 10] = 12.25
        np.save(folder / f"{i:06d}.npy", depth)
        maps.append(depth)
    (folder / "timestamps.txt").write_text("".join(f"{t}\n" for t in stamps))
    # A disparity folder too: groundtruth/depth wins
    (root / "disparity" / "event").mkdir(parents=True)
    (root / "disparity" / "timestamps.txt").write_text(f"{stamps[0]}\n")

    seq = open_dsec_sequence(root)
    np.testing.assert_array_equal(seq.depth_gt.t_us, stamps)
    (folder / "000002.npy").write_bytes(b"broken later, never loaded")
    t, depth = seq.depth_gt.nearest(T_OFFSET_US + 210_000, 50_000)
    assert t == stamps[1] and depth.dtype == np.float32
    assert np.isnan(depth[0, :4]).all()
    np.testing.assert_array_equal(depth[1:], maps[1][1:])
    assert depth[10, 10] == 12.25
    with pytest.raises(InputError, match=r"000002\.npy"):
        seq.depth_gt.nearest(stamps[2], 0)


def test_bad_depth_folders_name_the_file(tmp_path):
    root = tmp_path / "seq"
    make_sequence(root, right=False)
    folder = root / "groundtruth" / "depth"
    folder.mkdir()
    (folder / "timestamps.txt").write_text(f"{T_OFFSET_US}\n{T_OFFSET_US + 100_000}\n")
    np.save(folder / "000000.npy", np.zeros((3, 3), np.float32))
    with pytest.raises(InputError, match=r"1 depth maps NNNNNN\.npy but .*timestamps\.txt lists 2"):
        open_dsec_sequence(root)
    np.save(folder / "000001.npy", np.zeros((3, 3), np.float32))
    seq = open_dsec_sequence(root)
    with pytest.raises(InputError, match=r"000000\.npy holds a float32 array of shape \(3, 3\)"):
        seq.depth_gt.load(0)
    (folder / "timestamps.txt").unlink()
    with pytest.raises(InputError, match=r"timestamps not found: .*groundtruth/depth/timestamps\.txt"):
        open_dsec_sequence(root)


def test_missing_disparity_png_is_named(tmp_path):
    root = tmp_path / "seq"
    make_sequence(root, right=False)
    (root / "disparity" / "event").mkdir(parents=True)
    write_disparity_png(root / "disparity" / "event" / "000000.png", np.full((WH[1], WH[0]), 8.0))
    (root / "disparity" / "timestamps.txt").write_text(f"{T_OFFSET_US}\n{T_OFFSET_US + 100_000}\n")
    with pytest.raises(InputError, match=r"lacks 1 of the 2 disparity PNGs.*first 000002\.png"):
        open_dsec_sequence(root)
    shutil.rmtree(root / "disparity" / "event")
    with pytest.raises(InputError, match=r"disparity/event is missing"):
        open_dsec_sequence(root)


# -- sequence.yaml ---------------------------------------------------------------------------------


def test_sequence_yaml_sets_protocol_name_pinhole_and_metadata(tmp_path):
    root = tmp_path / "seq"
    make_sequence(root, right=False)
    P = [[50.0, 0.0, 31.0], [0.0, 50.0, 23.0], [0.0, 0.0, 1.0]]
    config = {
        "name": "synthetic_room_tiny",
        "protocol": "mvsec",
        "virtual_P": P,
        "dsi_windows": {"duration_us": 500_000},
        "seed": 7,
        "preset": "mvsec_indoor_flying",
    }
    (root / "sequence.yaml").write_text(yaml.safe_dump(config))
    seq = open_dsec_sequence(root)
    assert seq.name == "synthetic_room_tiny" and seq.dataset == "mvsec"
    assert seq.depth_range_m == (1.0, 6.5)
    # The step and reference keep the protocol's defaults
    assert (seq.dsi_windows.duration_us, seq.dsi_windows.step_us, seq.dsi_windows.reference) == (
        500_000,
        50_000,
        "middle",
    )
    np.testing.assert_array_equal(seq.rig.virtual_P, P)
    assert seq.rig.dsi_camera.fx == 50.0
    assert seq.metadata == {"seed": 7, "preset": "mvsec_indoor_flying"}
    (root / "sequence.yaml").write_text("")  # an empty file means the defaults
    assert open_dsec_sequence(root).depth_range_m == (4.0, 50.0)


def test_equidistant_rig_in_cam_to_cam_format(tmp_path):
    """A synthetic MVSEC-like (fisheye) rig stored in the DSEC layout."""
    root = tmp_path / "seq"
    make_sequence(root, right=False, cam_to_cam=synthetic_cam_to_cam("equidistant"))
    (root / "sequence.yaml").write_text(yaml.safe_dump({"protocol": "mvsec"}))
    seq = open_dsec_sequence(root)
    assert seq.rig.cameras["left"].model == "equidistant"
    (root / "calibration" / "cam_to_cam.yaml").write_text(yaml.safe_dump(synthetic_cam_to_cam(None)))
    assert open_dsec_sequence(root).rig.cameras["left"].model == "radtan"  # the DSEC default


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("protocol: kitti\n", r"sequence\.yaml: 'protocol' must be one of \['dsec', 'mvsec'\]"),
        ("depth_range_m: [50, 4]\n", r"sequence\.yaml: 'depth_range_m' must be \[zmin, zmax\]"),
        ("depth_range_m: 4\n", r"'depth_range_m' must be"),
        ("dsi_windows: {reference: start}\n", r"'dsi_windows\.reference' must be 'end' or 'middle'"),
        ("dsi_windows: {duration: 5}\n", r"unknown key\(s\) \['duration'\] in 'dsi_windows'"),
        ("dsi_windows: {step_us: 0.1}\n", r"'dsi_windows\.step_us' must be a positive integer"),
        ("dsi_windows: {step_us: true}\n", r"'dsi_windows\.step_us' must be a positive integer"),
        ("dsi_windows: 200000\n", r"'dsi_windows' must be a mapping"),
        ("virtual_P: [[1, 2], [3, 4]]\n", r"'virtual_P' must be a 3x3 pinhole"),
        ("name: ''\n", r"'name' must be a non-empty string"),
        ("- a\n- b\n", r"sequence\.yaml must be a yaml mapping"),
        ("name: [unclosed\n", r"Cannot parse .*sequence\.yaml as yaml"),
    ],
)
def test_bad_sequence_yaml_names_the_file_and_key(tmp_path, text, match):
    (tmp_path / "sequence.yaml").write_text(text)
    with pytest.raises(InputError, match=match):
        read_sequence_yaml(tmp_path / "sequence.yaml")


def test_bad_sequence_yaml_fails_open(tmp_path):
    root = tmp_path / "seq"
    make_sequence(root, right=False)
    (root / "sequence.yaml").write_text("protocol: kitti\n")
    with pytest.raises(InputError, match=r"seq/sequence\.yaml: 'protocol'"):
        open_dsec_sequence(root)


# -- missing and inconsistent files ---------------------------------------------------------------


def test_missing_poses_explain_the_options(tmp_path):
    make_sequence(tmp_path / "seq", poses=False)
    with pytest.raises(InputError, match=r"No poses .*groundtruth/poses_left\.tum not found.*--poses FILE"):
        open_dsec_sequence(tmp_path / "seq")
    with pytest.raises(InputError, match=r"Pose file not found: .*nope\.tum"):
        open_dsec_sequence(tmp_path / "seq", poses=tmp_path / "nope.tum")


def test_missing_calibration_and_events_are_named(tmp_path):
    with pytest.raises(InputError, match=r"DSEC sequence folder not found: .*absent"):
        open_dsec_sequence(tmp_path / "absent")
    root = tmp_path / "seq"
    make_sequence(root)
    (root / "events" / "left" / "events.h5").unlink()
    with pytest.raises(InputError, match=r"Left event file not found: .*events/left/events\.h5"):
        open_dsec_sequence(root)
    (root / "calibration" / "cam_to_cam.yaml").unlink()
    with pytest.raises(InputError, match=r"DSEC calibration not found: .*calibration/cam_to_cam\.yaml"):
        open_dsec_sequence(root)


def test_broken_files_are_named(tmp_path):
    root = tmp_path / "seq"
    make_sequence(root)
    (root / "events" / "right" / "events.h5").write_bytes(b"not hdf5")
    with pytest.raises(InputError, match=r"events/right/events\.h5 as HDF5"):
        open_dsec_sequence(root)
    tree = synthetic_cam_to_cam()
    del tree["intrinsics"]["cam3"]["camera_matrix"]
    (root / "calibration" / "cam_to_cam.yaml").write_text(yaml.safe_dump(tree))
    with pytest.raises(InputError, match=r"cam_to_cam\.yaml: missing key 'intrinsics\.cam3\.camera_matrix'"):
        open_dsec_sequence(root)


def test_poses_on_another_clock_are_refused(stereo, tmp_path):
    root, truth = stereo
    relative = Trajectory(truth["trajectory"].t_us - T_OFFSET_US, truth["trajectory"].T_world_body)
    write_tum(tmp_path / "relative.tum", relative)
    with pytest.raises(InputError, match=r"do not overlap in time.*relative\.tum"):
        open_dsec_sequence(root, poses=tmp_path / "relative.tum")


def test_extrinsic_is_consistent_with_the_calibration_inverse(stereo):
    root, _ = stereo
    seq = open_dsec_sequence(root)
    calib = load_dsec_calibration(root / "calibration" / "cam_to_cam.yaml")
    np.testing.assert_allclose(seq.rig.T_left_cam["right"] @ calib.T_right_left, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(inverse(seq.rig.T_left_cam["right"]), calib.T_right_left, atol=1e-12)
