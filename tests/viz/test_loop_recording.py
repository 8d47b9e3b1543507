"""The real loop through ``slam-run --rerun``: its recording, read back, agrees with the run's own outputs.

One offline run (argmax maps) on a small synthetic street is shared by the tests of this module.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from tiny_run import column, read_rrd

from geometry.quaternion import quat_xyzw_to_rotation
from geometry.trajectory import Trajectory
from sequences.dsec.sequence import open_dsec_sequence
from sequences.sequence import Sequence
from sequences.tum import read_tum
from viz.rerun_observer import Decimation, pool

ATOL = 1e-5  # the recording stores float32 (positions of ~10 m), the TUM file 9 decimals


@dataclass
class LoopRun:
    sequence: Sequence
    out: Path
    rrd: dict
    estimate: Trajectory
    estimate_quat_xyzw: np.ndarray  # the quaternion columns of estimate.tum, as written
    gt: Trajectory
    report: dict


@pytest.fixture(scope="module")
def loop_run(small_street_long_root, tmp_path_factory) -> LoopRun:
    """The 1 s small street (192 x 144): 8 DSI windows and more tracked poses than one pose batch of
    the observer (Decimation.pose_batch), so the columns are sent in several batches."""
    from viz.run_entry import main

    base = tmp_path_factory.mktemp("loop_recording")
    out = base / "run"
    with pytest.MonkeyPatch.context() as mp:
        # rerun and matplotlib write under $HOME
        mp.setenv("HOME", str(base / "home"))
        mp.setenv("MPLCONFIGDIR", str(base / "mpl"))
        root = small_street_long_root
        args = ["--sequence", str(root), "--mode", "offline", "--map-source", "argmax", "--threads", "1"]
        assert main([*args, "--rerun", "--out", str(out)]) == 0
    tum = out / "trajectories" / "estimate.tum"
    return LoopRun(
        sequence=open_dsec_sequence(root),
        out=out,
        rrd=read_rrd(out / "recording.rrd"),
        estimate=read_tum(tum),
        estimate_quat_xyzw=np.atleast_2d(np.loadtxt(tum, comments="#"))[:, 4:8],
        gt=read_tum(out / "trajectories" / "gt.tum"),
        report=json.loads((out / "report.json").read_text()),
    )


def _transforms(batches) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times [ns], translations (N, 3), quaternions xyzw (N, 4)) of an entity's Transform3D rows."""
    t, trans = column(batches, "Transform3D:translation")
    t_q, quat = column(batches, "Transform3D:quaternion")
    np.testing.assert_array_equal(t, t_q)
    return t, np.array([v[0] for v in trans], np.float64), np.array([v[0] for v in quat], np.float64)


def _at(t_ns: np.ndarray, wanted_us: np.ndarray) -> np.ndarray:
    """Indices of the rows of ``t_ns`` stamped exactly at each of ``wanted_us``."""
    index = {int(t): i for i, t in enumerate(t_ns)}
    missing = [int(t) for t in wanted_us if int(t) * 1000 not in index]
    assert not missing, f"no transform logged at {missing[:5]} µs"
    return np.array([index[int(t) * 1000] for t in wanted_us])


