"""DSI .npy files in the MC-EMVS / DERD-Net layout."""

import numpy as np
import pytest

from core.errors import InputError
from geometry.camera import PinholeCamera
from mapping import DepthPlanes, Dsi, DsiGrid
from mapping.dsi_files import read_dsi_npy, write_dsi_npy


def _dsi(spacing="inverse"):
    grid = DsiGrid(
        PinholeCamera(50.0, 50.0, 9.5, 7.0, (20, 15)), DepthPlanes(1.0, 6.5, 6, spacing), np.eye(4)
    )
    votes = np.random.default_rng(0).random(grid.shape, dtype=np.float32)
    return Dsi(votes, grid)


def test_inverse_depth_file_is_far_first_and_round_trips(tmp_path):
    dsi = _dsi()
    path = write_dsi_npy(tmp_path / "t0dsi_fused.npy", dsi)
    raw = np.load(path)
    assert raw.dtype == np.float32 and raw.flags.c_contiguous
    np.testing.assert_array_equal(raw, dsi.votes)  # plane 0 = zmax in both layouts
    back = read_dsi_npy(path)
    np.testing.assert_array_equal(back.votes, dsi.votes)
    np.testing.assert_allclose(back.grid.planes.depths_m, dsi.grid.planes.depths_m)
    assert back.grid.planes.depths_m[0] == 6.5


def test_linear_file_is_near_first_like_mcemvs_linear_build(tmp_path):
    dsi = _dsi("linear")
    path = write_dsi_npy(tmp_path / "d.npy", dsi)
    raw = np.load(path)
    # MC-EMVS linear build: file plane j has depth zmin + j (zmax - zmin) / D, so j = 0 is zmin.
    np.testing.assert_array_equal(raw[0], dsi.votes[-1])
    assert dsi.grid.planes.depths_m[-1] == 1.0
    np.testing.assert_array_equal(read_dsi_npy(path).votes, dsi.votes)


def test_reference_file_without_sidecar_needs_the_grid(tmp_path):
    dsi = _dsi()
    path = write_dsi_npy(tmp_path / "ref.npy", dsi, sidecar=False)
    with pytest.raises(InputError, match="no sidecar"):
        read_dsi_npy(path)
    np.testing.assert_array_equal(read_dsi_npy(path, dsi.grid).votes, dsi.votes)


def test_mismatched_shape_names_file_and_expected_shape(tmp_path):
    path = tmp_path / "bad.npy"
    np.save(path, np.zeros((5, 15, 20), np.float32))
    with pytest.raises(InputError, match=r"bad\.npy.*\(6, 15, 20\)"):
        read_dsi_npy(path, _dsi().grid)
    with pytest.raises(InputError, match="does not exist"):
        read_dsi_npy(tmp_path / "missing.npy", _dsi().grid)
