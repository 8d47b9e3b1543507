from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InputError
from geometry import Trajectory, make_pose
from sequences.tum import parse_seconds_to_us, read_tum, write_tum

STAMPS_US = [36472345988, 36472445988, 1504645177500001, 1504645177500002]


def make_trajectory(t_us):
    rng = np.random.default_rng(5)
    n = len(t_us)
    T = make_pose(Rotation.random(n, random_state=rng).as_matrix(), rng.normal(size=(n, 3)) * 100)
    return Trajectory(np.array(t_us, dtype=np.int64), T)


@pytest.mark.parametrize(
    ("text", "us"),
    [
        ("36472.345988", 36472345988),
        ("1504645177.500001", 1504645177500001),
        ("1504645177.5", 1504645177500000),
        ("12", 12000000),
        ("36339.715178999", 36339715179),  # nanosecond text is rounded, not truncated
        ("0.0000005", 1),
        ("-0.25", -250000),
        ("1.504645177500001e+09", 1504645177500001),
    ],
)
def test_seconds_parse_exactly_to_microseconds(text, us):
    assert parse_seconds_to_us(text) == us


@pytest.mark.parametrize("text", ["nan", "inf", "1_000", "1.2.3", "", "0x10", "1e20", "-9300000000000"])
def test_non_decimal_seconds_are_rejected(text):
    with pytest.raises(ValueError):
        parse_seconds_to_us(text)


def test_round_trip_is_lossless_in_microseconds(tmp_path):
    traj = make_trajectory(STAMPS_US)
    path = tmp_path / "traj.txt"
    write_tum(path, traj, header="timestamp tx ty tz qx qy qz qw\nsecond line")
    back = read_tum(path)
    np.testing.assert_array_equal(back.t_us, STAMPS_US)
    np.testing.assert_allclose(back.T_world_body, traj.T_world_body, atol=2e-9)
    lines = path.read_text().splitlines()
    assert lines[:2] == ["# timestamp tx ty tz qx qy qz qw", "# second line"]
    assert lines[2].split()[0] == "36472.345988"
    assert lines[4].split()[0] == "1504645177.500001"


def test_comments_blank_lines_and_unnormalised_quaternions(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text(
        "# t tx ty tz qx qy qz qw\n\n"
        "1.5 1 2 3 0 0 0 2\n"
        "   # indented comment\n"
        "2.000001\t4 5 6 0 0 0.7071067811865476 0.7071067811865476\n\n"
    )
    traj = read_tum(path)
    np.testing.assert_array_equal(traj.t_us, [1_500_000, 2_000_001])
    np.testing.assert_allclose(traj.T_world_body[0], make_pose(np.eye(3), [1.0, 2.0, 3.0]))
    np.testing.assert_allclose(
        traj.T_world_body[1][:3, :3], Rotation.from_euler("z", 90, degrees=True).as_matrix(), atol=1e-15
    )


@pytest.mark.parametrize("row", ["1.0 1 2 3 0 0 0", "1.0 1 2 3 0 0 0 1 9"])
def test_wrong_column_count_names_file_and_line(tmp_path, row):
    path = tmp_path / "bad.txt"
    path.write_text(f"# header\n0.5 0 0 0 0 0 0 1\n{row}\n")
    with pytest.raises(InputError, match=r"bad\.txt, line 3: expected 8 columns"):
        read_tum(path)


@pytest.mark.parametrize(
    ("rows", "pattern"),
    [
        (
            ["2.0 0 0 0 0 0 0 1", "1.0 0 0 0 0 0 0 1"],
            r"line 2: timestamp 1\.000000 s is earlier than the one on line 1",
        ),
        (["1.0 0 0 0 0 0 0 1", "1.000000 0 0 0 0 0 0 1"], r"line 2: .* repeats"),
        (["1.0 0 0 0 0 0 0 1", "abc 0 0 0 0 0 0 1"], r"line 2: 'abc' is not a decimal"),
        (["1.0 0 0 nan 0 0 0 1"], r"line 1: NaN"),
        (["1.0 0 0 0 0 0 0 0"], r"line 1: the quaternion is zero"),
    ],
)
def test_bad_rows_name_the_line(tmp_path, rows, pattern):
    path = tmp_path / "bad.txt"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match=pattern):
        read_tum(path)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(InputError, match=r"not found: .*nope\.txt\. Expected a text file of lines 't tx ty"):
        read_tum(tmp_path / "nope.txt")
    with pytest.raises(InputError, match=r"TUM trajectory file is a folder"):
        read_tum(tmp_path)
    (tmp_path / "latin1.txt").write_bytes(b"# caf\xe9\n")
    with pytest.raises(InputError, match=r"Cannot read TUM trajectory .*latin1\.txt"):
        read_tum(tmp_path / "latin1.txt")
    (tmp_path / "empty.txt").write_text("# only a comment\n")
    with pytest.raises(InputError, match=r"empty\.txt holds no poses"):
        read_tum(tmp_path / "empty.txt")


def test_atomic_write_replaces_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "traj.txt"
    path.write_text("old content\n")
    write_tum(path, make_trajectory(STAMPS_US))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["traj.txt"]
    assert len(read_tum(path)) == len(STAMPS_US)


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "traj.txt"
    path.write_text("old content\n")

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr("sequences.tum.os.replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_tum(path, make_trajectory(STAMPS_US))
    assert path.read_text() == "old content\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["traj.txt"]


def test_write_into_missing_folder_names_it(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        write_tum(tmp_path / "no" / "t.txt", make_trajectory(STAMPS_US))


def test_real_es_ptam_groundtruth_stamps_round_trip(tmp_path):
    path = (
        Path(__file__).resolve().parents[2]
        / ".."
        / "shared"
        / "reference"
        / "dsec"
        / "es-ptam"
        / "zurich_city_04_stamped_groundtruth_left_event_camera.txt"
    )
    if not path.is_file():
        pytest.skip(f"reference file {path} is not available")
    traj = read_tum(path)
    stamps = [line.split()[0] for line in path.read_text().splitlines() if line and not line.startswith("#")]
    assert [f"{t // 1_000_000}.{t % 1_000_000:06d}" for t in traj.t_us.tolist()] == stamps
    write_tum(tmp_path / "gt.txt", traj)
    np.testing.assert_array_equal(read_tum(tmp_path / "gt.txt").t_us, traj.t_us)
