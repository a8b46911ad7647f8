"""The CAN VESC transport over python-can's virtual bus (and SocketCAN vcan0 where the
kernel has CAN), with the simulated VESC on the same bus."""

from __future__ import annotations

import socket
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import anyio
import can
import pytest
from can.interfaces.virtual import VirtualBus
from structlog.testing import capture_logs

from drivers.sim.vesc import SimVesc, SimVescCan
from drivers.vesc.ackermann import VescCommand
from drivers.vesc.can_transport import VescCanTransport
from firmware_host.sim_session import wait_for

pytestmark = pytest.mark.hil


def channel() -> str:
    return f"vesc-test-{uuid.uuid4().hex}"


@asynccontextmanager
async def sim_on_bus(core: SimVesc, bus: can.BusABC) -> AsyncIterator[SimVescCan]:
    sim = SimVescCan(core, bus)
    try:
        async with anyio.create_task_group() as tg:
            tg.start_soon(sim.run)
            try:
                yield sim
            finally:
                tg.cancel_scope.cancel()
    finally:
        bus.shutdown()


async def test_virtual_bus_commands_and_status() -> None:
    ch = channel()
    core = SimVesc(controller_id=5)
    async with (
        sim_on_bus(core, can.Bus(interface="virtual", channel=ch)),
        VescCanTransport("virtual", ch, 500000, controller_id=5) as vesc,
    ):
        await wait_for(lambda: vesc.connected)
        core.set_motion(1.0, 2.0)

        def ready() -> bool:
            t = vesc.telemetry
            return (
                t is not None
                and t.erpm == 4614.0
                and t.tachometer is not None
                and (t.tachometer == core.conversion.distance_to_tachometer(2.0))
            )

        await wait_for(ready)
        await wait_for(lambda: vesc.telemetry is not None and vesc.telemetry.v_in == 12.0)
        await wait_for(lambda: vesc.telemetry is not None and vesc.telemetry.temp_fet_c == 30.0)
        t = vesc.telemetry
        assert t is not None and t.source == "can" and t.fault is None
        assert vesc.telemetry_fresh(anyio.current_time(), 0.5)

        sent_at = await vesc.send_drive(1234, 0.7)
        assert sent_at is not None
        await wait_for(lambda: core.commanded_erpm == 1234.0)
        assert core.servo == pytest.approx(0.7)
        # The servo used the no-reply mode: the sim had nothing to answer.
        assert core.counters.can_replies_unsupported == 0

        await vesc.send(VescCommand(0.0, 0.5, brake_current=10.0))
        await wait_for(lambda: core.mode == "brake")
        assert core.brake_current == 10.0
        assert vesc.counters.frames_sent == 4 and vesc.counters.send_errors == 0


async def test_other_controllers_frames_are_ignored() -> None:
    ch = channel()
    other = SimVesc(controller_id=9)
    other.set_motion(3.0, 0.0)
    async with (
        sim_on_bus(other, can.Bus(interface="virtual", channel=ch)),
        VescCanTransport("virtual", ch, controller_id=5) as vesc,
    ):
        await wait_for(lambda: vesc.counters.frames_received >= 10)
        assert vesc.telemetry is None
        await vesc.send_drive(100, 0.5)
        # Both frames reached the other controller (however slowly), which ignored them.
        await wait_for(lambda: other.counters.can_ignored >= 2)
        assert other.commanded_erpm == 0.0


async def test_telemetry_goes_stale_when_vesc_stops() -> None:
    ch = channel()
    core = SimVesc(controller_id=1)
    vesc = VescCanTransport("virtual", ch, controller_id=1)
    async with vesc:
        async with sim_on_bus(core, can.Bus(interface="virtual", channel=ch)):
            await wait_for(lambda: vesc.telemetry is not None)
        # The simulated VESC is gone (its bus shut down): no more STATUS frames.
        await wait_for(lambda: not vesc.telemetry_fresh(anyio.current_time(), 0.05))
        assert vesc.connected


