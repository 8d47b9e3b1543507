"""Lowest layer: the exception hierarchy and small utilities every other package may use."""

from core.errors import ConfigError, InputError, SlamError

__all__ = ["ConfigError", "InputError", "SlamError"]
