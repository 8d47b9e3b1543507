"""RerunObserver: a tiny run is recorded, read back with rerun's RrdReader, checked against known answers."""

from __future__ import annotations

import numpy as np
from tiny_run import (
    DEPTHS_M,
    KEYFRAME_POSES,
    N_POSES,
    T_LEFT_RIGHT,
    K,
    column,
    make_keyframe,
    read_rrd,
)

from geometry.quaternion import quat_xyzw_to_rotation
from geometry.se3 import make_pose
from slam.observer import PoseUpdate
from viz.rerun_observer import Decimation, RerunObserver, dsi_points, pool, scaled_pinhole


def _transforms(batches):
    t, trans = column(batches, "Transform3D:translation")
    _, quat = column(batches, "Transform3D:quaternion")
    return t, np.array([v[0] for v in trans]), np.array([v[0] for v in quat])


def _image(value_buffer, value_format, dtype):
    fmt = value_format[0]
    return np.frombuffer(bytes(value_buffer[0]), dtype=dtype).reshape(fmt["height"], fmt["width"])


def test_expected_entity_paths(tiny_recording):
    _, rrd = tiny_recording
    expected = {
        "/world",
        "/world/cam_left",
        "/world/cam_right",
        "/world/cam_left/events",
        "/world/cam_right/events",
        "/world/cam_left/tracker_events",
        "/world/cam_left/residual",
        "/world/keyframes/gt",
        "/world/keyframes/gt/dsi",
        "/world/keyframes/gt/image",
        "/world/keyframes/gt/image/confidence",
        "/world/keyframes/gt/image/selection",
        "/world/keyframes/gt/image/depth/derdnet",
        "/world/keyframes/gt/image/depth/mcemvs",
        "/world/keyframes/gt/image/depth/gt",
        "/world/local_map",
        "/world/trajectory/gt",
        "/world/trajectory/estimate",
        "/plots/cost",
        "/plots/inliers",
        "/plots/iterations",
        "/plots/ate_so_far_m",
        "/log/tracker",
        "/report",
    }
    assert expected <= set(rrd), sorted(expected - set(rrd))


def test_left_camera_transforms_match_the_poses(tiny_recording):
    run, rrd = tiny_recording
    t_ns, trans, quat = _transforms(rrd["/world/cam_left"])
    # One transform per pose, stamped at exactly t_us (a duration in ns on the sensor_time timeline)
    np.testing.assert_array_equal(t_ns, run.t_us * 1000)
    np.testing.assert_allclose(trans, run.T_est[:, :3, 3], atol=2e-6)  # stored as float32
    np.testing.assert_allclose(quat_xyzw_to_rotation(quat), run.T_est[:, :3, :3], atol=2e-6)


def test_right_camera_is_left_times_extrinsic(tiny_recording):
    run, rrd = tiny_recording
    _, trans, quat = _transforms(rrd["/world/cam_right"])
    T_world_right = run.T_est @ T_LEFT_RIGHT
    np.testing.assert_allclose(trans, T_world_right[:, :3, 3], atol=2e-6)
    np.testing.assert_allclose(quat_xyzw_to_rotation(quat), T_world_right[:, :3, :3], atol=2e-6)


