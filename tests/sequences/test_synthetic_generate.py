"""Synthetic sequences on disk: the DSEC layout, consistent ground truth, atomic output, registry keys."""

import h5py
import hdf5plugin  # noqa: F401  (registers the Blosc filter)
import numpy as np
import pytest
import yaml

from core.errors import InputError
from geometry.camera import dsi_virtual_camera
from sequences import registry
from sequences.dsec import DsecEventFile, load_dsec_calibration, read_disparity_png
from sequences.synthetic import generate
from sequences.synthetic.generate import START_US, SyntheticSequenceSpec, generate_synthetic_sequence, rig_for
from sequences.tum import read_tum

TINY = SyntheticSequenceSpec(
    "street", "dsec_zurich_city_04", "dsec", 0.3, seed=4, resolution_scale=0.2, gt_max_depth_m=100.0
)


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return generate_synthetic_sequence(TINY, tmp_path_factory.mktemp("gen") / "tiny", progress=False)


def test_layout_and_metadata(tiny_root):
    for rel in [
        "calibration/cam_to_cam.yaml",
        "events/left/events.h5",
        "events/right/events.h5",
        "groundtruth/poses_left.tum",
        "groundtruth/depth/timestamps.txt",
        "disparity/timestamps.txt",
        "disparity/event/000000.png",
        "disparity/event/000006.png",  # 4 maps at 10 Hz over 0.3 s, every 2nd index as DSEC
    ]:
        assert (tiny_root / rel).is_file(), rel
    info = yaml.safe_load((tiny_root / "sequence.yaml").read_text())
    assert info["protocol"] == "dsec"
    assert info["depth_range_m"] == [4.0, 50.0]
    assert info["generator"]["seed"] == 4
    assert not any(p.name.startswith(".") for p in tiny_root.parent.iterdir()), "staging folder left behind"


def test_events_and_poses_span_the_sequence(tiny_root):
    rig = rig_for(TINY)
    left = DsecEventFile(tiny_root / "events" / "left" / "events.h5", sensor_wh=rig.left.resolution_wh)
    t0, t1 = left.time_range_us
    assert START_US <= t0 < START_US + 5_000 and START_US + 295_000 < t1 < START_US + 300_000
    ev = left.read(t0, t1 + 1)
    assert len(ev) == left.num_events > 1000
    assert ev.x.max() < rig.left.resolution_wh[0] and ev.y.max() < rig.left.resolution_wh[1]
    poses = read_tum(tiny_root / "groundtruth" / "poses_left.tum")
    assert poses.start_us == START_US and poses.end_us >= START_US + 300_000
    assert np.all(np.diff(poses.t_us) == 5_000)  # 200 Hz


def test_calibration_is_the_scaled_preset(tiny_root):
    rig = rig_for(TINY)
    calib = load_dsec_calibration(tiny_root / "calibration" / "cam_to_cam.yaml")
    np.testing.assert_allclose(calib.left.K, rig.left.K)
    np.testing.assert_allclose(calib.T_left_right, rig.T_left_right, atol=1e-12)
    assert calib.left.resolution_wh == (128, 96)  # 640x480 scaled by 0.2
    assert rig.left.K[0, 0] == pytest.approx(
        0.2 * rig_for(SyntheticSequenceSpec("street", "dsec_zurich_city_04", "dsec", 1.0)).left.K[0, 0]
    )


def test_depth_and_disparity_ground_truth_agree(tiny_root):
    calib = load_dsec_calibration(tiny_root / "calibration" / "cam_to_cam.yaml")
    depth = np.load(tiny_root / "groundtruth" / "depth" / "000002.npy")
    assert depth.dtype == np.float32 and depth.shape == (96, 128)
    assert np.nanmax(depth) <= 100.0  # the LiDAR-like range cut
    assert np.isfinite(depth).mean() > 0.5
    disparity = read_disparity_png(tiny_root / "disparity" / "event" / "000004.png")
    # Median depth from disparity (Z = f b / d) equals the median of the metric maps within 5 %.
    z_disp = calib.disparity_focal_px * calib.disparity_baseline_m / disparity[np.isfinite(disparity)]
    assert np.median(z_disp) == pytest.approx(np.nanmedian(depth), rel=0.05)


def test_existing_folder_is_refused(tiny_root):
    with pytest.raises(InputError, match="already exists"):
        generate_synthetic_sequence(TINY, tiny_root, progress=False)


def test_failed_generation_leaves_nothing(tmp_path, monkeypatch):
    def explode(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(generate, "write_tum", explode)
    with pytest.raises(RuntimeError, match="disk full"):
        generate_synthetic_sequence(TINY, tmp_path / "seq", progress=False)
    assert list(tmp_path.iterdir()) == []


def test_cache_key_follows_the_spec(tmp_path, monkeypatch):
    monkeypatch.setenv("DERD_SLAM_CACHE", str(tmp_path))
    path = registry.synthetic_path("synthetic_street_tiny")
    assert path.parent == tmp_path / "synthetic"
    assert path.name.startswith("synthetic_street_tiny-")
    other = SyntheticSequenceSpec(**{**registry.SYNTHETIC["synthetic_street_tiny"].__dict__, "seed": 9})
    assert registry.spec_key(other) != registry.spec_key(registry.SYNTHETIC["synthetic_street_tiny"])


def test_unknown_and_real_sequences_explain_what_to_do(monkeypatch):
    monkeypatch.delenv("DSEC_ROOT", raising=False)
    with pytest.raises(InputError, match="synthetic_street"):
        registry.open_sequence("no_such_sequence")
    with pytest.raises(InputError, match="DSEC_ROOT"):
        registry.open_sequence("zurich_city_04a")


def test_missing_dsec_drive_lists_the_expected_files(tmp_path):
    with pytest.raises(InputError) as info:
        registry.open_sequence("zurich_city_04a", data_root=tmp_path)
    message = str(info.value)
    for expected in (
        "zurich_city_04_a/events/left/events.h5",
        "zurich_city_04_a/events/right/events.h5",
        "zurich_city_04_a/calibration/cam_to_cam.yaml",
        "zurich_city_04_a_disparity_event.zip",
        "--poses",
    ):
        assert expected in message


def test_dsi_camera_of_the_spec_is_scaled(tiny_root):
    rig = rig_for(TINY)
    cam = dsi_virtual_camera(rig.virtual_P, rig.left.resolution_wh)
    assert cam.shape_hw == (96, 128)


def test_same_spec_gives_identical_files(tiny_root, tmp_path):
    again = generate_synthetic_sequence(TINY, tmp_path / "again", progress=False)
    for side in ("left", "right"):
        with (
            h5py.File(tiny_root / "events" / side / "events.h5") as a,
            h5py.File(again / "events" / side / "events.h5") as b,
        ):
            for key in ("events/x", "events/y", "events/p", "events/t", "ms_to_idx", "t_offset"):
                np.testing.assert_array_equal(a[key][()], b[key][()], err_msg=f"{side} {key}")
    for rel in ("groundtruth/depth/000003.npy", "groundtruth/poses_left.tum", "disparity/event/000004.png"):
        assert (tiny_root / rel).read_bytes() == (again / rel).read_bytes(), rel
