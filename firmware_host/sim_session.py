"""One simulated-car session: the simulated car in its own process, the runtime beside it.

``racecar sim``, the soak, the bench's latency runs, the HIL scenarios and the HIL tests
all drive the real :class:`~firmware_host.runtime.Runtime` against the simulated car.
They do it here, one way: :func:`simulated_car_session` starts the car (by default
``racecar simcar``, see :func:`simcar_command`) as a child process in its own session,
builds the runtime from a config pointed at the car's transports (:func:`sim_config`:
loopback UDP, the VESC's pty, the joystick FIFO), runs it in this event loop, and on
the way out stops the runtime first (its zero goes out), gives the car a moment to read
it, and stops the car.

The car has its own process because one event loop carrying both the car's 754
packets/s and the runtime falls behind real time on a loaded machine: the sensor's
packets come late and the runtime (correctly) stops the car for stale data, which is a
limit of the rig, not of the runtime. In its own process the car's sensor clock is its
own, as a real car's is. (For the VESC on CAN across the two processes, where there is
no SocketCAN, ``drivers.sim.can_udp`` links them over loopback UDP.)

Sim time is the car's clock: seconds since its ``t0`` on the system-wide monotonic
clock (the runtime's ``anyio.current_time()`` on asyncio), which the car logs with
``sim.car.ready``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import anyio

from firmware_host.child_process import stop_process
from firmware_host.config import Config, replace
from firmware_host.wiring import make_vesc

if TYPE_CHECKING:
    from drivers.velodyne.udp import VelodyneReceiver
    from drivers.vesc.transport import VescTransport
    from firmware_host.control_cycle import CycleListener
    from firmware_host.runtime import Runtime


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free on ``host`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


async def wait_for(
    pred: Callable[[], object], limit: float = 10.0, what: str = "", step: float = 0.005
) -> None:
    """Poll ``pred`` until it is true; ``TimeoutError`` after ``limit`` s.

    For state that has no event to wait on (a counter of the runtime, a device's flag).
    ``limit`` is a generous bound on the whole wait, never a figure under test.
    """
    try:
        with anyio.fail_after(limit):
            while not pred():  # noqa: ASYNC110 - polled state, no event to wait on
                await anyio.sleep(step)
    except TimeoutError:
        raise TimeoutError(f"timed out after {limit:g} s waiting for {what or pred}") from None


def sim_config(
    base: Config,
    out: Path,
    port: int,
    side: str | None = None,
    speed: float | None = None,
    distance: float | None = None,
) -> Config:
    """The runtime's config for a sim run: loopback LIDAR, the pty and FIFO in ``out``."""
    follower: dict[str, Any] = {}
    if side is not None:
        follower["side"] = side
    if speed is not None:
        follower["speed"] = speed
    if distance is not None:
        follower["distance"] = distance
    want = follower.get("speed", base.follower.speed)
    return replace(
        base,
        lidar={"host": "127.0.0.1", "port": port, "sensor_ip": "127.0.0.1"},
        vesc={"transport": "serial", "port": str(out / "vesc")},
        joystick={"device": str(out / "joystick")},
        follower=follower,
        limits={"max_speed": max(base.limits.max_speed, want)},
    )


def simcar_command(
    cfg: Config,
    config_path: Path,
    *,
    world: str = "hallway_loop",
    script: str | None = "0.5 hold RB",
    duration: float | None = None,
    out: Path | None = None,
    seed: int = 1,
    start: tuple[float, float, float] | None = None,
    module: str = "firmware_host",
    extra: Sequence[str] = (),
) -> list[str]:
    """The command line of ``racecar simcar`` on the transports ``cfg`` points at.

    ``config_path`` holds ``cfg`` as TOML (the car reads its mount pose and gains there).
    ``script`` None: the car plays no joystick (the caller writes the FIFO itself).
    ``module``: another entry point with simcar's flags (the bench's instrumented car).
    """
    cmd = [sys.executable, "-m", module]
    if module == "firmware_host":
        cmd.append("simcar")
    cmd += [
        "--world",
        world,
        "--lidar-to",
        f"{cfg.lidar.host}:{cfg.lidar.port}",
        *_vesc_arguments(cfg),
        "--config",
        str(config_path),
        "--seed",
        str(seed),
    ]
    if script is not None:
        cmd += ["--joystick-fifo", cfg.joystick.device, "--script", script]
    if duration is not None:
        cmd += ["--duration", f"{duration:g}"]
    if out is not None:
        cmd += ["--out", str(out)]
    if start is not None:
        cmd += ["--start", ",".join(f"{v:g}" for v in start)]
    return [*cmd, *extra]


def _vesc_arguments(cfg: Config) -> list[str]:
    """The car's side of the VESC link ``cfg`` names: the pty, or the CAN bus."""
    v = cfg.vesc
    if v.transport != "can":
        return ["--vesc-pty", v.port]
    channel = v.can_channel
    from drivers.sim.can_udp import INTERFACE, peer_channel

    if v.can_interface == INTERFACE:
        channel = peer_channel(channel)  # a point-to-point link: the car has the other end
    return ["--vesc-can", channel, "--can-interface", v.can_interface]


def _udp_can_vesc(cfg: Config) -> VescTransport | None:
    """The VESC transport on the car's loopback CAN link, when ``cfg`` names it (else None:
    the runtime builds its own). python-can cannot open that link by name."""
    v = cfg.vesc
    from drivers.sim.can_udp import INTERFACE, UdpCanBus

    if v.transport != "can" or v.can_interface != INTERFACE:
        return None
    return make_vesc(cfg, bus_factory=lambda: UdpCanBus(v.can_channel))


@dataclass(frozen=True)
class CarSummary:
    """What the car reported when it stopped (None where it did not say)."""

    collisions: int | None
    vesc_commands: int | None


class SimulatedCar(Protocol):
    """Where the simulated car runs (:class:`CarProcess`; a test may bring another)."""

    def start(self) -> None: ...

    def running(self) -> bool: ...

    async def stop(self, grace: float) -> None: ...

    def t0(self) -> float | None: ...

    def summary(self) -> CarSummary: ...


#: The simulated car's scheduling: a low real-time priority (``SCHED_RR`` 2), else
#: a nice value of -10, whichever this user may set (both need root or CAP_SYS_NICE; the
#: real-time one also RLIMIT_RTPRIO). The car stands for hardware, whose sensor keeps
#: its rate however busy the car's computer is, so it runs above the runtime
#: (:data:`RUNTIME_RT_PRIORITY`). A nice value is not enough on a machine that other
#: such work shares (other cars at -10): the car then falls seconds behind and the
#: runtime (rightly) stops for its stale packets. The kernel's real-time throttling
#: keeps a runaway car from taking a whole core.
CAR_RT_PRIORITY = 2
CAR_NICE = -10

#: The runtime's scheduling beside the simulated car (``racecar sim``, ``racecar soak``,
#: the HIL and fault tests): real time, below the simulated devices, as the unit runs it
#: on the car (``systemd/racecar.service``: ``CPUSchedulingPolicy=fifo``). The run then
#: shows the runtime as deployed, not how much CPU whatever else runs on the machine
#: leaves it: at the user's priority, a loaded machine starves it past
#: ``safety.stale_age`` and safety (rightly) stops the car for its late scans.
RUNTIME_RT_PRIORITY = CAR_RT_PRIORITY - 1


@contextlib.contextmanager
def runs_as_deployed() -> Iterator[bool]:
    """This thread (and the threads and processes it starts) at ``SCHED_RR``
    :data:`RUNTIME_RT_PRIORITY` for the block, where this user may set it (root,
    CAP_SYS_NICE or RLIMIT_RTPRIO); elsewhere the block runs as before. Yields whether
    the real-time priority was set."""
    if not hasattr(os, "sched_setscheduler"):
        yield False
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(RUNTIME_RT_PRIORITY))
    except OSError:
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, policy, param)