def test_quaternion_order_is_xyzw(tmp_path):
    """90° about z is (x, y, z, w) = (0, 0, sin 45°, cos 45°) in Rerun, as in TUM files."""
    import rerun as rr

    rec = rr.RecordingStream("q")
    rec.save(tmp_path / "q.rrd")
    obs = RerunObserver(rec)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    obs.on_pose(PoseUpdate(t_us=7, T_world_cam=make_pose(Rz, np.array([1.0, 2.0, 3.0])), status="ok"))
    obs.close()
    _, trans, quat = _transforms(read_rrd(tmp_path / "q.rrd")["/world/cam_left"])
    np.testing.assert_allclose(quat[0], [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-7)
    np.testing.assert_allclose(trans[0], [1.0, 2.0, 3.0])


def test_depth_images_have_meter_one_range_and_round_trip(tiny_recording):
    run, rrd = tiny_recording
    for name in ("derdnet", "mcemvs", "gt"):
        batches = rrd[f"/world/keyframes/gt/image/depth/{name}"]
        _, meters = column(batches, "DepthImage:meter")
        _, ranges = column(batches, "DepthImage:depth_range")
        _, buffers = column(batches, "DepthImage:buffer")
        _, formats = column(batches, "DepthImage:format")
        assert len(buffers) == len(KEYFRAME_POSES)
        assert all(m == [1.0] for m in meters)
        for r in ranges:
            np.testing.assert_allclose(r[0], [DEPTHS_M.min(), DEPTHS_M.max()])
        for k, (buf, fmt) in enumerate(zip(buffers, formats, strict=True)):
            depth = _image(buf, fmt, np.float32)
            np.testing.assert_array_equal(depth, run.expected_depth[k][name])


def test_keyframe_timeline_indexes_keyframe_data_only(tiny_recording):
    run, rrd = tiny_recording
    t_kf, _ = column(rrd["/world/keyframes/gt"], "Transform3D:translation", timeline="keyframe")
    np.testing.assert_array_equal(t_kf, np.arange(len(KEYFRAME_POSES)))
    t_ns, trans, _ = _transforms(rrd["/world/keyframes/gt"])
    np.testing.assert_array_equal(t_ns, run.t_us[list(KEYFRAME_POSES)] * 1000)
    np.testing.assert_allclose(trans, run.T_gt[list(KEYFRAME_POSES), :3, 3], atol=2e-6)
    # Poses logged after a keyframe must not inherit its index
    assert all("keyframe" not in rb.schema.names for rb in rrd["/world/cam_left"])


def test_dsi_points_contain_the_dominant_voxel_in_the_rv_frame(tiny_recording):
    run, rrd = tiny_recording
    _, positions = column(rrd["/world/keyframes/gt/dsi"], "Points3D:positions")
    assert len(positions) == len(KEYFRAME_POSES)
    pts = np.array(positions[0])
    # Voxel (k=3, y=10, x=20) is Z_3 Kv^-1 [20, 10, 1]
    cam = run.keyframes[0].camera
    z = DEPTHS_M[3]
    expected = [(20 - cam.cx) / cam.fx * z, (10 - cam.cy) / cam.fy * z, z]
    assert np.min(np.linalg.norm(pts - expected, axis=1)) < 1e-5
    assert len(pts) <= Decimation().dsi_max_points


def test_pinhole_matches_the_pooled_image(tiny_recording):
    _, rrd = tiny_recording
    _, kmats = column(rrd["/world/keyframes/gt/image"], "Pinhole:image_from_camera")
    _, res = column(rrd["/world/keyframes/gt/image"], "Pinhole:resolution")
    _, fmts = column(rrd["/world/keyframes/gt/image/confidence"], "Image:format")
    fmt = fmts[0][0]
    np.testing.assert_allclose(res[0][0], [fmt["width"], fmt["height"]])
    Kp = np.array(kmats[0][0]).reshape(3, 3).T  # Mat3x3 is stored column-major
    np.testing.assert_allclose(Kp, [[25.0, 0, 15.5], [0, 25.0, 11.5], [0, 0, 1]], atol=1e-6)


def test_estimate_strip_ends_with_the_whole_trajectory(tiny_recording):
    run, rrd = tiny_recording
    _, strips = column(rrd["/world/trajectory/estimate"], "LineStrips3D:strips")
    np.testing.assert_allclose(np.array(strips[-1][0]), run.T_est[:, :3, 3], atol=2e-6)
    _, gt = column(rrd["/world/trajectory/gt"], "LineStrips3D:strips")
    np.testing.assert_allclose(np.array(gt[0][0]), run.T_gt[:, :3, 3], atol=2e-6)


def test_scalars_follow_the_diagnostics(tiny_recording):
    run, rrd = tiny_recording
    t_ns, cost = column(rrd["/plots/cost"], "Scalars:scalars")
    np.testing.assert_array_equal(t_ns, run.t_us * 1000)
    np.testing.assert_allclose(np.ravel(cost), 0.1 + 0.01 * np.arange(N_POSES))


def test_recording_carries_a_blueprint(tiny_recording):
    from rerun.chunk import RrdReader

    run, _ = tiny_recording
    reader = RrdReader(str(run.path))
    assert len(reader.recordings()) == 1
    assert len(reader.blueprints()) >= 1


def test_pool_and_scaled_pinhole_agree():
    """A point projecting to pixel (u, v) lands on (u + 0.5)/s - 0.5 in the pooled image's pinhole."""
    from geometry.camera import PinholeCamera

    cam = PinholeCamera(100.0, 90.0, 40.0, 30.0, (81, 61))
    Ks, wh = scaled_pinhole(cam, 2)
    assert wh == (41, 31)
    p = np.array([0.3, -0.2, 2.0])
    u, v = cam.project(p[None])[0]
    us, vs = (Ks @ (p / p[2]))[:2]
    np.testing.assert_allclose([us, vs], [(u + 0.5) / 2 - 0.5, (v + 0.5) / 2 - 0.5])
    img = np.full((3, 3), np.nan, np.float32)
    img[0, 1], img[1, 0], img[2, 2] = 5.0, 4.0, 7.0
    np.testing.assert_array_equal(pool(img, 2, "nearest_depth"), [[4.0, np.nan], [np.nan, 7.0]])
    np.testing.assert_array_equal(pool(np.arange(16.0).reshape(4, 4), 2, "max"), [[5, 7], [13, 15]])


def test_dsi_points_threshold_and_cap():
    kf, _ = make_keyframe(0, 0, np.eye(4))
    dsi = np.zeros_like(kf.dsi)
    dsi[2, 5, 6], dsi[4, 7, 8], dsi[1, 1, 1] = 10.0, 3.0, 1.0
    pts, z = dsi_points(dsi, DEPTHS_M, kf.camera, threshold_rel=0.2, max_points=100)
    np.testing.assert_allclose(sorted(z), sorted([DEPTHS_M[2], DEPTHS_M[4]]), rtol=1e-6)  # 1.0 < 0.2 * 10
    pts, _ = dsi_points(kf.dsi, DEPTHS_M, kf.camera, threshold_rel=0.0, max_points=50)
    assert 25 <= len(pts) <= 50
    assert dsi_points(np.zeros_like(dsi), DEPTHS_M, kf.camera, 0.2, 100)[0].shape == (0, 3)
    assert K[0, 0] == kf.camera.fx


def test_world_view_coordinates_are_configurable(tmp_path, tiny_recording):
    import rerun as rr

    _, rrd = tiny_recording
    _, xyz = column(rrd["/world"], "ViewCoordinates:xyz")
    assert xyz[0] == [list(rr.ViewCoordinates.RIGHT_HAND_Z_UP.as_arrow_array().to_pylist()[0])]
    rec = rr.RecordingStream("w")
    rec.save(tmp_path / "w.rrd")
    RerunObserver(rec, world_coordinates="RIGHT_HAND_Y_DOWN").close()
    _, xyz = column(read_rrd(tmp_path / "w.rrd")["/world"], "ViewCoordinates:xyz")
    assert xyz[0] == [list(rr.ViewCoordinates.RIGHT_HAND_Y_DOWN.as_arrow_array().to_pylist()[0])]


def test_cameras_can_follow_the_event_poses(tmp_path):
    """camera_poses="events": the mapping poses move the cameras and the tracker's do not."""
    from tiny_run import run_tiny

    path = tmp_path / "e.rrd"
    run = run_tiny(RerunObserver.create("save", path=path, camera_poses="events"))
    rrd = read_rrd(path)
    t_ns, trans, _ = _transforms(rrd["/world/cam_right"])
    idx = list(KEYFRAME_POSES)
    np.testing.assert_array_equal(t_ns, run.t_us[idx] * 1000)
    np.testing.assert_allclose(trans, (run.T_gt[idx] @ T_LEFT_RIGHT)[:, :3, 3], atol=2e-6)


def test_grpc_url_forms():
    from viz.rerun_observer import grpc_url

    assert grpc_url(None) == "rerun+http://127.0.0.1:9876/proxy"
    assert grpc_url("10.0.0.2:9000") == "rerun+http://10.0.0.2:9000/proxy"
    assert grpc_url("9001") == "rerun+http://127.0.0.1:9001/proxy"
    assert grpc_url("rerun+http://h:1/proxy") == "rerun+http://h:1/proxy"


def test_final_estimate_is_shown_at_the_end_of_a_lost_tail(tmp_path):
    """Frames LOST after the estimate's last pose must not leave the growing strip (with their
    predictions) as what the end of the timeline shows."""
    import rerun as rr

    from geometry.trajectory import Trajectory

    rec = rr.RecordingStream("lost")
    rec.save(tmp_path / "lost.rrd")
    obs = RerunObserver(rec)
    n, n_ok = 30, 10
    t_us = 1_000_000 + 10_000 * np.arange(n, dtype=np.int64)
    positions = np.zeros((n, 3))
    positions[:, 0] = 0.1 * np.arange(n)
    T = make_pose(np.repeat(np.eye(3)[None], n, axis=0), positions)
    for i in range(n):
        obs.on_pose(PoseUpdate(t_us=int(t_us[i]), T_world_cam=T[i], status="ok" if i < n_ok else "lost"))
    obs.on_finish(Trajectory(t_us[:n_ok], T[:n_ok]), {})
    rrd = read_rrd(tmp_path / "lost.rrd")
    t_ns, strips = column(rrd["/world/trajectory/estimate"], "LineStrips3D:strips")
    assert t_ns[-1] == t_us[-1] * 1000
    np.testing.assert_allclose(np.array(strips[-1][0]), T[:n_ok, :3, 3], atol=1e-6)
