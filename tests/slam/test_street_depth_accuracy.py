"""End to end with the foundation: DSIs from simulated 640x480 street events along the GT poses give
argmax depths within 5 % (median absolute relative error) on the F_orig pixels, monocular and stereo.

Only pixels whose ground truth lies inside the DSI's depth range (4-50 m) count: a surface beyond the
far plane cannot be placed by construction (the DSI has no plane there), so it says nothing about
whether events, poses, calibration and ground truth agree.
"""

import numpy as np
import pytest

from mapping import ArgmaxDepthConfig, argmax_depth, pixel_filter
from sequences.dsec.sequence import open_dsec_sequence
from slam.window_dsi import DsiConfig, WindowDsiBuilder


@pytest.fixture(scope="module")
def street(full_street_root):
    return open_dsec_sequence(full_street_root)


@pytest.mark.parametrize("cameras", ["stereo", "left"])
def test_median_relative_error_within_five_percent(street, cameras):
    builder = WindowDsiBuilder(street, DsiConfig(num_planes=100, cameras=cameras))
    config = ArgmaxDepthConfig(pixel_filter=pixel_filter("orig", "dsec"))
    errors = []
    for t_ref in builder.reference_times()[:2]:
        depth = argmax_depth(builder.build(int(t_ref)).fused, config)
        _, gt = street.depth_gt.nearest(int(t_ref), 50_000)
        sel = depth.mask & np.isfinite(gt) & (gt >= 4.0) & (gt <= 50.0)
        assert sel.sum() > 2000
        errors.append(np.abs(depth.depth_m[sel] - gt[sel]) / gt[sel])
    median = float(np.median(np.concatenate(errors)))
    # Measured: stereo about 1.6 %, monocular about 3.4 %.
    assert median <= 0.05, f"{cameras}: median relative error {median:.3%}"
