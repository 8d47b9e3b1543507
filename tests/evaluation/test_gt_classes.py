"""GT pixel classes (smooth / depth edge / beside an occluder / beyond the DSI range) and the error
split over them."""

import numpy as np
import pytest

from core.errors import ConfigError, InputError
from evaluation.gt_classes import (
    BESIDE_OCCLUDER,
    BEYOND_RANGE,
    DISCONTINUITY,
    GT_CLASSES,
    NO_GT,
    SMOOTH,
    class_cells,
    class_errors,
    gt_pixel_classes,
)


def _step_scene() -> np.ndarray:
    """20x30 GT: 10 m left of column 15, 30 m from it on; one 80 m pixel; a NaN block; one 0."""
    gt = np.full((20, 30), 10.0)
    gt[:, 15:] = 30.0
    gt[2, 2] = 80.0
    gt[12:20, 0:6] = np.nan
    gt[19, 29] = 0.0
    return gt


def test_classes_follow_the_depth_edges_within_the_window():
    classes = gt_pixel_classes(_step_scene(), (4.0, 50.0), window_px=7, jump_ratio=1.5)
    # the 10/30 m edge: columns within 3 px of it on either side see both depths; the first 30 m
    # column, beside the nearer surface, is its own class (the only one: it is the far side)
    assert np.all(classes[8, 12:15] == DISCONTINUITY) and np.all(classes[8, 16:18] == DISCONTINUITY)
    assert np.all(classes[:, 15] == BESIDE_OCCLUDER)
    assert classes[8, 11] == SMOOTH and classes[8, 18] == SMOOTH
    # GT beyond the far plane is its own class; its 7x7 neighbourhood sees an edge 80 / 10 >= 1.5
    assert classes[2, 2] == BEYOND_RANGE
    assert classes[5, 5] == DISCONTINUITY and classes[6, 6] == SMOOTH
    # pixels without GT (NaN, 0) are NO_GT and do not make their neighbours edges
    assert np.all(classes[12:20, 0:6] == NO_GT) and classes[19, 29] == NO_GT
    assert classes[15, 7] == SMOOTH and classes[18, 27] == SMOOTH
    # a stricter ratio than the step (3x) leaves the step smooth
    strict = gt_pixel_classes(_step_scene(), (4.0, 50.0), jump_ratio=3.5)
    assert strict[8, 14] == SMOOTH and strict[8, 15] == SMOOTH
    assert strict[2, 2] == BEYOND_RANGE and strict[3, 3] == DISCONTINUITY


def test_beside_occluder_takes_the_8_neighbourhood_and_the_range_first():
    gt = np.full((9, 9), 30.0)
    gt[4, 4] = 10.0  # a near post: its 8 neighbours see it as the occluder
    classes = gt_pixel_classes(gt, (4.0, 50.0))
    ring = np.zeros((9, 9), bool)
    ring[3:6, 3:6] = True
    ring[4, 4] = False
    assert np.all(classes[ring] == BESIDE_OCCLUDER)
    assert classes[4, 4] == DISCONTINUITY and classes[2, 2] == DISCONTINUITY
    # a neighbour of the post beyond the far plane stays beyond (its floor binds every method)
    gt[3, 3] = 80.0
    assert gt_pixel_classes(gt, (4.0, 50.0))[3, 3] == BEYOND_RANGE


def test_near_side_of_the_range_is_beyond_too():
    gt = np.full((9, 9), 3.0)  # closer than zmin everywhere: no edge, all beyond
    assert np.all(gt_pixel_classes(gt, (4.0, 50.0)) == BEYOND_RANGE)


def test_class_errors_split_the_mean_error_with_floors():
    est = np.array([10.0, 12.0, 20.0, 50.0, 45.0, 10.0])
    gt = np.array([10.5, 11.0, 30.0, 70.0, 60.0, 30.0])
    classes = np.array([SMOOTH, SMOOTH, DISCONTINUITY, BEYOND_RANGE, BEYOND_RANGE, BESIDE_OCCLUDER])
    split = class_errors(est, gt, classes, (4.0, 50.0))
    assert list(split) == list(GT_CLASSES)
    assert split["smooth"] == {"n_points": 2, "mae_m": 0.75, "contribution_m": 0.25, "floor_m": 0.0}
    assert split["discontinuity"]["mae_m"] == 10.0
    assert split["discontinuity"]["contribution_m"] == pytest.approx(10 / 6)
    assert split["beside_occluder"]["mae_m"] == 20.0 and split["beside_occluder"]["floor_m"] == 0.0
    beyond = split["beyond_range"]
    assert beyond["n_points"] == 2 and beyond["mae_m"] == 17.5
    assert beyond["contribution_m"] == pytest.approx(35 / 6) and beyond["floor_m"] == pytest.approx(5.0)
    assert sum(c["contribution_m"] for c in split.values()) == pytest.approx(np.abs(est - gt).mean())
    # table cells in report order (smooth, edge, beside occluder, beyond): shares of the points,
    # class means, the beyond class's mean floor ((20 + 10) / 2 m), then the mean error of smooth and
    # edge together ((0.5 + 1 + 10) / 3 m)
    assert class_cells(split) == [
        "33.3", "0.750", "16.7", "10.000", "16.7", "20.000", "33.3", "17.500", "15.000", "3.833"
    ]  # fmt: skip
    empty = class_errors(est[:2], gt[:2], classes[:2], (4.0, 50.0))
    assert np.isnan(empty["beyond_range"]["mae_m"])
    assert class_cells(empty)[-4:] == ["0.0", "–", "–", "0.750"]
    # a split from a report written before the beside-occluder class: its cells are blank, and so is
    # the observable error, since its edge pixels still hold those beside an occluder
    old = {name: fields for name, fields in split.items() if name != "beside_occluder"}
    assert class_cells(old)[4:6] == ["–", "–"] and class_cells(old)[:2] == ["40.0", "0.750"]
    assert class_cells(old)[-1] == "–"


def test_bad_inputs_are_refused():
    with pytest.raises(ConfigError, match="zmin < zmax"):
        gt_pixel_classes(np.ones((5, 5)), (50.0, 4.0))
    with pytest.raises(ConfigError, match="odd"):
        gt_pixel_classes(np.ones((5, 5)), (4.0, 50.0), window_px=6)
    with pytest.raises(InputError, match=r"\(H, W\)"):
        gt_pixel_classes(np.ones(5), (4.0, 50.0))
    with pytest.raises(InputError, match="differ in length"):
        class_errors(np.ones(3), np.ones(2), np.zeros(3, np.int8), (4.0, 50.0))
    with pytest.raises(InputError, match="finite estimate and GT"):
        class_errors(np.ones(2), np.ones(2), np.array([SMOOTH, NO_GT]), (4.0, 50.0))
