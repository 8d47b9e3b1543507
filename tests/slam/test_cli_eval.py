"""``slam-eval depth`` end to end on the small synthetic street with tiny random checkpoints."""

import json
from pathlib import Path

import cv2
import pytest
import torch
from test_depth_comparison import TEN_METRICS, tiny_checkpoint
from test_depth_comparison import D as D_PLANES

from slam.cli.eval import FIGURE_COLUMNS, main
from slam.depth_comparison import CAMERA_SETUPS, FILTERS, METHODS

PAPER_HEADERS = (
    "Algorithm",
    "Modality",
    "Mean Err [m]",
    "Median Err [m]",
    "bad-pix [%]",
    "SILog Err [×100]",
    "AErrR [%]",
    "log RMSE [×100]",
    "δ < 1.25 [%]",
    "δ < 1.25² [%]",
    "δ < 1.25³ [%]",
    "#Points [million]",
)
# D of the tiny networks (tests/slam/test_depth_comparison.py), as a command-line value
D = str(D_PLANES)


def _save(path: Path, outputs: int, seed: int, **range_m) -> str:
    tiny_checkpoint(path, outputs, seed, **range_m)
    return str(path)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("cli_weights")
    return {
        "single": [_save(d / "s_even.pth", 1, 0), _save(d / "s_odd.pth", 1, 1)],
        "multi": [_save(d / "m_even.pth", 9, 2), _save(d / "m_odd.pth", 9, 3)],
        "mvsec_range": [_save(d / "r_even.pth", 1, 0, zmin=1.0, zmax=6.5)] * 2,
    }


def _args(root, out, weights, *extra):
    return [
        "depth",
        "--sequence",
        str(root),
        "--weights-single",
        *weights["single"],
        "--weights-multi",
        *weights["multi"],
        "--threads",
        "1",
        "--num-planes",
        D,
        "--out",
        str(out),
        *extra,
    ]


@pytest.fixture(scope="module")
def run_dir(small_street_root, weights, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "depth"
    assert main(_args(small_street_root, out, weights, "--max-windows", "2", "--figure-rows", "2")) == 0
    return out


def test_json_has_every_combination(run_dir):
    report = json.loads((run_dir / "report.json").read_text())
    assert report["length_unit"] == "m" and report["dataset"] == "dsec"
    assert len(report["windows_us"]) == 2
    found = {(r["cameras"], r["method"], r["filter"]): r["metrics"] for r in report["results"]}
    assert set(found) == {(c, m, f) for c in CAMERA_SETUPS for m in METHODS for f in FILTERS}
    for key, metrics in found.items():
        assert all(metrics[name] is not None for name in TEN_METRICS), key
    # the GT-class split covers the same points: its contributions add up to the mean error
    for r in report["results"]:
        split = r["by_gt_class"]
        assert set(split) == {"smooth", "discontinuity", "beyond_range", "beside_occluder"}
        total = sum(c["contribution_m"] for c in split.values())
        assert total == pytest.approx(r["metrics"]["mae_m"], rel=1e-9), (r["method"], r["filter"])
        assert all(c["floor_m"] <= c["contribution_m"] + 1e-12 for c in split.values())
    assert report["weights"]["single"] == [str(Path(p)) for p in report["weights"]["single"]]


def test_markdown_has_the_papers_tables(run_dir):
    text = (run_dir / "report.md").read_text()
    for header in PAPER_HEADERS:
        assert header in text, header
    assert "## Stereo" in text and "## Monocular" in text
    for row in ("| MC-EMVS | stereo + F_orig |", "| EMVS + MF | monocular + F_denser |", "| DERD-Net |"):
        assert row in text, row
    # 2 setups x 2 filters, in the metric tables, the same-pixel tables and the tables split by GT class
    assert text.count("| DERD-Net multi-pixel without EL |") == 12
    assert text.count("Where the mean errors come from.") == 2
    assert text.count("On the same pixels:") == 2
    assert "| Algorithm | Modality | #Points | Mean Err [m] | EMVS Mean Err [m] | Ratio |" in text


def test_figure_is_a_grid_of_windows_by_columns(run_dir):
    image = cv2.imread(str(run_dir / "fig_comparison.png"))
    # 2 windows x 5 columns of the 192x144 DSI images
    assert image.shape == (2 * 144, len(FIGURE_COLUMNS) * 192, 3)
    assert image.std() > 0


def _fails_cleanly(capsys, argv, out: Path, *words) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    for word in words:
        assert word in err, (word, err)
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.partial-*"))
    return err


def test_without_weights_and_no_shipped_ones_the_flags_are_named(
    small_street_root, tmp_path, capsys, monkeypatch
):
    import mapping.derdnet.shipped as shipped

    monkeypatch.setattr(shipped, "weights_folder", lambda: tmp_path / "no_weights")
    out = tmp_path / "out"
    argv = ["depth", "--sequence", str(small_street_root), "--out", str(out)]
    _fails_cleanly(capsys, argv, out, "--weights-single EVEN ODD", "--weights-multi EVEN ODD")


def test_missing_weight_file(small_street_root, weights, tmp_path, capsys):
    out = tmp_path / "out"
    bad = dict(weights, single=[weights["single"][0], str(tmp_path / "nope.pth")])
    _fails_cleanly(capsys, _args(small_street_root, out, bad), out, "nope.pth", "does not exist")


def test_weights_for_another_d(small_street_root, weights, tmp_path, capsys):
    out = tmp_path / "out"
    argv = _args(small_street_root, out, weights)
    argv[argv.index("--num-planes") + 1] = "50"
    _fails_cleanly(capsys, argv, out, "D = 20 planes", "the DSI has D = 50", "--weights-single")


def test_weights_for_another_depth_range(small_street_root, weights, tmp_path, capsys):
    out = tmp_path / "out"
    bad = dict(weights, single=weights["mvsec_range"])
    _fails_cleanly(capsys, _args(small_street_root, out, bad), out, "1-6.5 m", "4-50 m", "--weights-single")


def test_existing_output_folder_is_refused(small_street_root, weights, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(_args(small_street_root, out, weights)) == 2
    assert "already exists" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


ES_PTAM = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "dsec" / "es-ptam"


def test_traj_reproduces_es_ptam_and_writes_plots(tmp_path, capsys):
    if not ES_PTAM.is_dir():
        pytest.skip(f"ES-PTAM reference results not found at {ES_PTAM}")
    out = tmp_path / "traj"
    args = [
        "traj",
        str(ES_PTAM / "zurich_city_04_a" / "stamped_traj_estimate.txt"),
        str(ES_PTAM / "zurich_city_04_stamped_groundtruth_left_event_camera.txt"),
        "--window",
        str(ES_PTAM / "zurich_city_04_a" / "start_end_time.yaml"),
        "--out",
        str(out),
    ]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["ate_rmse_m"] == pytest.approx(1.3162, abs=1e-4)
    assert result["are_rmse_deg"] == pytest.approx(3.1696, abs=1e-3)
    assert result["alignment"] == "se3" and result["num_pairs"] == 328
    for name in ("trajectory_errors.json", "trajectory_top_view.png", "trajectory_errors.png"):
        assert (out / name).is_file()


def test_traj_on_a_missing_file_is_a_clear_error(tmp_path, capsys):
    assert main(["traj", str(tmp_path / "nope.txt"), str(tmp_path / "gt.txt")]) == 2
    assert "nope.txt" in capsys.readouterr().err
