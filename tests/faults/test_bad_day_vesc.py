"""A VESC replugged with a firmware the driver refuses (issue 20).

The runtime must refuse to drive that VESC, say why, and keep everything else running
(the joystick, the LIDAR, the health line), ready for the right VESC: not exit 1.
"""

from __future__ import annotations

from pathlib import Path

import anyio
import pytest
from structlog.testing import capture_logs

from drivers.vesc.protocol import FwVersion
from tests.faults.harness import events, rig, wait_for

pytestmark = pytest.mark.hil


async def test_a_refused_firmware_after_a_replug_keeps_the_rest_running(tmp_path: Path) -> None:
    with capture_logs() as logs:
        async with rig(tmp_path) as r:
            vesc = r.runtime.vesc
            good = r.core.firmware
            await r.driving()
            r.pty.unplug()
            await wait_for(lambda: not vesc.connected, 5.0)
            r.core.firmware = FwVersion(5, 1, "60")  # another VESC, too old to decode
            r.pty.open()
            await wait_for(
                lambda: r.done.is_set() or bool(events(logs, "vesc.serial.firmware_refused")),
                10.0,
            )
            assert not r.done.is_set(), f"the runtime ended (exit {r.exit_code})"
            refused_at = anyio.current_time()
            await anyio.sleep(1.5)  # several handshakes against the refused VESC
            assert not r.done.is_set(), f"the runtime ended (exit {r.exit_code})"
            assert not vesc.connected
            # The rest keeps running: LIDAR scans, the joystick, the health line.
            packets = r.runtime.assembler.packets
            await wait_for(lambda: r.runtime.assembler.packets > packets, 5.0)
            assert r.runtime.joystick.state.connected
            summary = r.runtime.summary(anyio.current_time())
            assert summary["vesc"] is False and "5.01" in summary["vesc_refused"]
            # Nothing was sent to drive the refused VESC.
            assert not [c for c in r.log.commands if c.t >= refused_at]
            # The right VESC again: it drives.
            r.pty.unplug()
            r.core.firmware = good
            replug = anyio.current_time()
            r.pty.open()
            await wait_for(lambda: vesc.connected, 10.0)
            await wait_for(lambda: r.log.first_moving_after(replug) is not None, 10.0)
            assert r.runtime.summary(anyio.current_time())["vesc_refused"] is None
    assert r.exit_code == 0
    refused = events(logs, "vesc.serial.firmware_refused")
    assert len(refused) == 1, refused  # once, not once per handshake
    assert "5.01" in refused[0]["error"]
    assert not events(logs, "runtime.crashed")
