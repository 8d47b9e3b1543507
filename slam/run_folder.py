"""The life of a ``slam-run`` folder: created new, marked ``INCOMPLETE`` until the run has finished.

A run writes its per-keyframe files and its recording while it runs, so an interrupted or failed run
keeps what it made for inspection; the ``INCOMPLETE`` marker (with the reason) says that the folder
is not a finished run. The marker is removed last, after every report file is written, so a folder
without it is complete. ``slam-eval run`` refuses folders that still carry it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

from core.errors import InputError

INCOMPLETE = "INCOMPLETE"


@contextmanager
def run_folder(path: Path) -> Iterator[Path]:
    """Create ``path`` (new or an empty folder) marked incomplete; unmark it when the block succeeds.

    On an exception (Ctrl-C included) the marker stays and records what stopped the run.
    """
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise InputError(f"output folder {path} already exists and is not empty; choose another --out")
    path.mkdir(parents=True, exist_ok=True)
    marker = path / INCOMPLETE
    started = datetime.now().isoformat(timespec="seconds")
    marker.write_text(f"started {started}; still running or stopped before its reports were written\n")
    try:
        yield path
    except KeyboardInterrupt:
        marker.write_text(f"started {started}; interrupted (Ctrl-C) at {_now()}\n")
        raise
    except BaseException as exc:
        marker.write_text(f"started {started}; failed at {_now()}: {type(exc).__name__}: {exc}\n")
        raise
    marker.unlink()


def _now() -> str:
    return datetime.now().isoformat(timespec="seconds")


def require_complete_run(path: Path) -> Path:
    """``path`` as a finished run folder, or an InputError that says what is wrong with it."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"run folder {path} does not exist (slam-run writes one per run, see --out)")
    if (path / INCOMPLETE).exists():
        reason = (path / INCOMPLETE).read_text().strip()
        raise InputError(f"{path} is an incomplete run ({reason}); run slam-run again")
    if not (path / "report.json").is_file():
        raise InputError(f"{path} has no report.json; it is not a slam-run folder")
    return path
