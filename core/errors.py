"""One exception base for the toolkit.

Every error that a user can cause (bad files, bad parameters, inconsistent inputs) is raised as a
subclass of :class:`SlamError`. The command-line entry points catch it, print its message and exit
with its ``exit_code``; anything else is a bug and keeps its traceback.
"""


class SlamError(Exception):
    """Base class of all errors the toolkit raises on purpose."""

    exit_code = 1


class InputError(SlamError, ValueError):
    """Input data (events, poses, arrays, files) violates a documented contract."""

    exit_code = 2


class ConfigError(SlamError, ValueError):
    """A parameter or configuration value is out of range or inconsistent."""

    exit_code = 2