def priority_text(real_time: bool) -> str:
    """What :func:`runs_as_deployed` got, for a run's banner."""
    if real_time:
        return f"SCHED_RR {RUNTIME_RT_PRIORITY}, below the simulated car (as its unit runs it)"
    return "the user's priority (real time refused: a loaded machine may starve it)"


def raise_car_priority(pid: int) -> str:
    """Give process ``pid`` (a simulated device) the car's priority; what it got.

    ``"rr"`` (``SCHED_RR`` at ``CAR_RT_PRIORITY``), ``"nice"`` (``CAR_NICE``) or ``"none"``
    (this user may raise neither). Call it before the process starts its threads: they
    inherit it.
    """
    with contextlib.suppress(OSError, AttributeError):  # no permission; not on Linux
        os.sched_setscheduler(pid, os.SCHED_RR, os.sched_param(CAR_RT_PRIORITY))
        return "rr"
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, pid, CAR_NICE)
        return "nice"
    return "none"


class CarProcess:
    """The simulated car as a child process (``command``), its output in ``log``.

    It gets its own session, so a Ctrl-C to the terminal reaches the runtime only, and
    the runtime's stop comes first; and a higher priority (:func:`raise_car_priority`)
    where this user may give it one. ``t0`` and the summary come from the car's JSON log
    lines (``sim.car.ready``, ``sim.car.stopped``); a car program that logs neither
    (the HIL scenario's car writes ``car.json``) leaves them None.
    """

    def __init__(self, command: Sequence[str], log: Path) -> None:
        self.command = list(command)
        self.log = log
        self.proc: subprocess.Popen[bytes] | None = None
        self._events: dict[str, dict[str, Any]] = {}
        self._read_to = 0

    @property
    def pid(self) -> int:
        """The car process's id."""
        assert self.proc is not None, "the car was not started"
        return self.proc.pid

    def start(self) -> None:
        """Start the process (returns at once)."""
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(
                self.command, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )
        # Before the car's first packet: its threads, started later, inherit it.
        raise_car_priority(self.proc.pid)

    def running(self) -> bool:
        """The process has not exited."""
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        """The exit code once it exited."""
        return self.proc.poll() if self.proc is not None else None

    async def stop(self, grace: float) -> None:
        """SIGTERM, then SIGKILL after ``grace`` s (waited for in a worker thread)."""
        if self.proc is not None:
            await anyio.to_thread.run_sync(stop_process, self.proc, grace)

    def _event(self, name: str) -> dict[str, Any] | None:
        if name not in self._events:
            try:
                with self.log.open("rb") as f:
                    f.seek(self._read_to)
                    data = f.read()
            except OSError:
                return None
            # Only whole lines: the car may be writing the next one.
            end = data.rfind(b"\n") + 1
            self._read_to += end
            for line in data[:end].splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if isinstance(rec, dict) and isinstance(rec.get("event"), str):
                    self._events.setdefault(rec["event"], rec)
        return self._events.get(name)

    def t0(self) -> float | None:
        """The car's sim-time zero on the monotonic clock, once it logged it."""
        ready = self._event("sim.car.ready")
        t0 = ready.get("t0") if ready is not None else None
        return float(t0) if isinstance(t0, (int, float)) else None

    def summary(self) -> CarSummary:
        """Collisions and VESC commands from the car's last log line (after ``stop``)."""
        stopped = self._event("sim.car.stopped")
        if stopped is None:
            return CarSummary(None, None)
        return CarSummary(stopped.get("collisions"), stopped.get("vesc_commands"))


