"""Fixtures of the viz tests: an isolated $HOME and the tiny run recorded once per module."""

from __future__ import annotations

import pytest
from tiny_run import read_rrd, run_tiny


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path, monkeypatch):
    # rerun's CLI and viewer write analytics under $HOME
    monkeypatch.setenv("HOME", str(tmp_path / "home"))


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory):
    from viz.rerun_observer import RerunObserver

    path = tmp_path_factory.mktemp("rrd") / "recording.rrd"
    observer = RerunObserver.create("save", path=path)
    assert isinstance(observer, RerunObserver)
    run = run_tiny(observer)
    run.path = path
    return run, read_rrd(path)
