"""End-to-end smoke test of ``slam-dsi --demo`` and its bad-input behaviour."""

import json

import numpy as np
import pytest

from mapping.dsi_files import read_dsi_npy
from slam.cli.dsi import main


def test_demo_writes_depth_close_to_ground_truth(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["--demo", "--out", str(out)]) == 0
    for name in ["overview.png", "depth_colored.png", "confidence.png", "selection_mask.png", "summary.json"]:
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    stereo = summary["metrics"]["stereo"]
    assert stereo["n_points"] > 2000
    assert stereo["median_ae_m"] < 0.05  # the patches lie at 3-6.5 m; one plane there is 5-21 cm
    dsi = read_dsi_npy(out / "dsi_fused.npy")
    assert dsi.votes.shape == (50, 180, 240)
    depth = np.load(out / "depth_stereo_m.npy")
    assert np.count_nonzero(np.isfinite(depth)) == stereo["n_points"]
    assert "Mean Err [cm]" in capsys.readouterr().out
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir()), "no staging folder is left behind"


def test_demo_refuses_to_overwrite(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("user data")
    assert main(["--demo", "--out", str(tmp_path)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").read_text() == "user data"


def test_bad_depth_range_fails_before_any_output(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["--demo", "--zmin", "5", "--zmax", "3", "--out", str(out)]) == 2
    assert "zmin_m must be smaller than zmax_m" in capsys.readouterr().err
    assert not out.exists()


def test_without_demo_flag_explains_usage(capsys):
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2
    assert "--demo" in capsys.readouterr().err
