"""Shared plumbing of the command-line tools: error reporting, exit codes and output folders."""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

from core.errors import InputError, SlamError

log = logging.getLogger(__name__)


def run_cli(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """Run ``main`` and turn toolkit errors into a one-line message and their exit code."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        return main(argv)
    except SlamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def default_run_dir(root: Path, name: str) -> Path:
    """``root/name/<YYYYmmdd-HHMMSS>``, with a numeric suffix if that folder already exists."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate = root / name / stamp
    n = 1
    while candidate.exists():
        candidate = root / name / f"{stamp}-{n}"
        n += 1
    return candidate


def require_new_output_dir(path: Path) -> None:
    """Fail early (before any work) when ``path`` exists and is not an empty folder."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise InputError(f"output folder {path} already exists and is not empty; choose another --out")


@contextmanager
def fresh_output_dir(path: Path) -> Iterator[Path]:
    """Yield a staging folder that becomes ``path`` only when the block finishes without error.

    ``path`` must not exist or be an empty folder: a run never overwrites another one, and a failed
    run leaves nothing that looks complete.
    """
    path = Path(path)
    require_new_output_dir(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.partial-"))
    try:
        yield staging
        if path.exists():
            path.rmdir()
        staging.rename(path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