@dataclass(frozen=True)
class Drops:
    """The runtime's drop counters (as in its health summary) and the VESC's reply timeouts."""

    scan_slots: int
    udp_size: int
    udp_source: int
    lost_packets: int
    invalid_packets: int
    commands: int
    vesc_reply_timeouts: int

    def as_dict(self) -> dict[str, int]:
        """Name -> count, in the health summary's order."""
        return dict(self.__dict__)


class SimCarSession:
    """A running session: the runtime (``runtime``) and the simulated car (``car``)."""

    def __init__(self, cfg: Config, runtime: Runtime, car: SimulatedCar) -> None:
        self.cfg = cfg
        self.runtime = runtime
        self.car = car
        #: Set when the runtime's ``run`` returned.
        self.done = anyio.Event()
        self.exit_code: int | None = None

    async def ready(self, limit: float) -> bool:
        """Wait (at most ``limit`` s) until the runtime is up; False if it is not (or exited)."""
        with anyio.move_on_after(limit):
            async with anyio.create_task_group() as tg:

                async def up() -> None:
                    await self.runtime.ready.wait()
                    tg.cancel_scope.cancel()

                async def ended() -> None:
                    await self.done.wait()
                    tg.cancel_scope.cancel()

                tg.start_soon(up)
                tg.start_soon(ended)
        return self.runtime.ready.is_set() and not self.done.is_set()

    def car_running(self) -> bool:
        """The simulated car has not ended."""
        return self.car.running()

    def sim_time(self, t: float | None = None) -> float:
        """Sim time (the car's clock) at process time ``t`` (default now); nan before the car said."""
        t0 = self.car.t0()
        now = anyio.current_time() if t is None else t
        return now - t0 if t0 is not None else math.nan

    def request_stop(self, reason: str) -> None:
        """Ask the runtime to stop cleanly (it sends its zero), as a signal would."""
        self.runtime.request_stop(reason)

    def measured_speed(self) -> float:
        """The VESC's speed from its telemetry (m/s), nan before the first reply."""
        rt = self.runtime
        return rt.cycle.measured_speed(rt.vesc.telemetry, anyio.current_time()).speed

    def drops(self) -> Drops:
        """The drop counters now (without touching the health summary's rate windows)."""
        rt = self.runtime
        rx, asm = rt.receiver, rt.assembler
        return Drops(
            scan_slots=rt.follower_slot.dropped + rt.safety_slot.dropped,
            udp_size=rx.dropped_size,
            udp_source=rx.dropped_source,
            lost_packets=asm.lost_packets,
            invalid_packets=asm.invalid_packets,
            commands=rt.stats.commands_dropped,
            vesc_reply_timeouts=rt.vesc.counters.reply_timeouts,
        )


