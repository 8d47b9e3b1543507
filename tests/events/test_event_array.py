"""The event container: validation, slicing and count images."""

import numpy as np
import pytest

from core.errors import InputError
from events import EventArray, event_count_image


def _events():
    t = np.array([0, 10, 10, 25, 40, 55], np.int64)
    x = np.array([0, 1, 1, 3, 2, 0])
    y = np.array([0, 0, 0, 1, 2, 2])
    p = np.array([1, -1, 1, 1, -1, -1])
    return EventArray(t, x, y, p, (4, 3))


def test_time_slices_are_half_open_views():
    ev = _events()
    s = ev.slice_time(10, 40)
    np.testing.assert_array_equal(s.t_us, [10, 10, 25])
    assert np.shares_memory(s.t_us, ev.t_us)
    assert len(ev.slice_time(41, 55)) == 0
    np.testing.assert_array_equal(ev.last_n(2, end_us=40).t_us, [10, 25])
    np.testing.assert_array_equal(ev.slice_count(4, 10).x, [2, 0])


def test_count_images_by_polarity():
    ev = _events()
    img = event_count_image(ev)
    assert img.shape == (3, 4)
    assert img[0, 1] == 2 and img[2, 0] == 1 and img.sum() == 6
    assert event_count_image(ev, polarity=1)[0, 1] == 1
    assert event_count_image(ev, polarity=-1).sum() == 3


def test_raw_polarity_and_dtypes():
    ev = EventArray.from_raw([0, 1], [0, 1], [0, 1], [0, 1], (2, 2))
    np.testing.assert_array_equal(ev.p, [-1, 1])
    assert ev.t_us.dtype == np.int64 and ev.x.dtype == np.uint16 and ev.p.dtype == np.int8
    assert not ev.x.flags.writeable


def test_invalid_events_are_rejected_clearly():
    with pytest.raises(InputError, match=r"event 1 at \(x=4, y=0\) lies outside the 4x3 sensor"):
        EventArray([0, 1], [0, 4], [0, 0], [1, 1], (4, 3))
    with pytest.raises(InputError, match=r"t_us\[2\] = 3 < t_us\[1\] = 5"):
        EventArray([0, 5, 3], [0, 0, 0], [0, 0, 0], [1, 1, 1], (4, 3))
    with pytest.raises(InputError, match="polarity"):
        EventArray([0], [0], [0], [0], (4, 3))
    with pytest.raises(InputError, match="differ in length"):
        EventArray([0, 1], [0], [0], [1], (4, 3))
    with pytest.raises(InputError, match="empty event array"):
        _ = EventArray.empty((4, 3)).start_us


def test_concatenate_joins_in_time_order_and_refuses_overlaps():
    ev = _events()
    joined = EventArray.concatenate([ev.slice_count(0, 2), EventArray.empty((4, 3)), ev.slice_count(2, 6)])
    for name in ("t_us", "x", "y", "p"):
        np.testing.assert_array_equal(getattr(joined, name), getattr(ev, name))
    assert not joined.t_us.flags.writeable and joined.sensor_wh == (4, 3)
    assert EventArray.concatenate([ev]) is ev
    # equal times at a join are sorted; a later chunk starting earlier is not
    assert len(EventArray.concatenate([ev.slice_count(0, 2), ev.slice_count(1, 3)])) == 4
    with pytest.raises(InputError, match="overlap in time: one ends at 25 µs, the next starts at 10 µs"):
        EventArray.concatenate([ev.slice_count(0, 4), ev.slice_count(1, 3)])
    with pytest.raises(InputError, match="different sensors"):
        EventArray.concatenate([ev, EventArray([0], [0], [0], [1], (5, 3))])
    with pytest.raises(InputError, match="at least one"):
        EventArray.concatenate([])


def test_validation_finds_the_first_bad_event_of_a_long_array():
    n = 100_000
    t, x, y, p = np.arange(n), np.zeros(n), np.zeros(n), np.ones(n)
    EventArray(t, x, y, p, (4, 3))
    t_bad = t.copy()
    t_bad[70_000] = 5
    with pytest.raises(InputError, match=r"t_us\[70000\] = 5 < t_us\[69999\] = 69999"):
        EventArray(t_bad, x, y, p, (4, 3))
    y_bad = y.copy()
    y_bad[123] = 3
    with pytest.raises(InputError, match=r"event 123 at \(x=0, y=3\)"):
        EventArray(t, x, y_bad, p, (4, 3))
