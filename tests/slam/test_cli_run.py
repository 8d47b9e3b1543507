"""slam-run --mode reprojection end to end on a small synthetic street."""

import json

import pytest

from slam.cli.run import main
from slam.window_dsi import WindowDsiBuilder


def test_reprojection_run_writes_the_report(small_street_root, reprojection_inputs, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--sequence", str(small_street_root), "--map-poses", str(reprojection_inputs / "estimate.tum")]
    args += [
        "--weights",
        str(reprojection_inputs / "even.pth"),
        str(reprojection_inputs / "odd.pth"),
        "--num-planes",
        "20",
    ]
    args += ["--max-windows", "2", "--threads", "1", "--out", str(out)]
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["tracking"]["alignment"] == "se3"
    assert 0.005 < report["tracking"]["ate_rmse_m"] < 0.05  # the 5 cm wobble, partly absorbed by alignment
    for source in ("gt", "tracked"):
        for method in ("mcemvs", "derdnet"):
            for f in ("orig", "denser"):
                entry = report["depth"][source][method][f]
                assert set(entry) == {"mae_m", "median_ae_m", "bad_pix_pct", "n_points"}
    assert "relative_change" in report["depth"]
    for name in ("report.md", "config.yaml", "trajectories/gt.tum", "trajectories/map_poses.tum",
                 "trajectory_top_view.png", "trajectory_errors.png"):  # fmt: skip
        assert (out / name).is_file(), name
    assert "| tracked | MC-EMVS | F_orig |" in (out / "report.md").read_text()
    assert "ATE RMSE" in capsys.readouterr().out


def test_offline_mode_refuses_map_poses(small_street_root, reprojection_inputs, tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "--sequence",
        str(small_street_root),
        "--mode",
        "offline",
        "--map-poses",
        str(reprojection_inputs / "estimate.tum"),
    ]
    assert main([*args, "--out", str(out)]) == 2
    assert "--map-poses" in capsys.readouterr().err
    assert not out.exists()


def test_offline_tracking_run_on_argmax_maps(small_street_root, tmp_path, capsys):
    out = tmp_path / "offline"
    args = ["--sequence", str(small_street_root), "--mode", "offline", "--map-source", "argmax"]
    assert main([*args, "--threads", "1", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    t = report["tracking"]
    assert t["frames"] >= 3 and t["lost"] < t["frames"]
    assert t["ate_rmse_m"] < 0.2  # tracked from the GT start against maps on GT poses
    assert (out / "trajectories" / "estimate.tum").is_file()
    assert "offline tracking" in (out / "report.md").read_text()


def test_reprojection_with_tracked_poses(small_street_long_root, tmp_path):
    out = tmp_path / "reprojection"
    args = ["--sequence", str(small_street_long_root), "--map-source", "argmax", "--threads", "1"]
    args += ["--max-windows", "2", "--out", str(out)]
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["mode"] == "reprojection" and "frames" in report["tracking"]
    assert set(report["depth"]) == {"gt", "tracked", "relative_change"}
    assert report["depth"]["tracked"]["derdnet"]["orig"]["n_points"] > 0


def test_online_run_maps_from_its_own_poses(small_street_long_root, tmp_path):
    out = tmp_path / "online"
    args = ["--sequence", str(small_street_long_root), "--mode", "online", "--map-source", "argmax"]
    assert main([*args, "--threads", "1", "--out", str(out)]) == 0
    t = json.loads((out / "report.json").read_text())["tracking"]
    assert t["keyframes"] >= 3  # the GT bootstrap plus keyframes from tracked poses
    assert t["lost"] < t["frames"] / 2
    assert t["ate_rmse_m"] < 0.3  # 0.8 s of driving (~5.6 m), mapping only from tracked poses
    assert "online tracking" in (out / "report.md").read_text()


def test_online_cannot_map_from_ground_truth_depth(small_street_long_root, tmp_path, capsys):
    out = tmp_path / "online"
    args = ["--sequence", str(small_street_long_root), "--mode", "online", "--map-source", "gt"]
    assert main([*args, "--out", str(out)]) == 2
    assert "tracked poses" in capsys.readouterr().err


def test_online_run_records_a_rerun_file_through_the_command(small_street_long_root, tmp_path):
    from viz.run_entry import main as command

    out = tmp_path / "recorded"
    args = [
        "--sequence",
        str(small_street_long_root),
        "--mode",
        "online",
        "--map-source",
        "argmax",
        "--rerun",
    ]
    assert command([*args, "--threads", "1", "--out", str(out)]) == 0
    recording = out / "recording.rrd"
    assert recording.is_file() and recording.stat().st_size > 10_000
    assert not list(tmp_path.glob(".recorded*")), "the recording moved into the run folder"


def test_recording_flags_without_the_viewer_layer_are_refused(small_street_long_root, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--sequence", str(small_street_long_root), "--mode", "online", "--map-source", "argmax"]
    assert main([*args, "--rerun", "--out", str(out)]) == 2
    assert "viz.run_entry" in capsys.readouterr().err


def test_offline_run_records_keyframes_and_poses(small_street_root, tmp_path):
    from viz.run_entry import main as command

    out = tmp_path / "offline_recorded"
    args = ["--sequence", str(small_street_root), "--mode", "offline", "--map-source", "argmax", "--rerun"]
    assert command([*args, "--threads", "1", "--out", str(out)]) == 0
    assert (out / "recording.rrd").stat().st_size > 10_000


def test_reprojection_on_derdnet_keyframes_reuses_their_gt_windows(
    small_street_long_root, tmp_path, monkeypatch
):
    """The default pipeline's gt rows come from the keyframe windows (no GT-pose DSI built twice); they
    must equal a run that builds the gt windows afresh (--map-poses with the same tracked poses), and
    only pooled windows are kept."""
    built = {"gt": [], "other": []}
    plain_build = WindowDsiBuilder.build

    def counting_build(self, t_ref_us, **options):
        built["other" if self.sequence.pose_source == "tracked" else "gt"].append(int(t_ref_us))
        return plain_build(self, t_ref_us, **options)

    monkeypatch.setattr(WindowDsiBuilder, "build", counting_build)
    base = ["--sequence", str(small_street_long_root), "--threads", "1", "--max-windows", "2"]
    tracked = tmp_path / "tracked"
    assert main([*base, "--out", str(tracked)]) == 0
    report = json.loads((tracked / "report.json").read_text())
    stems = {s: sorted(p.stem for p in (tracked / "windows" / s).glob("*.npz")) for s in ("gt", "tracked")}
    assert len(stems["gt"]) == 2 and stems["gt"] == stems["tracked"]
    keyframe_times = sorted(int(p.stem.split("_")[1]) for p in (tracked / "keyframes").glob("*.npz"))
    assert len(keyframe_times) > 2  # more keyframe windows than pooled ones
    assert built["gt"] == keyframe_times  # every GT-pose DSI was built once, for its keyframe
    assert {int(s) for s in stems["gt"]} <= set(keyframe_times)
    assert sorted(built["other"]) == [int(s) for s in stems["tracked"]]
    fresh = tmp_path / "fresh"
    estimate = tracked / "trajectories" / "estimate.tum"
    assert main([*base, "--map-poses", str(estimate), "--out", str(fresh)]) == 0
    again = json.loads((fresh / "report.json").read_text())
    for method in ("mcemvs", "derdnet"):
        for f in ("orig", "denser"):
            for key, value in report["depth"]["gt"][method][f].items():
                assert again["depth"]["gt"][method][f][key] == pytest.approx(value, rel=1e-9), (
                    method,
                    f,
                    key,
                )
            assert again["depth"]["tracked"][method][f]["n_points"] == pytest.approx(
                report["depth"]["tracked"][method][f]["n_points"], rel=1e-3
            )


def test_online_parallel_mapping_flags(small_street_long_root, tmp_path, capsys):
    base = ["--sequence", str(small_street_long_root), "--mode", "online", "--map-source", "argmax"]
    base += ["--threads", "1", "--keyframe-ratio", "0.1"]
    out = tmp_path / "parallel"
    assert main([*base, "--parallel-mapping", "--map-latency", "1", "--out", str(out)]) == 0
    t = json.loads((out / "report.json").read_text())["tracking"]
    assert (
        t["loop_realtime_factor"] >= t["realtime_factor"] > 0
        and t["mapping_wait_s"] >= 0
        and t["bootstrap_s"] > 0
    )
    assert "(whole loop," in (out / "report.md").read_text()
    config = (out / "config.yaml").read_text()
    assert "parallel-mapping: true" in config and "keyframe-ratio: 0.1" in config
    assert main([*base, "--parallel-mapping", "--map-latency", "0", "--out", str(tmp_path / "bad")]) == 2
    assert "map_latency_windows >= 1" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_a_bad_member_count_fails_before_the_run_folder(small_street_long_root, tmp_path, capsys):
    out = tmp_path / "bad"
    argv = ["--sequence", str(small_street_long_root), "--mode", "online", "--map-members", "0"]
    assert main([*argv, "--out", str(out)]) == 2
    assert "--map-members" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".bad.partial-*"))
    reprojection = ["--sequence", str(small_street_long_root), "--map-members", "1", "--out", str(out)]
    assert main(reprojection) == 2
    assert "belongs to --mode offline / online" in capsys.readouterr().err
    assert not out.exists()
