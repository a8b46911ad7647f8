"""The joystick transport and teleop over a real FIFO, written by the simulated pad.

A FIFO stands in for ``/dev/input/js0``: same bytes, same non-blocking fd and
``wait_readable``. A writer's close gives EOF; ``ENODEV`` (what joydev returns
after an unplug) is injected with a fake reader.
"""

from __future__ import annotations

import errno
import os
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import anyio
import pytest
import structlog
from anyio.abc import TaskGroup

from control.messages import ZERO_DRIVE, Drive
from drivers.joystick import JS_EVENT_AXIS, JS_EVENT_BUTTON, JoystickDevice, encode_event
from drivers.sim.joystick import ScriptedJoystick, Step, parse_script
from firmware_host.arbiter import NAVIGATION, TELEOP, Arbiter
from firmware_host.config import JoystickConfig
from firmware_host.teleop import TeleopStats, drive_from_state, run_teleop

pytestmark = pytest.mark.hil

CFG = JoystickConfig()
B, LB, RB, START = 1, 4, 5, 7
REOPEN = 0.05
NAV_CMD = Drive(1.2, -0.05)


HANG_GUARD = 5.0  # s; a stuck test fails instead of hanging. Not a timing assertion.


async def until(pred: Callable[[], bool], what: str) -> None:
    """Wait until ``pred()`` holds (it spans the device, teleop and the arbiter)."""
    with anyio.fail_after(HANG_GUARD):
        # Polling: the predicates mix several objects, no single event covers them.
        while not pred():  # noqa: ASYNC110
            await anyio.sleep(0.002)
    assert pred(), what


@dataclass
class Rig:
    pad: ScriptedJoystick
    dev: JoystickDevice
    tg: TaskGroup
    arb: Arbiter = field(default_factory=Arbiter.with_defaults)
    changes: list[tuple[float, bool, bool, bool]] = field(default_factory=list)
    stats: TeleopStats = field(default_factory=TeleopStats)

    async def start_teleop(self) -> None:
        def on_change(now: float) -> None:
            # What the runtime would send now, and the gates that produced it.
            self.arb.submit(NAVIGATION, NAV_CMD, now)
            self.changes.append(
                (now, self.arb.gate(TELEOP), self.arb.gate(NAVIGATION), self.dev.state.connected)
            )

        await self.tg.start(
            partial(
                run_teleop, self.dev, self.arb, CFG, anyio.current_time, on_change, stats=self.stats
            )
        )

    def output(self) -> tuple[str | None, Drive]:
        now = anyio.current_time()
        self.arb.submit(NAVIGATION, NAV_CMD, now)
        out = self.arb.output(now)
        return out.active, out.requested


@asynccontextmanager
async def rig(
    tmp_path: Path,
    script: list[tuple[object, ...]] | None = None,
    *,
    held: tuple[int, ...] = (),
    read: Callable[[int, int], bytes] = os.read,
    device_first: bool = False,
) -> AsyncIterator[Rig]:
    path = str(tmp_path / "js0")
    pad = ScriptedJoystick(path, script or [])
    for n in held:
        pad.buttons[n] = True
    dev = JoystickDevice(path, REOPEN, read=read)
    async with anyio.create_task_group() as tg:
        if device_first:
            await tg.start(dev.run)
            await until(lambda: dev.open_failures >= 2, "device retried while the FIFO was missing")
            await tg.start(pad.run)
        else:
            await tg.start(pad.run)
            await anyio.sleep(0.02)  # the writer is now retrying ENXIO, no reader yet
            await tg.start(dev.run)
        await until(lambda: dev.state.connected, "connected")
        await until(lambda: dev.state.events >= 19, "the INIT burst arrived")
        yield Rig(pad, dev, tg)
        tg.cancel_scope.cancel()


# --------------------------------------------------------------------------- the transport


async def test_init_burst_rebuilds_the_state(tmp_path: Path) -> None:
    async with rig(tmp_path, held=(RB,)) as r:
        s = r.dev.state
        assert s.generation == 1
        assert s.button(RB) and not s.fresh(RB)
        assert sorted(s.buttons) == list(range(11)) and sorted(s.axes) == list(range(8))
        assert s.held == (RB,)


