"""The one event container and pure operations on events."""

from events.event_array import EventArray
from events.images import event_count_image

__all__ = ["EventArray", "event_count_image"]
