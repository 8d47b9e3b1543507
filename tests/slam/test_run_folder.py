"""The slam-run folder: presets and overrides, per-keyframe / per-window files, INCOMPLETE, slam-eval run."""

import json

import numpy as np
import pytest
import yaml

from geometry.se3 import transform_points
from mapping.ply import read_ply
from sequences.dsec.sequence import open_dsec_sequence
from sequences.tum import read_tum
from slam.cli import eval as slam_eval
from slam.cli import run as slam_run
from slam.run_folder import INCOMPLETE


def _reprojection_args(root, inputs, out):
    return [
        "--sequence", str(root), "--map-poses", str(inputs / "estimate.tum"),
        "--weights", str(inputs / "even.pth"), str(inputs / "odd.pth"), "--num-planes", "20",
        "--max-windows", "3", "--threads", "1", "--out", str(out),
    ]  # fmt: skip


@pytest.fixture(scope="module")
def reprojection_run(small_street_root, reprojection_inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "reprojection"
    assert slam_run.main(_reprojection_args(small_street_root, reprojection_inputs, out)) == 0
    return out


@pytest.fixture(scope="module")
def offline_run(small_street_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "offline"
    args = ["--sequence", str(small_street_root), "--mode", "offline", "--map-source", "argmax"]
    assert slam_run.main([*args, "--threads", "1", "--out", str(out)]) == 0
    return out


def test_finished_runs_are_not_marked_incomplete(reprojection_run, offline_run):
    for run in (reprojection_run, offline_run):
        assert not (run / INCOMPLETE).exists()
        assert (run / "report.json").is_file()


def test_reprojection_windows_hold_the_reported_pixels(reprojection_run):
    report = json.loads((reprojection_run / "report.json").read_text())
    for source in ("gt", "tracked"):
        files = sorted((reprojection_run / "windows" / source).glob("*.npz"))
        assert len(files) == 3
        total = 0
        for path in files:
            with np.load(path) as w:
                d = w["depth_derdnet_orig"]
                total += int(np.count_nonzero(np.isfinite(d)))
                # GT is stored exactly where some estimate is, nowhere else
                any_estimate = np.zeros(d.shape, bool)
                for key in w.files:
                    if key.startswith("depth_") and key != "depth_gt":
                        any_estimate |= np.isfinite(w[key])
                assert not np.isfinite(w["depth_gt"][~any_estimate]).any()
                assert w["T_world_rv"].shape == (4, 4) and str(w["cameras"]) == "stereo"
        assert total == report["depth"][source]["derdnet"]["orig"]["n_points"]
        # the same-pixel pairing: DERD-Net and MC-EMVS both finite, GT valid, over all windows
        errors, reference = [], []
        for path in files:
            with np.load(path) as w:
                d, m, gt = w["depth_derdnet_orig"], w["depth_mcemvs_orig"], w["depth_gt"]
                both = np.isfinite(d) & np.isfinite(m) & (gt > 0)
                errors.append(np.abs(d[both] - gt[both]))
                reference.append(np.abs(m[both] - gt[both]))
        paired = report["depth_same_pixels"][source]["orig"]
        assert paired["n_points"] == sum(e.size for e in errors) > 0
        assert paired["mae_m"] == pytest.approx(np.concatenate(errors).mean(), rel=1e-6)
        assert paired["reference_mae_m"] == pytest.approx(np.concatenate(reference).mean(), rel=1e-6)


def test_window_cloud_is_the_derdnet_depth_in_the_world_frame(reprojection_run):
    path = sorted((reprojection_run / "windows" / "tracked").glob("*.npz"))[1]
    with np.load(path) as w:
        d, K, T = w["depth_derdnet_orig"], w["K"], w["T_world_rv"]
    points, fields = read_ply(path.with_suffix(".ply"))
    v, u = np.nonzero(np.isfinite(d))
    z = d[v, u]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(z)], axis=1)
    expected = transform_points(T, rays * z[:, None])
    np.testing.assert_allclose(points, expected, rtol=0, atol=1e-4 * np.abs(expected).max())
    np.testing.assert_allclose(fields["depth"], z, rtol=1e-6)