async def test_error_frames_counted_and_bus_off_rebuilds() -> None:
    ch = channel()
    core = SimVesc(controller_id=2)
    with capture_logs() as logs:
        async with sim_on_bus(core, can.Bus(interface="virtual", channel=ch)):
            vesc = VescCanTransport("virtual", ch, controller_id=2, reconnect_min=0.01)
            async with vesc:
                await wait_for(lambda: vesc.telemetry is not None)
                injector = can.Bus(interface="virtual", channel=ch)
                try:
                    injector.send(can.Message(arbitration_id=0x004, is_error_frame=True))
                    await wait_for(lambda: vesc.counters.error_frames == 1)
                    assert vesc.counters.reconnects == 0
                    injector.send(can.Message(arbitration_id=0x040, is_error_frame=True))  # bus-off
                    await wait_for(lambda: vesc.counters.reconnects == 1)
                    await wait_for(lambda: vesc.connected)
                finally:
                    injector.shutdown()
                assert vesc.counters.error_frames == 2
                assert await vesc.send_drive(800, 0.5) is not None
                await wait_for(lambda: core.commanded_erpm == 800.0)
    events = [e["event"] for e in logs]
    assert events.count("vesc.can.error_frame") == 1
    assert events.count("vesc.can.bus_failed") == 1


class FlakyBus(VirtualBus):
    """A virtual bus whose send fails while ``fail`` is set."""

    fail = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if FlakyBus.fail:
            raise can.CanOperationError("Transmit buffer full")
        super().send(msg, timeout)


async def test_send_errors_counted_and_bus_retried() -> None:
    ch = channel()
    core = SimVesc(controller_id=4)
    made: list[can.BusABC] = []

    def factory() -> can.BusABC:
        bus = FlakyBus(channel=ch)
        made.append(bus)
        return bus

    FlakyBus.fail = True
    try:
        with capture_logs() as logs:
            async with sim_on_bus(core, can.Bus(interface="virtual", channel=ch)):
                vesc = VescCanTransport(
                    "virtual",
                    ch,
                    controller_id=4,
                    bus_factory=factory,
                    max_send_errors=3,
                    reconnect_min=0.01,
                )
                async with vesc:
                    await wait_for(lambda: vesc.connected)
                    for _ in range(3):
                        # Never raises into the caller: dropped and counted.
                        assert await vesc.send_drive(100, 0.5) is None
                    assert vesc.counters.send_errors == 3
                    assert vesc.counters.commands_dropped == 3
                    FlakyBus.fail = False
                    await wait_for(lambda: vesc.counters.reconnects == 1 and vesc.connected)
                    assert len(made) == 2
                    assert await vesc.send_drive(900, 0.5) is not None
                    await wait_for(lambda: core.commanded_erpm == 900.0)
    finally:
        FlakyBus.fail = False
    events = [e["event"] for e in logs]
    assert events.count("vesc.can.send_error") == 1  # the first of the streak only
    assert events.count("vesc.can.bus_failed") == 1


async def test_bus_unavailable_logged_once_then_retried() -> None:
    ch = channel()
    attempts: list[int] = []

    def factory() -> can.BusABC:
        attempts.append(1)
        if len(attempts) < 4:
            raise can.CanInitializationError("no such device")
        return can.Bus(interface="virtual", channel=ch)

    with capture_logs() as logs:
        vesc = VescCanTransport("virtual", ch, bus_factory=factory, reconnect_min=0.01)
        async with vesc:
            await wait_for(lambda: vesc.connected)
    assert len(attempts) == 4 and vesc.counters.connect_failures == 3
    assert [e["event"] for e in logs if e["log_level"] == "warning"] == ["vesc.can.unavailable"]


def _socketcan_skip_reason() -> str | None:
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel has no CAN support (socket(AF_CAN) failed: {exc})"
    try:
        s.bind(("vcan0",))
    except OSError as exc:
        return f"no vcan0 interface ({exc}); create it with: ip link add dev vcan0 type vcan"
    finally:
        s.close()
    return None


_SKIP = _socketcan_skip_reason()


@pytest.mark.skipif(_SKIP is not None, reason=_SKIP or "")
async def test_socketcan_vcan0() -> None:
    core = SimVesc(controller_id=6)
    sim_bus: Any = can.Bus(interface="socketcan", channel="vcan0")
    async with (
        sim_on_bus(core, sim_bus),
        VescCanTransport("socketcan", "vcan0", 500000, controller_id=6) as vesc,
    ):
        await wait_for(lambda: vesc.connected)
        core.set_motion(0.5, 0.0)
        await wait_for(lambda: vesc.telemetry is not None and vesc.telemetry.erpm == 2307.0)
        await vesc.send_drive(1500, 0.45)
        await wait_for(lambda: core.commanded_erpm == 1500.0)
