"""slam-data generate --trajectory: the options reach the spec; misuse is refused with a message."""

import numpy as np
import pytest

from geometry.trajectory import Trajectory
from sequences.synthetic.scene import camera_pose_looking
from sequences.tum import write_tum
from slam.cli import data as data_cli


@pytest.fixture
def tum(tmp_path):
    t_us = np.arange(0, 3_000_001, 100_000, dtype=np.int64)
    poses = np.array([camera_pose_looking((t / 1e5, 0.0, 1.4), (1.0, 0.0, 0.0)) for t in t_us])
    path = tmp_path / "drive.tum"
    write_tum(path, Trajectory(t_us, poses))
    return path


def test_trajectory_options_reach_the_spec(tum, tmp_path, monkeypatch):
    seen = {}

    def fake_generate(spec, root, name=None, progress=True):
        seen.update(spec=spec, root=root, name=name)
        return root

    monkeypatch.setattr(data_cli, "generate_synthetic_sequence", fake_generate)
    argv = ["generate", "synthetic_street", "--trajectory", str(tum), "--trajectory-start", "0.5"]
    argv += ["--duration", "1.5", "--resolution-scale", "0.25", "--out", str(tmp_path / "out")]
    assert data_cli.main(argv) == 0
    spec = seen["spec"]
    assert spec.trajectory_file == str(tum) and spec.calibration_dir is None
    assert (spec.trajectory_start_s, spec.duration_s, spec.resolution_scale) == (0.5, 1.5, 0.25)
    assert spec.scene == "street" and spec.seed == 0 and seen["name"] == "synthetic_street"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["synthetic_room", "--trajectory", "{tum}"], "street"),
        (["synthetic_street", "synthetic_street_tiny", "--trajectory", "{tum}"], "exactly one"),
        (["synthetic_street", "--trajectory-start", "3"], "need --trajectory"),
        (["synthetic_street", "--trajectory", "{tum}", "--calibration-dir", "{dir}"], "calibration_dir"),
        (["synthetic_street", "--trajectory", "{dir}/none.bag"], "none.bag"),
    ],
)
def test_misuse_is_refused(tum, tmp_path, capsys, argv, message):
    argv = [a.format(tum=tum, dir=tmp_path) for a in argv]
    assert data_cli.main(["generate", *argv, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