def test_slam_eval_reproduces_the_reprojection_report(reprojection_run, tmp_path, capsys):
    original = json.loads((reprojection_run / "report.json").read_text())
    out = tmp_path / "reeval"
    assert slam_eval.main(["run", str(reprojection_run), "--out", str(out)]) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["figures"] == original["figures"]
    for section in ("depth", "depth_full"):
        for source, by_method in original[section].items():
            for method, by_filter in by_method.items():
                for f, values in by_filter.items():
                    for key, value in values.items():
                        assert again[section][source][method][f][key] == pytest.approx(
                            value, rel=1e-9, abs=1e-12
                        )
    # the GT-class split, pooled again from the window files' gt_class
    split, split_again = original["depth_by_gt_class"], again["depth_by_gt_class"]
    assert set(split) == {"gt", "tracked"}
    for source, by_method in split.items():
        for method, by_filter in by_method.items():
            for f, classes in by_filter.items():
                mae = original["depth"][source][method][f]["mae_m"]
                assert sum(c["contribution_m"] for c in classes.values()) == pytest.approx(mae, rel=1e-9)
                for name, fields in classes.items():
                    for key, value in fields.items():
                        assert split_again[source][method][f][name][key] == pytest.approx(
                            value, rel=1e-9, abs=1e-12, nan_ok=True
                        )
    # DERD-Net against MC-EMVS on the pixels both estimated, pooled again from the window files
    for source, by_filter in original["depth_same_pixels"].items():
        for f, paired in by_filter.items():
            assert paired["n_points"] > 0
            for key, value in paired.items():
                assert again["depth_same_pixels"][source][f][key] == pytest.approx(value, rel=1e-9)
    for key in ("ate_rmse_m", "are_rmse_deg", "num_pairs"):
        assert again["tracking"][key] == pytest.approx(original["tracking"][key], rel=1e-6)
    assert "| tracked | DERD-Net | F_orig |" in capsys.readouterr().out
    report_md = (reprojection_run / "report.md").read_text()
    assert "Where the mean errors come from." in report_md and "| Observable Err [m] |" in report_md
    assert "On the same pixels:" in report_md and "| gt | F_orig |" in report_md


