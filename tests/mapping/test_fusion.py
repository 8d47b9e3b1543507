"""Voxel-wise DSI fusion (MC-EMVS stereo_fusion 1-6, three-camera harmonic mean)."""

import numpy as np
import pytest

from core.errors import InputError
from mapping.fusion import fuse, fuse_two

# Two small (D, H, W) = (2, 2, 3) volumes with zeros and positive values.
U = np.array([[[0, 1, 2], [4, 0, 9]], [[1, 3, 0], [16, 0.5, 2]]], np.float32)
V = np.array([[[0, 3, 2], [1, 5, 4]], [[1, 1, 0], [9, 2, 8]]], np.float32)

# Hand-computed, voxel by voxel in the same order as U and V.
EXPECTED = {
    "min": [[[0, 1, 2], [1, 0, 4]], [[1, 1, 0], [9, 0.5, 2]]],
    "max": [[[0, 3, 2], [4, 5, 9]], [[1, 3, 0], [16, 2, 8]]],
    # 2uv / (u + v + 0.1)
    "harmonic": [
        [[0, 6 / 4.1, 8 / 4.1], [8 / 5.1, 0, 72 / 13.1]],
        [[2 / 2.1, 6 / 4.1, 0], [288 / 25.1, 2 / 2.6, 32 / 10.1]],
    ],
    # sqrt(uv)
    "geometric": [[[0, np.sqrt(3), 2], [2, 0, 6]], [[1, np.sqrt(3), 0], [12, 1, 4]]],
    # (u + v) / 2
    "arithmetic": [[[0, 2, 2], [2.5, 2.5, 6.5]], [[1, 2, 0], [12.5, 1.25, 5]]],
    # sqrt((u² + v²) / 2)
    "rms": [
        [[0, np.sqrt(5), 2], [np.sqrt(8.5), np.sqrt(12.5), np.sqrt(48.5)]],
        [[1, np.sqrt(5), 0], [np.sqrt(168.5), np.sqrt(2.125), np.sqrt(34)]],
    ],
}


