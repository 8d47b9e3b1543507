"""Bad input: rerun-sdk missing or no viewer -> a clear message and a NullObserver; the loop still runs."""

from __future__ import annotations

import logging
import socket
import sys

import pytest
from tiny_run import run_tiny

from core.errors import ConfigError
from slam.observer import NullObserver
from viz.rerun_observer import RerunObserver


def _assert_fallback(observer, caplog, *words):
    assert type(observer) is NullObserver
    text = caplog.text
    assert "Rerun visualisation is off" in text and "continues without a recording" in text
    for word in words:
        assert word in text
    run_tiny(observer)  # every hook of the tiny run works on the fallback


def test_missing_rerun_sdk_falls_back(monkeypatch, caplog, tmp_path):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    with caplog.at_level(logging.WARNING):
        observer = RerunObserver.create("save", path=tmp_path / "x.rrd")
    _assert_fallback(observer, caplog, "rerun-sdk is not installed", "pip install 'rerun-sdk>=0.41,<0.42'")
    assert not (tmp_path / "x.rrd").exists()


def test_wrong_rerun_version_falls_back(monkeypatch, caplog, tmp_path):
    import rerun

    monkeypatch.setattr(rerun, "__version__", "0.22.1")
    with caplog.at_level(logging.WARNING):
        observer = RerunObserver.create("save", path=tmp_path / "x.rrd")
    _assert_fallback(observer, caplog, "rerun-sdk 0.22.1 is installed")


def test_spawn_without_display_falls_back(monkeypatch, caplog):
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with caplog.at_level(logging.WARNING):
        observer = RerunObserver.create("spawn")
    _assert_fallback(observer, caplog, "cannot spawn", "no display")


def test_spawn_failure_falls_back(monkeypatch, caplog):
    import rerun

    def fail(self, **kwargs):
        raise RuntimeError('Failed to find Rerun Viewer executable at "rerun"')

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(rerun.RecordingStream, "spawn", fail)
    with caplog.at_level(logging.WARNING):
        observer = RerunObserver.create("spawn")
    _assert_fallback(observer, caplog, "cannot spawn", "Failed to find Rerun Viewer executable")


def test_spawned_viewer_that_never_listens_falls_back(monkeypatch, caplog):
    """spawn() itself only warns when the viewer dies at start; the port check catches it."""
    import rerun

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(rerun.RecordingStream, "spawn", lambda self, **kw: None)
    with caplog.at_level(logging.WARNING):
        observer = RerunObserver.create("spawn", addr=str(_free_port()))
    _assert_fallback(observer, caplog, "is not listening on port")


def test_connect_without_viewer_falls_back(caplog):
    with caplog.at_level(logging.WARNING):
        observer = RerunObserver.create("connect", addr=f"127.0.0.1:{_free_port()}")
    _assert_fallback(observer, caplog, "cannot connect", "no viewer listens at rerun+http://127.0.0.1:")


def test_bad_arguments_raise():
    with pytest.raises(ConfigError, match="needs a path"):
        RerunObserver.create("save")
    with pytest.raises(ConfigError, match="'save', 'spawn' or 'connect'"):
        RerunObserver.create("serve")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
