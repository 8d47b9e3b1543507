"""slam-data and slam-dsi --sequence on a generated folder and on the registry."""

import json

import cv2
import numpy as np
import pytest

from mapping.dsi_files import read_dsi_npy
from slam.cli import data as data_cli
from slam.cli.dsi import main as dsi_main


def test_dsi_writes_one_window_at_a_time(small_street_root, tmp_path, capsys):
    out = tmp_path / "one"
    code = dsi_main(
        ["--sequence", str(small_street_root), "--time", "1.3", "--num-planes", "60", "--out", str(out)]
    )
    assert code == 0
    files = ["dsi.npy", "dsi.json", "depth_argmax.npy", "confidence.npy", "mask_orig.png"]
    files += ["mask_denser.png", "depth_gt.npy", "overview.png", "meta.json"]
    for name in files:
        assert (out / name).is_file(), name
    meta = json.loads((out / "meta.json").read_text())
    assert meta["t_ref_us"] == 1_300_000 and meta["window_us"] == [
        1_100_000,
        1_300_000,
    ]  # DSEC: RV at the end
    assert meta["depth_planes"]["num_planes"] == 60 and len(meta["depth_planes"]["depths_m"]) == 60
    dsi = read_dsi_npy(out / "dsi.npy")
    np.testing.assert_allclose(dsi.grid.T_world_rv, meta["T_world_rv"])
    depth, gt = np.load(out / "depth_argmax.npy"), np.load(out / "depth_gt.npy")
    assert gt.min() == 0.0 and gt.max() <= 100.0  # 0 marks pixels without ground truth
    sel = np.isfinite(depth) & (gt > 0)
    assert np.count_nonzero(np.isfinite(depth)) == meta["n_points"] > 300
    assert np.median(np.abs(depth[sel] - gt[sel]) / gt[sel]) < 0.10
    denser = cv2.imread(str(out / "mask_denser.png"), cv2.IMREAD_GRAYSCALE)
    orig = cv2.imread(str(out / "mask_orig.png"), cv2.IMREAD_GRAYSCALE)
    assert np.count_nonzero(denser) > np.count_nonzero(orig)
    assert "MC-EMVS argmax (stereo, F_orig)" in capsys.readouterr().out


def test_dsi_several_windows_pool_their_metrics(small_street_root, tmp_path):
    out = tmp_path / "many"
    args = ["--sequence", str(small_street_root), "--count", "2", "--num-planes", "60", "--monocular"]
    assert dsi_main([*args, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["windows"]) == 2 and summary["cameras"] == "left"
    assert np.diff(summary["windows"]).tolist() == [100_000]
    assert (out / "window_001" / "dsi.npy").is_file()
    metas = [json.loads((out / f"window_00{i}" / "meta.json").read_text()) for i in range(2)]
    assert summary["metrics"]["n_points"] == sum(m["n_points"] for m in metas)


def test_dsi_time_outside_the_sequence_is_a_clear_error(small_street_root, tmp_path, capsys):
    out = tmp_path / "run"
    assert dsi_main(["--sequence", str(small_street_root), "--time", "30", "--out", str(out)]) == 2
    assert "sequence clock" in capsys.readouterr().err
    assert not out.exists()


def test_data_info_describes_a_folder(small_street_root, capsys):
    assert data_cli.main(["info", str(small_street_root)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["cameras"]["left"]["resolution_wh"] == [192, 144]
    assert info["cameras"]["left"]["model"] == "radtan"
    assert info["cameras"]["right"]["events"] > 1000
    assert info["baseline_m"] == pytest.approx(0.599, abs=1e-3)
    assert info["dsi_windows"] == {"duration_us": 200_000, "step_us": 100_000, "reference": "end"}
    assert info["depth_gt_frames"] == 5
    assert "poses_left.tum" in info["poses"]["source"]


def test_data_list_and_generate_into_the_cache(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DERD_SLAM_CACHE", str(tmp_path))
    assert data_cli.main(["list"]) == 0
    listing = capsys.readouterr().out
    assert "synthetic_street " in listing and "zurich_city_04a" in listing and "[cached]" not in listing
    assert data_cli.main(["generate", "synthetic_street_tiny"]) == 0
    path = capsys.readouterr().out.strip().splitlines()[-1]
    assert path.startswith(str(tmp_path / "synthetic" / "synthetic_street_tiny-"))
    assert data_cli.main(["list"]) == 0
    assert "[cached]" in capsys.readouterr().out


def test_data_generate_rejects_unknown_names(capsys):
    assert data_cli.main(["generate", "zurich_city_04a"]) == 2
    assert "not synthetic" in capsys.readouterr().err


def test_data_list_discovers_dsec_folders(small_street_root, tmp_path, monkeypatch, capsys):
    root = tmp_path / "dsec"
    root.mkdir()
    (root / "zurich_city_09_b").symlink_to(small_street_root, target_is_directory=True)
    monkeypatch.setenv("DSEC_ROOT", str(root))
    assert data_cli.main(["list"]) == 0
    assert "zurich_city_09_b" in capsys.readouterr().out
    assert data_cli.main(["info", "zurich_city_09_b"]) == 0
    assert json.loads(capsys.readouterr().out)["name"] == "zurich_city_09_b"
