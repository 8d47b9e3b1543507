"""Synthetic sequences shared by the test folders under tests/ (generated once per session)."""

import pytest

from sequences.synthetic.generate import SyntheticSequenceSpec, generate_synthetic_sequence

# A small DSEC-like stereo street: 192x144 (0.3 x the zurich_city_04 sensors), 0.45 s.
SMALL_STREET = SyntheticSequenceSpec(
    "street", "dsec_zurich_city_04", "dsec", 0.45, seed=1, resolution_scale=0.3, gt_max_depth_m=100.0
)


@pytest.fixture(scope="session")
def small_street_root(tmp_path_factory):
    return generate_synthetic_sequence(
        SMALL_STREET, tmp_path_factory.mktemp("sequences") / "small_street", progress=False
    )


# Long enough (1 s) for DSI windows after the tracker's first keyframe.
SMALL_STREET_LONG = SyntheticSequenceSpec(
    "street", "dsec_zurich_city_04", "dsec", 1.0, seed=1, resolution_scale=0.3, gt_max_depth_m=100.0
)


@pytest.fixture(scope="session")
def small_street_long_spec():
    return SMALL_STREET_LONG


@pytest.fixture(scope="session")
def small_street_long_root(tmp_path_factory):
    return generate_synthetic_sequence(
        SMALL_STREET_LONG, tmp_path_factory.mktemp("sequences") / "small_street_long", progress=False
    )
