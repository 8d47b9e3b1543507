"""Depth planes of a DSI: EMVS / MC-EMVS inverse and linear spacing, far plane first."""

import numpy as np
import pytest

from core.errors import ConfigError
from mapping.depth_planes import DepthPlanes


@pytest.mark.parametrize(
    ("zmin", "zmax", "z0", "z1", "z99", "atol1", "atol99"),
    [
        # Values of MC-EMVS' depth planes for the MVSEC and DSEC ranges, to the
        # precision they are quoted with (half a unit of their last digit).
        (1.0, 6.5, 6.5, 6.161, 1.0085, 5e-4, 5e-5),
        (4.0, 200.0, 200.0, 134.2, 4.040, 5e-2, 5e-4),
    ],
)
def test_inverse_planes_match_the_documented_values(zmin, zmax, z0, z1, z99, atol1, atol99):
    z = DepthPlanes(zmin, zmax, 100).depths_m
    assert z.shape == (100,)
    assert z[0] == z0
    np.testing.assert_allclose(z[1], z1, rtol=0, atol=atol1)
    np.testing.assert_allclose(z[99], z99, rtol=0, atol=atol99)


def test_inverse_planes_by_hand():
    # zmin 1, zmax 6.5, D 100: step = (1 - 1/6.5) / 100 = 0.0084615...
    step = (1.0 - 1.0 / 6.5) / 100.0
    z = DepthPlanes(1.0, 6.5, 100).depths_m
    np.testing.assert_allclose(z[1], 1.0 / (1.0 / 6.5 + step), rtol=1e-14)
    np.testing.assert_allclose(z[1], 6.161137440758294, rtol=1e-12)
    np.testing.assert_allclose(z[99], 1.0 / (1.0 - step), rtol=1e-14)
    # The nearest plane stops one step short of zmin.
    assert z[-1] > 1.0


@pytest.mark.parametrize(("zmin", "zmax", "d"), [(1.0, 6.5, 100), (4.0, 200.0, 100), (0.5, 3.0, 7)])
def test_inverse_depth_grows_with_index_in_uniform_steps(zmin, zmax, d):
    z = DepthPlanes(zmin, zmax, d).depths_m
    rho = 1.0 / z
    assert np.all(np.diff(rho) > 0)
    np.testing.assert_allclose(np.diff(rho), (1.0 / zmin - 1.0 / zmax) / d, rtol=1e-9)
    np.testing.assert_allclose(rho[0], 1.0 / zmax, rtol=1e-15)


def test_linear_planes_are_mcemvs_planes_reversed():
    planes = DepthPlanes(1.0, 6.0, 10, spacing="linear")
    z = planes.depths_m
    # MC-EMVS linear: Z_j = zmin + j (zmax - zmin) / D, j = 0..D-1 -> 1.0, 1.5, ..., 5.5; stored far first.
    expected = [5.5, 5.0, 4.5, 4.0, 3.5, 3.0, 2.5, 2.0, 1.5, 1.0]
    np.testing.assert_allclose(z, expected, rtol=0, atol=1e-12)
    assert z[0] == pytest.approx(6.0 - 0.5)  # farthest plane: zmax - step
    assert z[-1] == 1.0  # nearest plane: zmin


def test_linear_planes_general_formula():
    zmin, zmax, d = 4.0, 200.0, 100
    z = DepthPlanes(zmin, zmax, d, spacing="linear").depths_m
    j = np.arange(d)
    np.testing.assert_allclose(z, (zmin + j * (zmax - zmin) / d)[::-1], rtol=1e-13)
    assert np.all(np.diff(z) < 0)


@pytest.mark.parametrize("spacing", ["inverse", "linear"])
def test_index_to_depth_at_integers_equals_depths(spacing):
    planes = DepthPlanes(0.7, 9.0, 33, spacing=spacing)
    k = np.arange(33)
    np.testing.assert_array_equal(planes.index_to_depth(k), planes.depths_m)
    assert planes.index_to_depth(np.int64(5)) == planes.depths_m[5]