@asynccontextmanager
async def simulated_car_session(
    cfg: Config,
    car: SimulatedCar,
    *,
    listeners: Sequence[CycleListener] = (),
    on_exit: tuple[Callable[[], object], ...] = (),
    receiver: VelodyneReceiver | None = None,
    startup_timeout: float = 20.0,
    stop_timeout: float = 5.0,
    settle: float = 0.2,
    car_stop_timeout: float = 10.0,
) -> AsyncIterator[SimCarSession]:
    """Start ``car``, then the runtime on ``cfg``; on exit stop the runtime, then the car.

    The runtime runs in a task of this event loop from the start; the block decides
    when the run is over (``session.done`` is set if the runtime ended by itself).
    On the way out the runtime gets ``stop_timeout`` s for its clean stop, the car
    ``settle`` s to read the runtime's last zero, then ``car_stop_timeout`` s to exit.
    """
    from firmware_host.runtime import Runtime

    car.start()
    try:
        runtime = Runtime(
            cfg,
            vesc=_udp_can_vesc(cfg),
            receiver=receiver,
            listeners=listeners,
            on_exit=on_exit,
            startup_timeout=startup_timeout,
        )
        session = SimCarSession(cfg, runtime, car)
        async with anyio.create_task_group() as tg:

            async def drive() -> None:
                session.exit_code = await runtime.run()
                session.done.set()

            tg.start_soon(drive)
            try:
                yield session
            finally:
                if not session.done.is_set():
                    runtime.request_stop("session over")
                    with anyio.move_on_after(stop_timeout, shield=True):
                        await session.done.wait()
                tg.cancel_scope.cancel()
        with anyio.CancelScope(shield=True):
            await anyio.sleep(settle)
    finally:
        with anyio.CancelScope(shield=True):
            await car.stop(car_stop_timeout)