def _same_sign(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``q`` with each row's sign chosen to match ``ref`` (q and -q are the same rotation)."""
    return q * np.where(np.sum(q * ref, axis=1) < 0, -1.0, 1.0)[:, None]


def test_the_run_records_every_part_of_the_entity_tree(loop_run):
    expected = {
        "/world",
        "/world/cam_left",
        "/world/cam_right",
        "/world/keyframes/gt",
        "/world/keyframes/gt/dsi",
        "/world/keyframes/gt/image",
        "/world/keyframes/gt/image/confidence",
        "/world/keyframes/gt/image/selection",
        "/world/keyframes/gt/image/depth/argmax",
        "/world/keyframes/gt/image/depth/gt",
        "/world/local_map",
        "/world/trajectory/gt",
        "/world/trajectory/estimate",
        "/plots/cost",
        "/plots/inliers",
        "/plots/iterations",
        "/report",
    }
    assert expected <= set(loop_run.rrd), sorted(expected - set(loop_run.rrd))
    assert (loop_run.out / "recording.rrd").stat().st_size > 10_000


def test_sensor_time_is_a_duration_in_ns_of_the_microsecond_clock(loop_run):
    batches = [rb for rb in loop_run.rrd["/world/cam_left"] if "Transform3D:translation" in rb.schema.names]
    assert batches
    for rb in batches:
        assert rb.schema.field("sensor_time").type == pa.duration("ns")
    t_ns, _, _ = _transforms(loop_run.rrd["/world/cam_left"])
    assert np.all(t_ns % 1000 == 0)
    s0, s1 = loop_run.sequence.time_range_us
    assert s0 * 1000 <= t_ns.min() and t_ns.max() <= s1 * 1000


def test_one_camera_pose_per_frame_lost_frames_included(loop_run):
    """Every tracker output moves the camera, LOST ones too (at their predicted pose, with a warning in
    log/tracker); estimate.tum keeps the OK poses only."""
    t_ns, _, _ = _transforms(loop_run.rrd["/world/cam_left"])
    t_us = t_ns // 1000
    tracking = loop_run.report["tracking"]
    assert len(t_us) == len(np.unique(t_us)) == tracking["frames"]
    assert len(loop_run.estimate) >= 10
    extra = np.setdiff1d(t_us, loop_run.estimate.t_us)
    assert len(extra) == tracking["lost"]
    assert len(np.setdiff1d(loop_run.estimate.t_us, t_us)) == 0
    if "/log/tracker" in loop_run.rrd:
        t_log, texts = column(loop_run.rrd["/log/tracker"], "TextLog:text")
        np.testing.assert_array_equal(np.unique(t_log // 1000), extra)
        assert all("lost" in str(text) for text in texts)
    else:
        assert len(extra) == 0


def test_left_camera_transform_is_the_estimate_as_t_world_cam_with_xyzw_quaternions(loop_run):
    t_ns, trans, quat = _transforms(loop_run.rrd["/world/cam_left"])
    rows = _at(t_ns, loop_run.estimate.t_us)
    T = loop_run.estimate.T_world_body
    np.testing.assert_allclose(trans[rows], T[:, :3, 3], atol=ATOL)
    q_file = loop_run.estimate_quat_xyzw
    np.testing.assert_allclose(_same_sign(quat[rows], q_file), q_file, atol=ATOL)
    np.testing.assert_allclose(quat_xyzw_to_rotation(quat[rows]), T[:, :3, :3], atol=ATOL)
    # The drive moves the camera by metres and turns it: the pose, not its inverse, is recorded
    assert np.ptp(T[:, :3, 3], axis=0).max() > 1.0
    inverse_t = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
    assert np.abs(trans[rows] - inverse_t).max() > 0.1
    # Transform3D's relation is left at its default, ParentFromChild (T_world_cam)
    for rb in loop_run.rrd["/world/cam_left"]:
        assert "Transform3D:relation" not in rb.schema.names


def test_right_camera_follows_through_the_rig_extrinsics(loop_run):
    t_ns, trans, quat = _transforms(loop_run.rrd["/world/cam_right"])
    rows = _at(t_ns, loop_run.estimate.t_us)
    T = loop_run.estimate.T_world_body @ loop_run.sequence.rig.T_left_cam["right"]
    np.testing.assert_allclose(trans[rows], T[:, :3, 3], atol=ATOL)
    np.testing.assert_allclose(quat_xyzw_to_rotation(quat[rows]), T[:, :3, :3], atol=ATOL)


def test_diagnostics_are_plotted_at_every_frame(loop_run):
    t_cam, _, _ = _transforms(loop_run.rrd["/world/cam_left"])
    for key in ("cost", "inliers", "iterations"):
        t, values = column(loop_run.rrd[f"/plots/{key}"], "Scalars:scalars")
        np.testing.assert_array_equal(t, t_cam)
        assert np.all(np.isfinite(np.ravel(values)))


def test_estimate_strip_ends_with_the_written_estimate(loop_run):
    t, strips = column(loop_run.rrd["/world/trajectory/estimate"], "LineStrips3D:strips")
    assert len(strips) >= 2  # grown during the run, then the final estimate
    t_cam, _, _ = _transforms(loop_run.rrd["/world/cam_left"])
    assert t[-1] == max(loop_run.estimate.end_us * 1000, t_cam.max())  # at the end of the timeline
    np.testing.assert_allclose(np.array(strips[-1][0]), loop_run.estimate.positions, atol=ATOL)
    _, gt = column(loop_run.rrd["/world/trajectory/gt"], "LineStrips3D:strips")
    np.testing.assert_allclose(np.array(gt[0][0]), loop_run.gt.positions, atol=ATOL)


def test_keyframes_sit_at_the_gt_reference_views(loop_run):
    """Offline maps are built on GT poses: each keyframe transform is T_world_rv of the GT."""
    rrd = loop_run.rrd
    t_kf, _ = column(rrd["/world/keyframes/gt"], "Transform3D:translation", timeline="keyframe")
    np.testing.assert_array_equal(t_kf, np.arange(len(t_kf)))
    assert len(t_kf) >= 2
    t_ns, trans, quat = _transforms(rrd["/world/keyframes/gt"])
    T = loop_run.gt.interpolate(t_ns // 1000)
    np.testing.assert_allclose(trans, T[:, :3, 3], atol=ATOL)
    np.testing.assert_allclose(quat_xyzw_to_rotation(quat), T[:, :3, :3], atol=ATOL)
    t_map, _ = column(rrd["/world/local_map"], "Points3D:positions")
    np.testing.assert_array_equal(t_map, t_ns)  # one local map per keyframe, at its time


def _depth_images(rrd, name):
    import rerun as rr

    batches = rrd[f"/world/keyframes/gt/image/depth/{name}"]
    t, buffers = column(batches, "DepthImage:buffer")
    _, formats = column(batches, "DepthImage:format")
    _, meters = column(batches, "DepthImage:meter")
    _, ranges = column(batches, "DepthImage:depth_range")
    images = []
    for buf, fmt in zip(buffers, formats, strict=True):
        f = fmt[0]
        assert f["channel_datatype"] == rr.ChannelDatatype.F32.value
        images.append(np.frombuffer(bytes(buf[0]), np.float32).reshape(f["height"], f["width"]))
    return t, images, meters, ranges


def test_keyframe_depth_images_are_metres_inside_the_dsi_range(loop_run):
    rrd = loop_run.rrd
    zmin, zmax = loop_run.sequence.depth_range_m
    t, images, meters, ranges = _depth_images(rrd, "argmax")
    _, selections = column(rrd["/world/keyframes/gt/image/selection"], "SegmentationImage:buffer")
    _, sel_formats = column(rrd["/world/keyframes/gt/image/selection"], "SegmentationImage:format")
    t_keyframes, _ = column(rrd["/world/keyframes/gt"], "Transform3D:translation")
    np.testing.assert_array_equal(t, t_keyframes)  # one depth image per keyframe, at its time
    assert all(m == [1.0] for m in meters)
    for r in ranges:
        lo, hi = r[0]
        assert zmin - 1e-6 <= lo < hi <= zmax + 1e-6
    s = Decimation().image_downscale
    cam_h, cam_w = loop_run.sequence.rig.dsi_camera.shape_hw
    for image, buf, fmt in zip(images, selections, sel_formats, strict=True):
        assert image.shape == (-(-cam_h // s), -(-cam_w // s))
        assert np.all(np.isfinite(image))  # 0, not NaN, marks "no depth"
        valid = image > 0
        assert valid.mean() > 0.01
        assert np.all((image[valid] >= zmin - 1e-4) & (image[valid] <= zmax + 1e-4))
        f = fmt[0]
        selection = np.frombuffer(bytes(buf[0]), np.uint8).reshape(f["height"], f["width"])
        np.testing.assert_array_equal(selection == 1, valid)  # a pixel got a depth iff it is selected


def test_gt_depth_images_are_the_pooled_ground_truth(loop_run, small_street_long_spec):
    seq = loop_run.sequence
    gt_max_m = small_street_long_spec.gt_max_depth_m
    t, images, meters, _ = _depth_images(loop_run.rrd, "gt")
    assert len(images) >= 2 and all(m == [1.0] for m in meters)
    s = Decimation().image_downscale
    for t_ns, image in zip(t, images, strict=True):
        found = seq.depth_gt.nearest(int(t_ns // 1000), seq.dsi_windows.step_us // 2)
        assert found is not None
        expected = np.nan_to_num(pool(np.asarray(found[1], np.float32), s, "nearest_depth"), nan=0.0)
        np.testing.assert_array_equal(image, expected)
        assert np.all(np.isfinite(image)) and np.all(image[image > 0] <= gt_max_m + 1e-3)