@pytest.mark.parametrize("method", sorted(EXPECTED))
def test_fuse_two_hand_values(method):
    out = fuse_two(U, V, method)
    assert out.dtype == np.float32 and out.shape == U.shape
    np.testing.assert_allclose(out, np.array(EXPECTED[method]), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("method", sorted(EXPECTED))
def test_fuse_of_two_is_fuse_two(method):
    np.testing.assert_array_equal(fuse([U, V], method), fuse_two(U, V, method))


def test_harmonic_is_the_default_and_its_example_value():
    out = fuse_two(np.float32([[[1.0]]]), np.float32([[[3.0]]]))
    assert out[0, 0, 0] == pytest.approx(6 / 4.1, rel=1e-6)
    np.testing.assert_array_equal(fuse([U, V]), fuse_two(U, V, "harmonic"))


@pytest.mark.parametrize("method", ["min", "harmonic", "geometric", "arithmetic", "rms", "max"])
def test_symmetric_methods(method):
    np.testing.assert_allclose(fuse_two(U, V, method), fuse_two(V, U, method), rtol=1e-7)


def test_fuse_two_on_non_contiguous_inputs():
    u = np.ascontiguousarray(np.swapaxes(U, 1, 2))
    v = np.swapaxes(np.ascontiguousarray(np.swapaxes(V, 1, 2)), 1, 2)  # a non-contiguous view of V
    assert not v.flags.c_contiguous
    np.testing.assert_allclose(
        fuse_two(np.swapaxes(u, 1, 2), v, "arithmetic"), np.array(EXPECTED["arithmetic"]), rtol=1e-7
    )


def test_three_camera_harmonic_is_the_recursive_mcemvs_form():
    rng = np.random.default_rng(4)
    u, v, w = (rng.uniform(0, 20, (3, 4, 5)).astype(np.float32) for _ in range(3))
    u[0, 0, 0] = 0.0
    w[1, 2, 3] = 0.0
    fused = fuse([u, v, w], "harmonic")
    u64, v64, w64 = (x.astype(np.float64) for x in (u, v, w))
    h = 2 * u64 * v64 / (u64 + v64 + 0.1)
    a = h / 2
    expected = 3 * a * w64 / (a + w64 + 0.1)
    np.testing.assert_allclose(fused, expected, rtol=2e-6, atol=1e-6)
    assert fused[0, 0, 0] == 0.0 and fused[1, 2, 3] == 0.0


def test_three_camera_harmonic_hand_value():
    # u = 1, v = 3: h = 6/4.1, a = 3/4.1; with w = 2: 3 a w / (a + w + 0.1) = (18/4.1) / (3/4.1 + 2.1)
    vols = [np.full((1, 1, 1), x, np.float32) for x in (1.0, 3.0, 2.0)]
    assert fuse(vols)[0, 0, 0] == pytest.approx((18 / 4.1) / (3 / 4.1 + 2.1), rel=1e-6)


def test_three_camera_harmonic_approximates_the_harmonic_mean_for_large_counts():
    rng = np.random.default_rng(5)
    u, v, w = (rng.uniform(500, 5000, (2, 3, 4)).astype(np.float32) for _ in range(3))
    fused = fuse([u, v, w], "harmonic")
    u64, v64, w64 = (x.astype(np.float64) for x in (u, v, w))
    np.testing.assert_allclose(fused, 3 / (1 / u64 + 1 / v64 + 1 / w64), rtol=1e-3)


@pytest.mark.parametrize(("method", "op"), [("min", np.minimum), ("max", np.maximum)])
def test_three_camera_min_and_max_are_pairwise(method, op):
    w = np.array([[[5, 0, 1], [2, 7, 3]], [[0, 2, 4], [10, 1, 1]]], np.float32)
    np.testing.assert_array_equal(fuse([U, V, w], method), op(op(U, V), w))


def test_fuse_of_one_volume_is_a_copy():
    out = fuse([U])
    np.testing.assert_array_equal(out, U)
    assert out.dtype == np.float32
    assert not np.shares_memory(out, U)
    out[0, 0, 0] = 99.0
    assert U[0, 0, 0] == 0.0


@pytest.mark.parametrize("method", ["geometric", "arithmetic", "rms"])
def test_three_cameras_with_other_means_raise(method):
    with pytest.raises(
        InputError, match=rf"three-camera fusion supports min, max and harmonic, not '{method}'"
    ):
        fuse([U, V, U], method)


@pytest.mark.parametrize("count", [0, 4])
def test_fuse_needs_one_to_three_volumes(count):
    with pytest.raises(InputError, match=f"got {count}"):
        fuse([U] * count)


@pytest.mark.parametrize("method", ["mean", "Harmonic", "sum"])
def test_unknown_method_raises(method):
    with pytest.raises(InputError, match="fusion method must be one of"):
        fuse_two(U, V, method)
    with pytest.raises(InputError, match="fusion method"):
        fuse([U, V], method)


@pytest.mark.parametrize(
    ("u", "v", "name"),
    [
        (U, V[:, :, :2].copy(), "v"),
        (U, V.astype(np.float64), "v"),
        (U.astype(np.float64), V, "u"),
        (U, V.reshape(2, 3, 2), "v"),
    ],
)
def test_shape_or_dtype_mismatch_raises(u, v, name):
    with pytest.raises(InputError, match=f"DSI {name} must be float32 of shape"):
        fuse_two(u, v)


def test_third_volume_mismatch_raises():
    with pytest.raises(InputError, match="DSI w must be float32"):
        fuse([U, V, V[:1].copy()])
    with pytest.raises(InputError, match="DSI w must be float32"):
        fuse([U, V, V.astype(np.float64)])


@pytest.mark.parametrize("method", sorted(EXPECTED))
def test_fusion_written_over_an_input_equals_a_fresh_result(method):
    fresh = fuse_two(U, V, method)
    u, v = U.copy(), V.copy()
    out = fuse_two(u, v, method, out=u)
    assert out is u
    np.testing.assert_array_equal(out, fresh)
    np.testing.assert_array_equal(v, V)  # the other input is untouched
    w = V.copy()
    assert fuse([U, w], method, out=w) is w
    np.testing.assert_array_equal(w, fresh)


def test_three_camera_fusion_over_the_first_volume_equals_a_fresh_result():
    W = np.abs(U - V) + 0.5
    for method in ("harmonic", "min", "max"):
        fresh = fuse([U, V, W], method)
        u = U.copy()
        np.testing.assert_array_equal(fuse([u, V, W], method, out=u), fresh)
    with pytest.raises(InputError, match="not the third"):
        fuse([U, V, W], out=W)


def test_fusion_output_must_fit():
    with pytest.raises(InputError, match="out= must be C-contiguous float32 of shape"):
        fuse_two(U, V, out=np.empty((2, 2, 4), np.float32))
    with pytest.raises(InputError, match="float32"):
        fuse_two(U, V, out=np.empty(U.shape, np.float64))
    single = np.empty_like(U)
    assert fuse([U], out=single) is single
    np.testing.assert_array_equal(single, U)