def test_index_to_depth_interpolates_in_the_spacing_unit():
    inv = DepthPlanes(1.0, 6.5, 100)
    z = inv.depths_m
    # Half way between planes 3 and 4 in inverse depth.
    np.testing.assert_allclose(inv.index_to_depth(3.5), 2.0 / (1.0 / z[3] + 1.0 / z[4]), rtol=1e-13)
    lin = DepthPlanes(1.0, 6.0, 10, spacing="linear")
    np.testing.assert_allclose(lin.index_to_depth(np.array([0.5, 8.5])), [5.25, 1.25], rtol=1e-13)


def test_spacing_at_inverse_is_the_local_plane_distance():
    planes = DepthPlanes(1.0, 6.5, 100)
    step = (1.0 - 1.0 / 6.5) / 100.0
    # |dZ/drho| * drho = Z^2 * step
    np.testing.assert_allclose(planes.spacing_at(1.0), step, rtol=1e-13)
    np.testing.assert_allclose(planes.spacing_at(np.array([2.0, 6.5])), [4 * step, 42.25 * step], rtol=1e-13)
    # Against a central finite difference of the plane depths over the index.
    k, h = 40.0, 1e-4
    finite_difference = (planes.index_to_depth(k - h) - planes.index_to_depth(k + h)) / (2 * h)
    np.testing.assert_allclose(planes.spacing_at(planes.index_to_depth(k)), finite_difference, rtol=1e-6)


def test_spacing_at_linear_is_constant():
    planes = DepthPlanes(1.0, 6.0, 10, spacing="linear")
    np.testing.assert_allclose(planes.spacing_at(np.array([1, 3, 5])), [0.5, 0.5, 0.5], rtol=1e-15)
    np.testing.assert_allclose(np.diff(planes.depths_m), -0.5, rtol=1e-12)


def test_planes_accepts_numpy_integer_and_normalises_types():
    planes = DepthPlanes(1, 5, np.int64(4))
    assert type(planes.num_planes) is int and planes.num_planes == 4
    assert type(planes.zmin_m) is float and planes.zmax_m == 5.0


@pytest.mark.parametrize(
    ("kwargs", "names"),
    [
        ({"zmin_m": 2.0, "zmax_m": 2.0, "num_planes": 10}, ["zmin_m", "zmax_m"]),
        ({"zmin_m": 3.0, "zmax_m": 2.0, "num_planes": 10}, ["zmin_m", "zmax_m"]),
        ({"zmin_m": 0.0, "zmax_m": 2.0, "num_planes": 10}, ["zmin_m"]),
        ({"zmin_m": -1.0, "zmax_m": 2.0, "num_planes": 10}, ["zmin_m"]),
        ({"zmin_m": float("nan"), "zmax_m": 2.0, "num_planes": 10}, ["zmin_m"]),
        ({"zmin_m": 1.0, "zmax_m": 2.0, "num_planes": 1}, ["num_planes"]),
        ({"zmin_m": 1.0, "zmax_m": 2.0, "num_planes": 513}, ["num_planes"]),
        ({"zmin_m": 1.0, "zmax_m": 2.0, "num_planes": 100.0}, ["num_planes"]),
        ({"zmin_m": 1.0, "zmax_m": 2.0, "num_planes": "100"}, ["num_planes"]),
        ({"zmin_m": 1.0, "zmax_m": 2.0, "num_planes": 10, "spacing": "log"}, ["spacing"]),
        ({"zmin_m": 1.0, "zmax_m": 2.0, "num_planes": 10, "spacing": "Inverse"}, ["spacing"]),
    ],
)
def test_bad_parameters_raise_config_error_naming_the_parameter(kwargs, names):
    with pytest.raises(ConfigError) as info:
        DepthPlanes(**kwargs)
    for name in names:
        assert name in str(info.value)


@pytest.mark.parametrize("d", [2, 512])
def test_plane_count_limits_are_inclusive(d):
    assert DepthPlanes(1.0, 2.0, d).depths_m.shape == (d,)
    assert DepthPlanes(1.0, 2.0, d).depths_m[0] == 2.0


def test_infinite_zmax_is_reported_as_zmax():
    with pytest.raises(ConfigError, match="zmax_m"):
        DepthPlanes(1.0, float("inf"), 10)
