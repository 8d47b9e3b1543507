"""Event images (pure functions of an EventArray)."""

from __future__ import annotations

import numpy as np

from events.event_array import EventArray


def event_count_image(events: EventArray, polarity: int | None = None) -> np.ndarray:
    """Number of events per pixel, (H, W) int32.

    Args:
        events: the events, counted at their raw pixel.
        polarity: +1 or -1 to count only events of that polarity; None counts all.
    """
    w, h = events.sensor_wh
    keep = slice(None) if polarity is None else events.p == polarity
    flat = events.y[keep].astype(np.int64) * w + events.x[keep]
    return np.bincount(flat, minlength=w * h).astype(np.int32).reshape(h, w)
