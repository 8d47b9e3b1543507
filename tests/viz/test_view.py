"""slam-view: opens RUN_DIR/recording.rrd in rerun's viewer; clear errors otherwise."""

from __future__ import annotations

import sys

import viz.view as view


def test_missing_recording_is_a_clear_error(tmp_path, capsys):
    assert view.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"no Rerun recording at {tmp_path / 'recording.rrd'}" in err


def test_missing_run_dir_is_a_clear_error(tmp_path, capsys):
    assert view.main([str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_opens_the_recording_in_the_viewer(tmp_path, monkeypatch):
    (tmp_path / "recording.rrd").write_bytes(b"")
    calls = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(view.subprocess, "call", lambda cmd: calls.append(cmd) or 0)
    assert view.main([str(tmp_path)]) == 0
    assert calls == [[sys.executable, "-m", "rerun", str(tmp_path / "recording.rrd")]]


def test_headless_is_a_clear_error(tmp_path, monkeypatch, capsys):
    (tmp_path / "recording.rrd").write_bytes(b"")
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert view.main([str(tmp_path)]) == 2
    assert "no display" in capsys.readouterr().err
