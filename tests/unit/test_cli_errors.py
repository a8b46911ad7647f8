"""Bad input to the commands fails at once, with exit code 2 and a message naming it."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_host.cli import main


def test_sim_unknown_world(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--world", "nowhere", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "hallway_loop" in err  # it lists the built-in worlds


def test_sim_bad_speed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--speed", "-2", "--out", str(tmp_path)]) == 2
    assert "follower.speed" in capsys.readouterr().err


def test_run_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "car.toml"
    bad.write_text("[vesc]\ntransport = 'usb'\n")
    assert main(["run", "--config", str(bad)]) == 2
    assert "vesc.transport" in capsys.readouterr().err
