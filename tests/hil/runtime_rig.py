"""A test rig for the runtime: the simulated devices on real transports, and a fake systemd.

- the VESC: :class:`SimVesc` on a pty (``SimVescPty``, linked where the config says), with
  every command it applies recorded with the process-clock time it was read;
- the joystick: a ``ScriptedJoystick`` writing ``js_event`` bytes into a FIFO;
- the LIDAR: a VLP-16 model standing still in a world, its packets sent over UDP in real
  time by its own process (``tests/hil/lidar_process.py``, with a sensor clock of its own,
  as a real sensor has), which the rig can silence and resume;
- systemd: :class:`NotifySocket`, a bound ``AF_UNIX``/``SOCK_DGRAM`` socket (a path or an
  abstract ``@name``) that records every datagram with its arrival time.

The car does not move (no physics task): the tests need scans and commands, not motion,
and leaving the vehicle out keeps the CPU free for the runtime under test.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import anyio
from anyio.abc import Process, TaskGroup
from anyio.streams.buffered import BufferedByteReceiveStream

from drivers.sim.joystick import ScriptedJoystick
from drivers.sim.vesc import SimVesc, SimVescPty
from firmware_host.config import Config, default_sim_config, replace
from firmware_host.control_stack import conversion
from firmware_host.sim_session import (
    free_udp_port,
    raise_car_priority,
    sim_config,
    wait_for,
)

REPO = Path(__file__).resolve().parents[2]

__all__ = [
    "Applied",
    "NotifySocket",
    "Rig",
    "percentile_ms",
    "rig_config",
    "wait_for",
]


@dataclass(frozen=True)
class Applied:
    """One command the simulated VESC applied (SET_RPM, SET_CURRENT_BRAKE, ...)."""

    t: float
    mode: str
    erpm: float
    brake_current: float
    servo: float

    @property
    def is_zero(self) -> bool:
        """A stop: SET_RPM 0 or a brake current (the two ``vesc.stop_mode`` choices)."""
        return (self.mode == "rpm" and self.erpm == 0.0) or self.mode == "brake"


def rig_config(tmp_path: Path, port: int, **sections: dict[str, Any]) -> Config:
    """The shipped sim config on loopback ``port``, the pty and FIFO in ``tmp_path``."""
    cfg = sim_config(default_sim_config(), tmp_path, port)
    base: dict[str, dict[str, Any]] = {
        # Short hold and summary interval: the tests need DRIVE and health lines quickly.
        "safety": {"hold_time": 0.1},
        "logging": {"summary_interval": 0.2},
    }
    for name, values in sections.items():
        base.setdefault(name, {}).update(values)
    return replace(cfg, **base)


class Rig:
    """The simulated VESC, joystick and LIDAR for one runtime under test."""

    def __init__(
        self,
        tmp_path: Path,
        *,
        script: str = "0.3 hold RB",
        world: str = "long_corridor",
        with_lidar: bool = True,
        **sections: dict[str, Any],
    ) -> None:
        self.tmp_path = tmp_path
        self.port = free_udp_port()
        self.cfg = rig_config(tmp_path, self.port, **sections)
        self.applied: list[Applied] = []
        self.vesc = SimVesc(
            controller_id=self.cfg.vesc.controller_id,
            conversion=conversion(self.cfg),
            on_command=self._on_command,
        )
        self.pty = SimVescPty(self.vesc, link=self.cfg.vesc.port)
        self.pad = ScriptedJoystick(self.cfg.joystick.device, script)
        self.with_lidar = with_lidar
        self.world = world
        self._lidar: Process | None = None
        self._lidar_out: BufferedByteReceiveStream | None = None
        self._lidar_log: BinaryIO | None = None
        self._tg: TaskGroup | None = None

    def _on_command(self, core: SimVesc, now: float) -> None:
        self.applied.append(
            Applied(now, core.mode, core.commanded_erpm, core.brake_current, core.servo)
        )

    # ------------------------------------------------------------------ queries

    def driving(self) -> bool:
        """The latest command drives the motor forward."""
        return bool(self.applied) and self.applied[-1].mode == "rpm" and self.applied[-1].erpm > 0

    def applied_since(self, t: float) -> list[Applied]:
        """Commands the VESC applied at or after ``t``."""
        return [a for a in self.applied if a.t >= t]

    async def settle(self, quiet: float = 0.1, limit: float = 1.0) -> None:
        """Let the simulated VESC read what the runtime already wrote to the pty.

        A runtime that exits right after its last write (the stop's zero) leaves those
        bytes in the pty; tearing the device down at once would lose them on a busy
        machine. Returns once no command arrived for ``quiet`` s (at most ``limit`` s).
        """
        with anyio.move_on_after(limit):
            seen = -1
            while len(self.applied) != seen:
                seen = len(self.applied)
                await anyio.sleep(quiet)

    # ------------------------------------------------------------------ the LIDAR

    async def _open_lidar(self) -> None:
        """Start the sensor's process (``tests/hil/lidar_process.py``); it sends at once."""
        lid = self.cfg.lidar
        self._lidar_log = (self.tmp_path / "lidar.log").open("wb")
        proc = await anyio.open_process(
            [
                sys.executable,
                "-m",
                "tests.hil.lidar_process",
                "--port",
                str(self.port),
                "--world",
                self.world,
                "--mount",
                f"{lid.mount_x},{lid.mount_y},{lid.mount_z},{lid.mount_yaw_deg}",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._lidar_log,
            cwd=REPO,
            start_new_session=True,
        )
        # It stands for hardware, which keeps its rate however busy the computer is.
        raise_car_priority(proc.pid)
        assert proc.stdout is not None
        self._lidar, self._lidar_out = proc, BufferedByteReceiveStream(proc.stdout)

    async def _tell_lidar(self, command: str) -> float:
        """Send ``command``; the process answers with the time it took effect."""
        assert self._lidar is not None and self._lidar.stdin is not None
        assert self._lidar_out is not None
        await self._lidar.stdin.send(f"{command}\n".encode())
        with anyio.fail_after(10):
            while True:
                line = (await self._lidar_out.receive_until(b"\n", 4096)).decode()
                word, _, t = line.partition(" ")
                if word in ("paused", "resumed"):
                    return float(t)

    async def start_lidar(self) -> float:
        """Resume streaming (the sensor clock ran on: the silent gap is skipped); its time."""
        return await self._tell_lidar("resume")

    async def stop_lidar(self) -> float:
        """Silence the LIDAR; returns the time after which no packet is sent."""
        return await self._tell_lidar("pause")

    async def _close_lidar(self) -> None:
        proc, self._lidar = self._lidar, None
        if proc is None:
            return
        with anyio.CancelScope(shield=True):
            if proc.stdin is not None:
                await proc.stdin.aclose()  # end of input: it exits
            with anyio.move_on_after(5):
                await proc.wait()
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
        if self._lidar_log is not None:
            self._lidar_log.close()

    # ------------------------------------------------------------------ lifetime

    @asynccontextmanager
    async def running(self) -> AsyncIterator[Rig]:
        """Serve the devices until the block ends."""
        self.pty.open()
        try:
            async with anyio.create_task_group() as tg:
                self._tg = tg
                tg.start_soon(self.pty.run)
                await tg.start(self.pad.run)
                if self.with_lidar:
                    await self._open_lidar()
                try:
                    yield self
                finally:
                    tg.cancel_scope.cancel()
        finally:
            await self._close_lidar()
        self.pty.unplug()


# --------------------------------------------------------------------------- systemd


@dataclass
class NotifySocket:
    """A fake systemd notify socket: ``address`` is a path or ``@name`` (abstract)."""

    address: str
    messages: list[tuple[float, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        self.sock.bind(target)
        self.sock.setblocking(False)

    @classmethod
    def abstract(cls) -> NotifySocket:
        """A socket in the abstract namespace, unique to this process and test."""
        return cls(f"@racecar-test-{os.getpid()}-{os.urandom(4).hex()}")

    def close(self) -> None:
        """Close (and unlink a path socket)."""
        self.sock.close()
        if not self.address.startswith("@"):
            Path(self.address).unlink(missing_ok=True)

    async def run(self) -> None:
        """Record datagrams until cancelled."""
        while True:
            await anyio.wait_readable(self.sock)
            while True:
                try:
                    data = self.sock.recv(4096)
                except BlockingIOError:
                    break
                self.messages.append((anyio.current_time(), data.decode()))

    def mark(self, text: str) -> None:
        """Put a marker into the stream, in order with what the runtime sends."""
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
            s.sendto(text.encode(), target)

    def texts(self) -> list[str]:
        """The messages, in arrival order."""
        return [m for _, m in self.messages]

    def times(self, text: str) -> list[float]:
        """Arrival times of every message equal to ``text``."""
        return [t for t, m in self.messages if m == text]


def percentile_ms(values: list[float], q: float) -> float:
    """A percentile in ms (for the figures the tests print), nan when empty."""
    if not values:
        return math.nan
    v = sorted(values)
    return 1e3 * v[min(len(v) - 1, round(q / 100 * (len(v) - 1)))]
