"""Config parsing, validation messages, and the ``racecar config`` command."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from firmware_host.cli import main
from firmware_host.config import (
    Config,
    ConfigError,
    config_from_dict,
    default_sim_config,
    load_config,
    replace,
    to_toml,
)
from tests.conftest import REPO


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "car.toml"
    p.write_text(text)
    return p


def test_defaults_round_trip_through_toml(tmp_path: Path) -> None:
    text = to_toml(Config(), documented=True)
    assert load_config(write(tmp_path, text)) == Config()


def test_shipped_configs_are_valid() -> None:
    sim = default_sim_config()
    assert sim.lidar.mount_yaw_deg == 60.0
    assert load_config(REPO / "systemd" / "racecar.toml").limits.max_speed == 2.0


def test_unknown_key_names_its_dotted_path() -> None:
    with pytest.raises(ConfigError) as err:
        config_from_dict({"follower": {"sped": 1.0}})
    assert any(e.startswith("follower.sped: unknown key") for e in err.value.errors)


def test_unknown_section() -> None:
    with pytest.raises(ConfigError, match="lidr: unknown section"):
        config_from_dict({"lidr": {}})


def test_out_of_range_names_key_and_range() -> None:
    with pytest.raises(ConfigError) as err:
        config_from_dict({"follower": {"speed": -3}})
    assert err.value.errors == ["follower.speed: -3.0 is out of range; allowed from 0 to 10"]


def test_wrong_type_and_choice() -> None:
    with pytest.raises(ConfigError) as err:
        config_from_dict(
            {"lidar": {"port": "2368", "scan_mode": "cone"}, "recording": {"enabled": 1}}
        )
    msgs = "\n".join(err.value.errors)
    assert "lidar.port: expected an integer" in msgs
    assert "lidar.scan_mode: 'cone' is not allowed; choose one of 'ring', 'band'" in msgs
    assert "recording.enabled: expected a boolean" in msgs
    assert len(err.value.errors) == 3  # every error is reported, not just the first


def test_cross_checks() -> None:
    with pytest.raises(ConfigError, match="priorities must be unique"):
        config_from_dict({"arbiter": {"safety_priority": 10}})
    with pytest.raises(ConfigError, match="servo_min"):
        config_from_dict({"vesc": {"servo_min": 0.9}})


def test_replace_validates() -> None:
    cfg = replace(Config(), follower={"side": "left"})
    assert cfg.follower.side == "left"
    with pytest.raises(ConfigError, match=r"follower\.side"):
        replace(cfg, follower={"side": "middle"})


def test_cli_config_check_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "[follower]\nspeed = -3\nsid = 'left'\n")
    assert main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "follower.speed" in err and "follower.sid: unknown key" in err


def test_cli_config_check_prints_effective(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "[follower]\nside = 'left'\n")
    assert main(["config", "check", str(path)]) == 0
    out = capsys.readouterr().out
    assert 'side = "left"' in out and "[limits]" in out


def test_cli_bad_toml_and_missing_file(tmp_path: Path) -> None:
    assert main(["config", "check", str(write(tmp_path, "[follower\n"))]) == 2
    assert main(["config", "check", str(tmp_path / "nope.toml")]) == 2


def test_console_script_help_and_module_entry() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "firmware_host", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "config" in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "firmware_host", "config", "default"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "[arbiter]" in out.stdout and "# teleop input priority" in out.stdout