def test_slam_eval_run_dir_shorthand_and_other_alignment(reprojection_run, tmp_path):
    out = tmp_path / "none"
    assert slam_eval.main([str(reprojection_run), "--alignment", "none", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["tracking"]["alignment"] == "none"
    # unaligned, the 5 cm wobble along x is seen in full: RMSE of 0.05 sin(.) over the windows' span
    assert 0.01 < report["tracking"]["ate_rmse_m"] < 0.055
    assert (out / "trajectory_top_view.png").is_file()


def test_offline_keyframes_hold_depth_and_cloud(offline_run, small_street_root):
    files = sorted((offline_run / "keyframes").glob("*.npz"))
    assert files, "one file per keyframe"
    seq = open_dsec_sequence(small_street_root)
    for path in files:
        with np.load(path) as w:
            t_us, d, T = int(w["t_us"]), w["depth_argmax"], w["T_world_rv"]
            assert str(w["pose_source"]) == "gt"
            np.testing.assert_allclose(T, seq.trajectory.interpolate(np.array([t_us]))[0], atol=1e-9)
            np.testing.assert_array_equal(w["selection"], np.isfinite(d))
            assert np.nanmin(d) >= 4.0 - 1e-6 and np.nanmax(d) <= 50.0 + 1e-6  # the DSEC protocol's range
        points, fields = read_ply(path.with_suffix(".ply"))
        assert len(points) == np.count_nonzero(np.isfinite(d))
        # every point lies at its depth in front of the reference view
        z_rv = transform_points(np.linalg.inv(T), points.astype(np.float64))[:, 2]
        np.testing.assert_allclose(z_rv, fields["depth"], rtol=1e-5)


def test_slam_eval_reproduces_the_offline_report(offline_run, tmp_path):
    original = json.loads((offline_run / "report.json").read_text())
    out = tmp_path / "reeval"
    assert slam_eval.main(["run", str(offline_run), "--out", str(out)]) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["tracking"]["ate_rmse_m"] == pytest.approx(original["tracking"]["ate_rmse_m"], rel=1e-6)
    assert again["tracking"]["unaligned"]["are_rmse_deg"] == pytest.approx(
        original["tracking"]["unaligned"]["are_rmse_deg"], rel=1e-6
    )


def test_resolved_config_repeats_the_run(reprojection_run, small_street_root, tmp_path):
    config = yaml.safe_load((reprojection_run / "config.yaml").read_text())
    assert config["max-windows"] == 3 and config["num-planes"] == 20 and "out" not in config
    out = tmp_path / "again"
    assert slam_run.main(["--config", str(reprojection_run / "config.yaml"), "--out", str(out)]) == 0
    first = json.loads((reprojection_run / "report.json").read_text())["depth"]
    second = json.loads((out / "report.json").read_text())["depth"]
    assert first == second


def test_preset_values_and_command_line_overrides(small_street_root, tmp_path):
    preset = tmp_path / "preset.yaml"
    preset.write_text(
        yaml.safe_dump(
            {
                "sequence": str(small_street_root),
                "mode": "offline",
                "map-source": "argmax",
                "max_windows": 2,
                "monocular": True,
                "threads": 1,
            }
        )
    )
    parser = slam_run._parser()
    from slam.cli.presets import parse_with_preset

    args = parse_with_preset(parser, ["--config", str(preset), "--no-monocular", "--max-windows", "5"])
    assert (args.mode, args.map_source, args.threads) == ("offline", "argmax", 1)
    assert args.max_windows == 5 and args.monocular is False  # the command line wins
    args = parse_with_preset(slam_run._parser(), ["--config", str(preset)])
    assert args.monocular is True and args.max_windows == 2


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ({"mood": "offline"}, "unknown option 'mood'"),
        ({"mode": "sideways"}, "--mode must be one of"),
        ({"time-range": [1.0]}, "--time-range takes a list of 2 values"),
        ({"num-planes": "many"}, "--num-planes 'many'"),
        ({"monocular": "yes"}, "--monocular takes true or false"),
        ({"out": "somewhere"}, "pass it on the command line"),
    ],
)
def test_bad_presets_are_clear_errors(tmp_path, capsys, content, message):
    preset = tmp_path / "bad.yaml"
    preset.write_text(yaml.safe_dump(content))
    assert slam_run.main(["--config", str(preset), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert message in err and "bad.yaml" in err
    assert not (tmp_path / "run").exists()


def test_missing_preset_is_a_clear_error(tmp_path, capsys):
    assert slam_run.main(["--config", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in capsys.readouterr().err


def test_interrupted_run_stays_marked_incomplete(small_street_root, tmp_path, monkeypatch, capsys):
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(slam_run, "track", interrupt)
    out = tmp_path / "interrupted"
    args = ["--sequence", str(small_street_root), "--mode", "offline", "--map-source", "argmax"]
    assert slam_run.main([*args, "--out", str(out)]) == 130
    assert "interrupted (Ctrl-C)" in (out / INCOMPLETE).read_text()
    assert (out / "config.yaml").is_file() and not (out / "report.json").exists()
    capsys.readouterr()
    assert slam_eval.main(["run", str(out), "--out", str(tmp_path / "eval")]) == 2
    assert "incomplete run" in capsys.readouterr().err
    # and the folder is never reused
    assert slam_run.main([*args, "--out", str(out)]) == 2


def test_checked_in_presets_parse(tmp_path):
    from pathlib import Path

    from slam.cli.presets import load_preset

    presets = sorted((Path(__file__).parents[2] / "configs" / "run").glob("*.yaml"))
    assert len(presets) >= 4
    for preset in presets:
        values = load_preset(slam_run._parser(), preset)
        assert values["mode"] in ("reprojection", "offline", "online"), preset.name


def test_tum_estimate_is_written_for_offline_runs(offline_run):
    estimate = read_tum(offline_run / "trajectories" / "estimate.tum")
    report = json.loads((offline_run / "report.json").read_text())
    assert len(estimate.t_us) == report["tracking"]["frames"] - report["tracking"]["lost"]


def test_multipixel_runs_map_the_3x3_neighbourhoods(small_street_root, reprojection_inputs, tmp_path):
    from test_depth_comparison import tiny_checkpoint

    tiny_checkpoint(tmp_path / "multi_even.pth", 9, 0)
    tiny_checkpoint(tmp_path / "multi_odd.pth", 9, 1)
    out = tmp_path / "multipixel"
    args = _reprojection_args(small_street_root, reprojection_inputs, out)
    i = args.index("--weights")
    args[i + 1 : i + 3] = [str(tmp_path / "multi_even.pth"), str(tmp_path / "multi_odd.pth")]
    assert slam_run.main([*args, "--multipixel"]) == 0
    report = json.loads((out / "report.json").read_text())
    for path in sorted((out / "windows" / "gt").glob("*.npz")):
        with np.load(path) as w:
            derd, selected = np.isfinite(w["depth_derdnet_orig"]), w["selection_orig"]
            # every selected pixel's 3x3 neighbourhood (inside the 3-pixel border) has a depth
            assert derd[selected].all() and derd.sum() > 2 * selected.sum()
    assert (
        report["depth"]["gt"]["derdnet"]["orig"]["n_points"]
        > report["depth"]["gt"]["mcemvs"]["orig"]["n_points"]
    )


def test_single_pixel_weights_are_refused_for_multipixel(
    small_street_root, reprojection_inputs, tmp_path, capsys
):
    args = _reprojection_args(small_street_root, reprojection_inputs, tmp_path / "run")
    assert slam_run.main([*args, "--multipixel"]) == 2
    assert "networks have 9" in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_depth_grid_shows_the_middle_window_of_both_pose_sources(reprojection_run):
    import cv2

    report = json.loads((reprojection_run / "report.json").read_text())
    t_us = report["figures"]["depth_comparison"]["t_us"]
    grid = cv2.imread(str(reprojection_run / "depth_comparison.png"))
    with np.load(reprojection_run / "windows" / "tracked" / f"{t_us}.npz") as w:
        w_px, h_px = (int(v) for v in w["size_wh"])
        derd = np.isfinite(w["depth_derdnet_orig"])
        classes = w["gt_class"]
    assert grid.shape == (2 * h_px, 5 * w_px, 3)
    tile = grid[h_px:, 2 * w_px : 3 * w_px].copy()
    tile[:24] = 0  # the label
    lit = tile.any(axis=2)
    assert np.array_equal(lit[24:], derd[24:])  # coloured exactly where DERD-Net gave a depth
    # the GT-class column: each DERD-Net pixel with GT in its class's colour (PNG is lossless)
    from slam.cli.run_figures import CLASS_BGR

    tile = grid[h_px:, 4 * w_px :][24:]
    for code, bgr in CLASS_BGR.items():
        np.testing.assert_array_equal(np.all(tile == bgr, axis=2), (derd & (classes == code))[24:])
    assert "![depth comparison](depth_comparison.png)" in (reprojection_run / "report.md").read_text()
