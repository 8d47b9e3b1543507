"""Fixtures of the tracking tests (helpers in tracking_testlib.py)."""

import numpy as np
import pytest
from tracking_testlib import segment_points


@pytest.fixture(scope="session")
def scene():
    rng = np.random.default_rng(3)
    return segment_points(rng)
