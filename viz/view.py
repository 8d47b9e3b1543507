"""``slam-view RUN_DIR``: open a run's Rerun recording (``RUN_DIR/recording.rrd``) in the Rerun viewer.

The viewer is rerun-sdk's own (``python -m rerun FILE``); it needs a display. A path to an ``.rrd``
file is accepted too.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

from core.errors import ConfigError, InputError
from slam.cli.common import run_cli

RECORDING_NAME = "recording.rrd"


def recording_path(run: Path) -> Path:
    """The recording of a run directory (or ``run`` itself, an ``.rrd`` file); InputError if absent."""
    run = Path(run)
    path = run if run.suffix == ".rrd" else run / RECORDING_NAME
    if not path.is_file():
        if run.suffix != ".rrd" and not run.is_dir():
            raise InputError(f"run directory {run} does not exist")
        raise InputError(
            f"no Rerun recording at {path}; the run was made without one "
            "(record with slam-run --rerun-save FILE.rrd, or the default recording of the run directory)"
        )
    return path


def viewer_command(path: Path) -> list[str]:
    """The command that opens ``path`` in rerun-sdk's viewer (the one installed with this Python)."""
    return [sys.executable, "-m", "rerun", str(path)]


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(
        prog="slam-view",
        description="Open a run's Rerun recording (RUN_DIR/recording.rrd) in the Rerun viewer.",
    )
    parser.add_argument("run_dir", type=Path, help="a run directory of slam-run, or an .rrd file")
    args = parser.parse_args(argv)
    path = recording_path(args.run_dir)
    try:
        import rerun  # noqa: F401  (only to fail with the install hint, not with python -m's message)
    except ImportError as exc:
        raise ConfigError(
            "rerun-sdk is not installed; install it with pip install 'rerun-sdk>=0.41,<0.42'"
        ) from exc
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise ConfigError(
            f"no display to open the viewer on (DISPLAY and WAYLAND_DISPLAY are unset); copy {path} to a "
            "machine with one and run `rerun FILE.rrd` there, or serve it with `rerun --serve-web FILE.rrd`"
        )
    print(f"opening {path}", file=sys.stderr)
    return subprocess.call(viewer_command(path))


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
