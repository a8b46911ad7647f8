"""Replay on real captures, the output comparison, and the --record/--viz wiring."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from drivers.velodyne.pcap import read_pcap
from firmware_host.cli import main
from firmware_host.config import Config, replace, to_toml
from firmware_host.recording.replay import (
    GateChange,
    ReplayError,
    ReplayOutput,
    compare_outputs,
    gates_from_joystick,
    gates_from_outputs,
    outputs_from_messages,
    replay_clocked,
    replay_steps,
)
from tests.conftest import find_data

CAPTURE = "velodyne/vlp-16-test-90deg-1-50-frames.pcap"


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    # The CLI configures structlog onto pytest's captured stream, which closes after the
    # test: later tests must not log into it.
    yield
    structlog.reset_defaults()


def capture_packets(path: Path, port: int = 2368) -> list[tuple[float, bytes]]:
    recs = [r for r in read_pcap(path) if r.dst_port == port]
    return [(r.timestamp - recs[0].timestamp, r.payload) for r in recs]


def capture_config(**lidar: object) -> Config:
    # That capture's sensor sits level; its old firmware writes the HDL-32E product byte.
    return replace(Config(), lidar={"model": "VLP-16", "mount_yaw_deg": 90.0, **lidar})


# --------------------------------------------------------------------------- pcap


def test_pcap_replay_runs_the_stack_and_writes_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capture = find_data(CAPTURE)
    cfg_file = tmp_path / "car.toml"
    cfg_file.write_text(to_toml(capture_config()))
    out = tmp_path / "report"
    code = main(["replay", str(capture), "--config", str(cfg_file), "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "on a simulated clock, given config" in printed and "commands:" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "clock"
    assert summary["packets"] > 1000 and summary["scans"] > 100
    assert summary["follower_scans"] > 20 and summary["safety_scans"] > 20
    # The capture's nearest walls lie behind the sensor (the fitted lines' nearest points
    # 98 deg behind the right side's perpendicular, 74 deg behind the left's): neither is a
    # wall beside (control.follower.alongside), so the follower drives on by the road ahead
    # with no distance estimate, and navigation commands the car.
    assert summary["estimates"] == 0 and summary["commands"] > summary["follower_scans"]
    assert "navigation" in printed.split("commands:")[1].splitlines()[0]
    for name in ("error.png", "commands.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (out / "outputs.csv").read_text().splitlines()
    assert rows[0] == "t,speed,steering,active,cause,seq"
    assert len(rows) == summary["commands"] + 1


def test_pcap_replay_without_packets_on_the_port_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg_file = tmp_path / "car.toml"
    cfg_file.write_text(to_toml(capture_config(port=2999)))
    code = main(["replay", str(find_data(CAPTURE)), "--config", str(cfg_file)])
    printed = capsys.readouterr().out
    assert code == 0 and "no UDP packets to port 2999" in printed


def test_replay_of_a_missing_file_exits_2(tmp_path: Path) -> None:
    assert main(["replay", str(tmp_path / "nothing.mcap")]) == 2
    assert main(["replay", str(tmp_path / "nothing.pcap")]) == 2


def test_clocked_replay_is_deterministic_and_follows_the_gate() -> None:
    packets = capture_packets(find_data(CAPTURE))
    cfg = capture_config()
    a = replay_clocked(cfg, packets, open_navigation=True)
    b = replay_clocked(cfg, packets, open_navigation=True)
    assert a.outputs == b.outputs and a.estimates == b.estimates
    assert any(o.active == "navigation" for o in a.outputs)
    # Ticks at the arbiter's rate between the packets (2.5 s of capture at 50 Hz).
    ticks = [o for o in a.outputs if o.cause == "tick"]
    duration = packets[-1][0] - packets[0][0]
    assert abs(len(ticks) - duration * cfg.arbiter.rate_hz) <= 1
    # Gated off, navigation never drives.
    shut = replay_clocked(cfg, packets)
    assert all(o.active != "navigation" for o in shut.outputs)
    # Opened half way through by a recorded gate change, closed again by the e-stop.
    mid = packets[len(packets) // 2][0]
    gated = replay_clocked(
        cfg,
        packets,
        gates=[GateChange(mid, navigation=True), GateChange(mid + 0.5, estop=True)],
    )
    nav_t = [o.t for o in gated.outputs if o.active == "navigation"]
    assert nav_t and min(nav_t) >= mid and max(nav_t) < mid + 0.5
    assert all(o.speed == 0.0 for o in gated.outputs if o.t >= mid + 0.5)


def test_clocked_replay_takes_the_measured_speed_from_telemetry() -> None:
    packets = capture_packets(find_data(CAPTURE))[:600]
    cfg = capture_config()
    slow = replay_clocked(cfg, packets, open_navigation=True, telemetry=[(0.0, 0.0)])
    fast = replay_clocked(
        cfg, packets, open_navigation=True, telemetry=[(t, 3.0) for t, _ in packets[::20]]
    )
    # Safety plans its stop distance with the measured speed, so its verdicts differ.
    assert slow.safety != fast.safety


# --------------------------------------------------------------------------- comparison


def _out(speed: float, steering: float = 0.1, active: str | None = "navigation") -> ReplayOutput:
    return ReplayOutput(1.0, speed, steering, active, cause="side", seq=3, op=7)


def test_compare_outputs_is_bit_exact() -> None:
    a = [_out(0.5), _out(1.0)]
    assert compare_outputs(a, list(a)).exact
    nudged = [_out(0.5), _out(math.nextafter(1.0, 2.0))]
    cmp = compare_outputs(a, nudged)
    assert not cmp.exact and cmp.matched == 1 and "output 1" in (cmp.first_mismatch or "")
    assert not compare_outputs(a, [_out(0.5), _out(1.0, active="safety")]).exact
    assert not compare_outputs(a, a[:1]).exact
    assert not compare_outputs(a, [*a, _out(0.0)]).exact


def test_outputs_from_messages_sorts_by_step() -> None:
    msgs: list[dict[str, Any]] = [
        {"t": 2.0, "speed": 1.0, "steering": 0.0, "active": "safety", "op": 9, "cause": "cone"},
        {"t": 1.0, "speed": 0.5, "steering": 0.1, "active": None, "op": 4, "cause": "tick"},
    ]
    got = outputs_from_messages(msgs)
    assert [o.op for o in got] == [4, 9] and got[0].active is None and got[1].seq is None


def test_step_replay_needs_the_step_numbers() -> None:
    with pytest.raises(ReplayError, match="no step number"):
        replay_steps(Config(), [], [], [{"t": 1.0, "speed": 0.0, "steering": 0.0}])


def test_step_replay_reports_a_scan_the_packets_never_make() -> None:
    steps = [{"t": 1.0, "op": 1, "kind": "side", "sector": "follower", "seq": 5, "stamp": 1.0}]
    with pytest.raises(ReplayError, match="never produce scan #5"):
        replay_steps(Config(), [], steps, [])


def test_gate_timelines() -> None:
    msgs: list[dict[str, Any]] = [
        {"t": 1.0, "navigation_gate": True, "teleop_gate": False, "estop": False},
        {"t": 2.0, "axes": {}},
        # The runtime's periodic re-send of an unchanged state is no gate change.
        {"t": 2.5, "navigation_gate": True, "teleop_gate": False, "estop": False, "repeat": True},
        {"t": 3.0, "navigation_gate": False, "teleop_gate": False, "estop": True},
    ]
    assert gates_from_joystick(msgs) == [
        GateChange(1.0, navigation=True, teleop=False, estop=False),
        GateChange(3.0, navigation=False, teleop=False, estop=True),
    ]
    outs = [
        ReplayOutput(t, 0.0, 0.0, a) for t, a in ((1, None), (2, "navigation"), (4, "navigation"))
    ]
    assert gates_from_outputs(outs) == [
        GateChange(2.0, navigation=True),
        GateChange(4.0, navigation=False),
    ]


# --------------------------------------------------------------------------- wiring


def test_record_flag_and_config_choose_the_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("foxglove")
    from firmware_host.commands.run import open_outputs

    monkeypatch.chdir(tmp_path)
    none = open_outputs(Config(), None, None)
    assert none.recorder is None and none.view is None and none.channels is None
    assert none.on_exit == ()

    default = open_outputs(Config(), "", None)  # --record alone: recording.directory
    try:
        assert default.recorder is not None and default.channels is default.recorder
        assert default.recorder.directory == Path("recordings")
        assert default.cfg.recording.enabled
    finally:
        default.close()
    assert list((tmp_path / "recordings").glob("racecar-*-000.mcap"))

    given = open_outputs(Config(), str(tmp_path / "mine"), None, default_dir="elsewhere")
    given.close()
    assert given.recorder is not None and given.recorder.directory == tmp_path / "mine"

    enabled = replace(Config(), recording={"enabled": True})
    sim = open_outputs(enabled, None, None, default_dir=str(tmp_path / "run"))
    sim.close()
    assert sim.recorder is not None and sim.recorder.directory == tmp_path / "run"


def test_viz_alone_streams_its_own_channels() -> None:
    pytest.importorskip("foxglove")
    from firmware_host.commands.run import open_outputs

    out = open_outputs(Config(), None, "127.0.0.1:0")
    try:
        assert out.recorder is None and out.view is not None
        assert out.channels is out.view.channels and not out.view.channels.raw_packets
        assert out.view.url.startswith("ws://127.0.0.1:")
    finally:
        out.close()
        out.close()  # idempotent


def test_bad_viz_address_stops_the_start(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--viz", "host:port"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
