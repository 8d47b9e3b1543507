"""Binary PLY point clouds: exact header, round trip, clear errors."""

import numpy as np
import pytest

from core.errors import InputError
from mapping.ply import read_ply, write_ply


def test_round_trip_and_header(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 3)) * 10
    depth = rng.uniform(4, 50, 50)
    path = tmp_path / "cloud.ply"
    write_ply(path, points, {"depth": depth})
    data = path.read_bytes()
    header = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 50\n"
        b"property float x\nproperty float y\nproperty float z\nproperty float depth\nend_header\n"
    )
    assert data.startswith(header)
    assert len(data) == len(header) + 50 * 4 * 4  # four little-endian float32 per vertex
    np.testing.assert_array_equal(
        np.frombuffer(data[len(header) :], "<f4")[:4], np.float32([*points[0], depth[0]])
    )
    back, fields = read_ply(path)
    np.testing.assert_array_equal(back, points.astype(np.float32))
    np.testing.assert_array_equal(fields["depth"], depth.astype(np.float32))


def test_empty_cloud(tmp_path):
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)))
    points, fields = read_ply(tmp_path / "empty.ply")
    assert points.shape == (0, 3) and fields == {}


@pytest.mark.parametrize(
    ("points", "fields", "message"),
    [
        (np.zeros((4, 2)), None, "must be (N, 3)"),
        (np.zeros((4, 3)), {"x": np.zeros(4)}, "other than x, y, z"),
        (np.zeros((4, 3)), {"bad name": np.zeros(4)}, "identifier"),
        (np.zeros((4, 3)), {"depth": np.zeros(3)}, "expected (4,)"),
    ],
)
def test_bad_input(tmp_path, points, fields, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        write_ply(tmp_path / "bad.ply", points, fields)
    assert not (tmp_path / "bad.ply").exists()
