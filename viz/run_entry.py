"""The ``slam-run`` command: the loop of :mod:`slam.cli.run` with the Rerun recorder plugged in.

The command lives here, at the top layer, so that the SLAM loop never imports a viewer.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from slam.cli import run as slam_run


def rerun_observer(args: argparse.Namespace, default_path: Path):
    """A RerunObserver for ``--rerun``, ``--rerun-save``, ``--rerun-spawn`` or ``--rerun-connect``
    (a NullObserver with a warning when rerun-sdk or the viewer is not available)."""
    from viz.rerun_observer import RerunObserver

    if args.rerun_spawn:
        return RerunObserver.create("spawn")
    if args.rerun_connect:
        return RerunObserver.create("connect", addr=args.rerun_connect)
    return RerunObserver.create("save", path=args.rerun_save or default_path)


def main(argv: list[str] | None = None) -> int:
    return slam_run.main(argv, observer_factory=rerun_observer)
