"""Joystick faults against the real runtime: the pad unplugged with RB held (EOF and ENODEV)."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import anyio
import pytest
from structlog.testing import capture_logs

from drivers.joystick import JoystickDevice
from tests.faults.harness import Rig, events, record_figure, rig, wait_for

pytestmark = pytest.mark.hil

#: The issue's bound: zero within 0.1 s of the unplug.
ZERO_BOUND = 0.1


async def _replug_needs_fresh_press(r: Rig, t_fault: float) -> float:
    """Replug with RB still held; returns when the commands became zero for good.

    The bound is checked on that moment, taken once the replugged pad has been
    watched for 0.5 s: the zero came within it and nothing moved after it.
    """
    await r.pad.replug()  # RB is still held: the INIT burst reports it held
    js = r.runtime.joystick
    await wait_for(lambda: js.state.connected, 5.0)
    await anyio.sleep(0.5)
    # Held across the unplug is not a fresh press: autonomy stays off, nothing moves.
    assert js.state.button(r.cfg.joystick.autonomy_button)
    assert not r.runtime.stack.arbiter.gate("navigation")
    stopped = r.log.zero_from(t_fault)
    assert stopped is not None, r.log.since(t_fault)[-5:]
    assert stopped.t - t_fault <= ZERO_BOUND, (stopped.t - t_fault, r.log.since(t_fault)[:10])
    # A fresh press enables it again.
    pressed = anyio.current_time()
    await r.pad.release("RB")
    await r.pad.hold("RB")
    await wait_for(lambda: r.log.first_moving_after(pressed) is not None, 5.0)
    return stopped.t


async def test_joystick_unplugged_with_rb_held(tmp_path: Path) -> None:
    with capture_logs() as logs:
        async with rig(tmp_path) as r:
            await r.driving()
            await r.pad.unplug()  # the reader sees EOF
            unplugged = anyio.current_time()
            await wait_for(lambda: not r.runtime.stack.arbiter.gate("navigation"), 5.0)
            assert r.runtime.joystick.disconnects == 1
            stopped = await _replug_needs_fresh_press(r, unplugged)
            record_figure("joystick-eof", "zero_after_unplug_s", stopped - unplugged)
    gone = events(logs, "joystick.disconnected")
    assert len(gone) == 1 and gone[0]["reason"] == "end of file"
    assert events(logs, "teleop.autonomy_needs_fresh_press")
    assert any(
        e["input"] == "navigation" and not e["enabled"] for e in events(logs, "arbiter.gate")
    )


class VanishingDevice:
    """``os.read`` until told the device is gone; then one ``ENODEV``, as joydev gives."""

    def __init__(self) -> None:
        self.gone = False
        self.raised = 0

    def __call__(self, fd: int, n: int) -> bytes:
        if self.gone:
            self.gone = False
            self.raised += 1
            raise OSError(errno.ENODEV, os.strerror(errno.ENODEV))
        return os.read(fd, n)


async def test_joystick_enodev_with_rb_held(tmp_path: Path) -> None:
    reader = VanishingDevice()
    device = JoystickDevice(str(tmp_path / "joystick"), reopen_interval=0.05, read=reader)
    with capture_logs() as logs:
        async with rig(tmp_path, runtime_kwargs={"joystick": device}) as r:
            await r.driving()
            reader.gone = True
            # The next read (the pad's next event) fails with ENODEV.
            t_gone = anyio.current_time()
            await r.pad.set_axis("LX", 0.1)
            await wait_for(lambda: reader.raised == 1, 5.0)
            await wait_for(lambda: not r.runtime.stack.arbiter.gate("navigation"), 5.0)
            stopped = await _replug_needs_fresh_press(r, t_gone)
            record_figure("joystick-enodev", "zero_after_enodev_s", stopped - t_gone)
    gone = events(logs, "joystick.disconnected")
    assert len(gone) == 1 and "ENODEV" in gone[0]["reason"]