async def test_presses_releases_and_axis_mapping(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        s = r.dev.state
        await r.pad.hold("LB")
        await until(lambda: s.button(LB), "LB held")
        assert s.fresh(LB)
        await r.pad.set_axis("LY", -1.0)  # stick up
        await r.pad.set_axis("RX", 1.0)  # stick right
        await until(lambda: s.axis(CFG.steering_axis) == 1.0, "RX arrived")
        d = drive_from_state(s, CFG)
        assert d.speed == pytest.approx(2.0) and d.steering == pytest.approx(-0.34)
        await r.pad.set_axis("LY", 0.04)  # inside the 0.05 deadzone
        await r.pad.set_axis("RX", -0.03)
        await until(lambda: s.axis(CFG.steering_axis) < 0, "RX arrived")
        assert drive_from_state(s, CFG) == ZERO_DRIVE
        await r.pad.release("LB")
        await until(lambda: not s.button(LB), "LB released")


async def test_torn_write_is_reassembled(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        data = encode_event(123, 1, JS_EVENT_BUTTON, RB) + encode_event(
            124, -32768, JS_EVENT_AXIS, 1
        )
        version = r.dev.version
        await r.pad.write_raw(data[:5])
        await until(lambda: r.dev.decoder.pending == 5, "the partial event was read")
        assert r.dev.version == version and not r.dev.state.button(RB)
        await r.pad.write_raw(data[5:13])
        await until(lambda: r.dev.state.button(RB), "RB completed by the second write")
        assert r.dev.decoder.pending == 5
        await r.pad.write_raw(data[13:])
        await until(lambda: r.dev.state.axis(1) == -1.0, "the -32768 axis completed")
        assert r.dev.decoder.pending == 0


async def test_writer_first_or_device_first_both_connect(tmp_path: Path) -> None:
    with structlog.testing.capture_logs() as logs:
        async with rig(tmp_path, device_first=True) as r:
            assert r.dev.open_failures >= 2
    warnings = [e for e in logs if e["event"] == "joystick.unavailable"]
    assert len(warnings) == 1, "a missing device is logged once, not per retry"
    assert warnings[0]["path"] == str(tmp_path / "js0")
    assert "group 'input'" in warnings[0]["hint"]


# --------------------------------------------------------------------------- with teleop


async def test_eof_unplug_with_rb_held_then_replug_needs_a_fresh_press(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        await r.start_teleop()
        await r.pad.hold("RB")
        await until(lambda: r.arb.gate(NAVIGATION), "navigation enabled by a fresh RB")
        assert r.output() == (NAVIGATION, NAV_CMD)

        await r.pad.unplug()  # RB still physically held
        await until(lambda: not r.dev.state.connected, "EOF seen")
        assert not r.arb.gate(NAVIGATION)
        assert r.output() == (None, ZERO_DRIVE)

        await r.pad.replug()
        await until(lambda: r.dev.state.generation == 2 and r.dev.state.button(RB), "replugged")
        await anyio.sleep(0.05)
        assert not r.arb.gate(NAVIGATION), "a button held across the unplug does not count"
        assert r.output() == (None, ZERO_DRIVE)

        await r.pad.release("RB")
        await r.pad.hold("RB")
        await until(lambda: r.arb.gate(NAVIGATION), "a fresh press enables it again")
        assert r.output() == (NAVIGATION, NAV_CMD)


async def test_injected_enodev_with_rb_held_disables_autonomy_at_once(tmp_path: Path) -> None:
    fail = False

    def reader(fd: int, n: int) -> bytes:
        data = os.read(fd, n)
        if fail:
            # What joydev does after an unplug: readable, then ENODEV.
            raise OSError(errno.ENODEV, os.strerror(errno.ENODEV))
        return data

    async with rig(tmp_path, read=reader) as r:
        await r.start_teleop()
        await r.pad.hold("RB")
        await until(lambda: r.arb.gate(NAVIGATION), "navigation enabled")
        fail = True
        await r.pad.set_axis("LX", 0.3)  # makes the fd readable; the read fails
        await until(lambda: not r.dev.state.connected, "ENODEV seen")
        # The gate closed in the change callback of the disconnect itself, before any tick:
        # the last on_change saw the device disconnected and navigation already closed.
        assert r.changes[-1][1:] == (False, False, False)
        assert r.output() == (None, ZERO_DRIVE)
        fail = False

        # The device reopens; the pad notices its reader went away and, like joydev at
        # every open, sends a fresh INIT burst, with RB still held.
        await until(lambda: r.dev.state.connected and r.dev.state.generation == 2, "reopened")
        await until(lambda: r.dev.state.button(RB), "INIT reports RB held")
        await anyio.sleep(0.05)
        assert not r.arb.gate(NAVIGATION)
        assert r.output() == (None, ZERO_DRIVE)
        await r.pad.release("RB")
        await r.pad.hold("RB")
        await until(lambda: r.arb.gate(NAVIGATION), "fresh press after replug")
        assert r.dev.disconnects == 1


async def test_scripted_session_through_the_arbiter(tmp_path: Path) -> None:
    # LB drives, RB lets navigation through, both -> teleop, release -> zero,
    # B latches, START with LB held does not release, START alone does.
    script: list[tuple[object, ...]] = [
        (0.00, "axis", "LY", -0.5),
        (0.00, "hold", "LB"),
        (0.10, "hold", "RB"),
        (0.20, "release", "LB"),
        (0.30, "release", "RB"),
        (0.40, "hold", "LB"),
        (0.45, "tap", "B", 0.05),
        (0.55, "tap", "START", 0.05),
        (0.70, "release", "LB"),
        (0.75, "tap", "START", 0.05),
    ]
    seen: list[tuple[str | None, bool]] = []
    async with rig(tmp_path, script) as r:

        def record(now: float) -> None:
            r.arb.submit(NAVIGATION, NAV_CMD, now)
            out = r.arb.output(now)
            if not seen or seen[-1] != (out.active, r.arb.estop):
                seen.append((out.active, r.arb.estop))

        await r.tg.start(partial(run_teleop, r.dev, r.arb, CFG, anyio.current_time, record))
        await r.pad.finished.wait()
        await until(lambda: not r.dev.state.button(START), "script played")
        await anyio.sleep(0.05)
    assert seen == [
        (TELEOP, False),  # LB held
        (NAVIGATION, False),  # LB released while the fresh RB is held: hand-over
        (None, False),  # RB released: explicit zero
        (TELEOP, False),  # LB again
        (None, True),  # B: a latched zero over teleop; START with LB held changes nothing
        (None, False),  # START with no dead-man held releases it (nothing held: zero)
    ]


# --------------------------------------------------------------------------- the script format


def test_parse_script_forms_agree() -> None:
    tuples = parse_script([(0.5, "hold", "RB"), (10.0, "release", "RB"), (3.0, "axis", 1, -0.5)])
    toml_arrays = parse_script([[0.5, "hold", "RB"], [10, "up", 5], [3, "axis", "LY", -0.5]])
    tables = parse_script(
        [
            {"t": 0.5, "action": "down", "button": "rb"},
            {"t": 10.0, "action": "release", "button": 5},
            {"t": 3.0, "action": "axis", "axis": "LY", "value": -0.5},
        ]
    )
    text = parse_script("0.5 hold RB; 10 release RB\n3 axis LY -0.5")
    expected = [Step(0.5, "hold", RB), Step(3.0, "axis", 1, -0.5), Step(10.0, "release", RB)]
    assert tuples == toml_arrays == tables == text == expected


def test_parse_script_expands_taps_and_sorts() -> None:
    steps = parse_script("2 unplug; 1 tap B; 3 replug; 1.5 press START 0.2")
    assert [(s.action, s.target) for s in steps] == [
        ("hold", B),
        ("release", B),
        ("hold", START),
        ("release", START),
        ("unplug", None),
        ("replug", None),
    ]
    assert [s.t for s in steps] == pytest.approx([1.0, 1.1, 1.5, 1.7, 2.0, 3.0])


@pytest.mark.parametrize(
    ("script", "message"),
    [
        ("1 jump RB", "unknown action"),
        ("1 hold ZZ", "button must be"),
        ("x hold RB", "time must be a number"),
        ("-1 hold RB", ">= 0"),
        ("1 axis LY 2", "-1..1"),
        ("1 unplug now", "takes no argument"),
        ("1 hold", "takes one button"),
    ],
)
def test_parse_script_names_the_bad_step(script: str, message: str) -> None:
    with pytest.raises(ValueError, match=message) as info:
        parse_script(script)
    assert "step 1" in str(info.value)


@pytest.mark.parametrize("kind", ["char-device", "regular-file"])
async def test_a_path_that_is_not_a_joystick_is_refused(tmp_path: Path, kind: str) -> None:
    # /dev/null is a character device that does not answer JSIOCGVERSION, like an
    # evdev node or a serial port would not; reading either as js_events is garbage.
    if kind == "char-device":
        path = "/dev/null"
        expected = "not a joydev device"
    else:
        path = str(tmp_path / "events.bin")
        await anyio.Path(path).write_bytes(encode_event(0, 1, JS_EVENT_BUTTON, RB) * 4)
        expected = "not a character device or FIFO"
    dev = JoystickDevice(path, REOPEN)
    with structlog.testing.capture_logs() as logs:
        async with anyio.create_task_group() as tg:
            await tg.start(dev.run)
            await until(lambda: dev.open_failures >= 3, "retried")
            tg.cancel_scope.cancel()
    assert not dev.state.connected and dev.state.events == 0 and dev.opens == 0
    (warning,) = [e for e in logs if e["event"] == "joystick.unavailable"]
    assert expected in warning["problem"]
