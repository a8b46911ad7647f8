"""The send path writes a command when it changed, when it is a stop, or when its re-send is
due; an unchanged command in between is held (counted, not a drop)."""

from __future__ import annotations

import pytest

from control.messages import Drive
from drivers.vesc.ackermann import VescCommand
from drivers.vesc.transport import VescTransport
from firmware_host.arbiter import TELEOP
from firmware_host.config import default_sim_config, replace
from firmware_host.control_cycle import CycleListener
from firmware_host.runtime import ResendPolicy, Runtime
from firmware_host.steps import OutputStep

pytestmark = pytest.mark.anyio

DRIVE = VescCommand(4614.0, 0.5)
STOP = VescCommand(0.0, 0.5)
BRAKE = VescCommand(0.0, 0.5, brake_current=20.0)


def test_a_changed_command_goes_out_an_unchanged_one_waits_for_its_resend() -> None:
    r = ResendPolicy(0.1)
    assert r.due(DRIVE, 0.0, 0)
    r.wrote(DRIVE, 0.0, 0)
    assert not r.due(DRIVE, 0.05, 0)
    assert r.due(VescCommand(4614.0, 0.51), 0.05, 0)  # changed
    assert r.due(DRIVE, 0.1, 0)  # the re-send is due
    assert r.held == 1


@pytest.mark.parametrize("stop", [STOP, BRAKE])
def test_a_stop_is_written_every_time(stop: VescCommand) -> None:
    r = ResendPolicy(0.1)
    r.wrote(stop, 0.0, 0)
    assert all(r.due(stop, t, 0) for t in (0.0, 0.001, 0.02))
    assert r.held == 0


def test_after_a_dropped_write_or_a_reconnect_the_command_goes_out() -> None:
    r = ResendPolicy(0.1)
    r.wrote(DRIVE, 0.0, 0)
    r.wrote(DRIVE, None, 0)  # dropped: the VESC may not have it
    assert r.due(DRIVE, 0.01, 0)
    r.wrote(DRIVE, 0.01, 0)
    assert r.due(DRIVE, 0.02, 1)  # the transport reconnected since


class _FakeVesc(VescTransport):
    def __init__(self) -> None:
        super().__init__()
        self._connected = True
        self.written: list[VescCommand] = []

    def _validate(self, command: VescCommand) -> None:
        pass

    async def _write_command(self, command: VescCommand) -> bool:
        self.written.append(command)
        return True

    async def run(self) -> None:
        pass


class _Outputs(CycleListener):
    def __init__(self) -> None:
        self.steps: list[OutputStep] = []

    def on_output(self, output: OutputStep, scan: object, written: float | None) -> None:
        self.steps.append(output)


async def test_the_runtime_holds_an_unchanged_drive_and_writes_every_stop() -> None:
    cfg = replace(default_sim_config(), vesc={"resend_interval": 0.1})
    vesc = _FakeVesc()
    outputs = _Outputs()
    rt = Runtime(cfg, vesc=vesc, listeners=[outputs])
    # Ticks (every 20 ms) while nothing is live: each zero is written.
    for k in range(3):
        await rt.send_output(0.02 * k, cause="tick")
    assert len(vesc.written) == 3 and all(c.is_stop for c in vesc.written)
    # Teleop drives: the first output goes out, the unchanged ones until 0.1 s later wait.
    rt.cycle.set_gate(TELEOP, True, 0.06, "test")
    t = 0.06
    for _ in range(10):
        rt.cycle.submit(TELEOP, Drive(0.5, 0.0), t)
        await rt.send_output(t, cause="tick")
        t += 0.02
    driving = vesc.written[3:]
    assert driving and not any(c.is_stop for c in driving)
    # 10 ticks over 0.2 s; the limits stage ramps the speed, so the command changes
    # while it ramps; once it is steady, at most one write per 0.1 s.
    held = [s for s in outputs.steps if s.held]
    assert held and all(not s.sent for s in held)
    assert rt.stats.commands_dropped == 0
    assert rt.summary(t)["commands_held"] == len(held)
    # The stop: written at once, and again at every tick.
    rt.cycle.set_gate(TELEOP, False, t, "released")
    n = len(vesc.written)
    for _ in range(3):
        await rt.send_output(t, cause="tick")
        t += 0.02
    assert len(vesc.written) == n + 3 and all(c.is_stop for c in vesc.written[n:])
