"""The control cycle: packets in, the numbered steps and the outputs out, once.

:class:`ControlCycle` owns one turn of the car's control, whoever drives it: the
assembler fed with packets, which controller a scan goes to (the follower's sector,
safety's cone, or both for a whole rotation), the follower step, the safety step with
the measured speed the VESC's telemetry gives (and whether it is fresh), the
fixed-rate tick, teleop's actions on the arbiter, and the output with its step
number. Three edges drive it and differ only in time and devices:

- the runtime (``firmware_host/runtime.py``): real time, the scans on one-slot
  queues to their tasks, the outputs written to the VESC under a lock;
- :class:`ImmediateEdge`: a simulated clock where each scan is handled the moment
  it completes and each output is written at once (the lockstep scenarios and
  replay on packets alone);
- replay of a recorded run (``firmware_host/recording/replay.py``): the recorded
  steps, in their recorded order, with their recorded step numbers.

The cycle reads no clock (every method takes ``now``) and does no I/O. What it does
goes to its listeners (python-can's ``Listener`` shape: the bus knows nothing of
loggers): the recording and the live view, the latency histograms, replay's result.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import anyio

from control.follower import WallFollower
from control.messages import Drive, LaserScan
from control.safety import SafetyStatus
from drivers.joystick import JoystickState
from drivers.vesc.ackermann import VescCommand
from drivers.vesc.transport import Telemetry
from firmware_host.arbiter import NAVIGATION, TELEOP, ArbiterOutput, Transition
from firmware_host.config import Config
from firmware_host.control_stack import FOLLOWER_SECTOR, SAFETY_SECTOR, ControlStack
from firmware_host.steps import (
    BatchStep,
    CheckStep,
    ConeStep,
    EstopStep,
    GateStep,
    OutputStep,
    SideStep,
    Step,
    SubmitStep,
    TickStep,
)
from firmware_host.wiring import make_assembler


@dataclass(frozen=True, slots=True)
class MeasuredSpeed:
    """The speed the VESC measured (m/s; NaN: none yet) and whether it is fresh."""

    speed: float
    fresh: bool


NO_SPEED = MeasuredSpeed(math.nan, False)


@dataclass(frozen=True, slots=True)
class PendingOutput:
    """An output computed and numbered, on its way to the VESC (see :meth:`ControlCycle.sent`)."""

    op: int
    t: float
    output: ArbiterOutput
    command: VescCommand
    cause: str | None
    scan: LaserScan | None
    seq: int | None


class CycleListener:
    """What a listener on the cycle may override; every method does nothing here.

    The calls come from the control path, in its order: a listener that does real work
    (disk, network) queues it and does it in :meth:`run`, which the runtime starts as a
    task; :meth:`stop` is called on every exit path, after the last step.
    """

    def on_packets(self, payloads: Sequence[bytes], times: Sequence[float]) -> None:
        """Raw LIDAR payloads, before they are decoded (one call per feed)."""

    def on_scans(self, scans: Sequence[LaserScan]) -> None:
        """The scans the assembler completed (all sectors and whole rotations)."""

    def on_step(self, step: Step) -> None:
        """A numbered step of the cycle (what replay repeats)."""

    def on_follower(self, now: float, drive: Drive | None, follower: WallFollower) -> None:
        """The follower's step: its command (None: no wall estimate) and its state."""

    def on_safety(self, now: float, status: SafetyStatus, scan: LaserScan | None) -> None:
        """Safety's verdict: on a cone scan (``scan``), or at a tick or check (None)."""

    def on_output(self, output: OutputStep, scan: LaserScan | None, written: float | None) -> None:
        """An output and when its frame was written (None: the transport dropped it)."""

    def on_transition(self, transition: Transition) -> None:
        """The arbiter's active input changed (inside the output, before the write)."""

    def on_telemetry(self, now: float, telemetry: Telemetry, speed: float) -> None:
        """A new VESC telemetry sample and the speed it gives (m/s)."""

    def on_joystick(self, now: float, state: JoystickState, gates: dict[str, bool]) -> None:
        """The joystick changed; ``gates``: teleop's and navigation's gates, the e-stop."""

    def on_health(self, now: float, summary: dict[str, object]) -> None:
        """The runtime's once-a-second health summary."""

    async def run(self) -> None:
        """Background work (the runtime runs it as a task); none by default."""

    def stop(self) -> None:
        """Finish queued work; called once, on every exit path."""


class Listeners(CycleListener):
    """The cycle's listeners as one: each call goes to every listener, in order."""

    def __init__(self, listeners: Iterable[CycleListener] = ()) -> None:
        self._all: list[CycleListener] = list(listeners)

    def add(self, listener: CycleListener) -> None:
        """Listen from now on."""
        self._all.append(listener)

    def remove(self, listener: CycleListener) -> None:
        """Stop listening."""
        self._all.remove(listener)

    def on_packets(self, payloads: Sequence[bytes], times: Sequence[float]) -> None:
        for listener in self._all:
            listener.on_packets(payloads, times)

    def on_scans(self, scans: Sequence[LaserScan]) -> None:
        for listener in self._all:
            listener.on_scans(scans)

    def on_step(self, step: Step) -> None:
        for listener in self._all:
            listener.on_step(step)

    def on_follower(self, now: float, drive: Drive | None, follower: WallFollower) -> None:
        for listener in self._all:
            listener.on_follower(now, drive, follower)

    def on_safety(self, now: float, status: SafetyStatus, scan: LaserScan | None) -> None:
        for listener in self._all:
            listener.on_safety(now, status, scan)

    def on_output(self, output: OutputStep, scan: LaserScan | None, written: float | None) -> None:
        for listener in self._all:
            listener.on_output(output, scan, written)

    def on_transition(self, transition: Transition) -> None:
        for listener in self._all:
            listener.on_transition(transition)

    def on_telemetry(self, now: float, telemetry: Telemetry, speed: float) -> None:
        for listener in self._all:
            listener.on_telemetry(now, telemetry, speed)

    def on_joystick(self, now: float, state: JoystickState, gates: dict[str, bool]) -> None:
        for listener in self._all:
            listener.on_joystick(now, state, gates)

    def on_health(self, now: float, summary: dict[str, object]) -> None:
        for listener in self._all:
            listener.on_health(now, summary)

    async def run(self) -> None:
        async with anyio.create_task_group() as tg:
            for listener in self._all:
                tg.start_soon(listener.run)

    def stop(self) -> None:
        for listener in self._all:
            listener.stop()


_TO_FOLLOWER = (FOLLOWER_SECTOR,)
_TO_SAFETY = (SAFETY_SECTOR,)
_TO_BOTH = (FOLLOWER_SECTOR, SAFETY_SECTOR)
_TO_NONE: tuple[str, ...] = ()


class ControlCycle:
    """The one control cycle (see the module docstring).

    Every step method takes ``op``: None numbers the step (the runtime, a simulated
    clock); replay passes the recorded number.
    """

    def __init__(self, cfg: Config, listeners: Iterable[CycleListener] = ()) -> None:
        self.cfg = cfg
        self.listeners = Listeners(listeners)
        self.stack = ControlStack(cfg, on_transition=self.listeners.on_transition)
        self.assembler = make_assembler(cfg, self.stack.sectors)
        self.ops = 0  # the last step number given out
        self.packets = 0  # packets fed to the assembler
        self._rotation = cfg.lidar.trigger == "rotation"
        self._telemetry_stale = cfg.vesc.telemetry_stale
        self._last_telemetry: Telemetry | None = None

    def _op(self, op: int | None) -> int:
        if op is None:
            self.ops += 1
            return self.ops
        self.ops = op
        return op

    # ------------------------------------------------------------------ packets and scans

    def feed(self, payloads: Sequence[bytes], times: Sequence[float]) -> list[LaserScan]:
        """Packets that arrived together, decoded in one call; the scans they complete."""
        n = len(payloads)
        self.listeners.on_packets(payloads, times)
        if n == 1:
            scans = self.assembler.feed(payloads[0], times[0])
        else:
            scans = self.assembler.feed(list(payloads), list(times))
            # Replay feeds these packets together too: a batch is one feed call.
            self.listeners.on_step(BatchStep(t=times[-1], op=self.ops, first=self.packets, count=n))
        self.packets += n
        if scans:
            self.listeners.on_scans(scans)
        return scans

    def poll(self, now: float) -> list[LaserScan]:
        """The scans the assembler closes by timeout at ``now`` (no packet came)."""
        scans = self.assembler.poll(now)
        if scans:
            self.listeners.on_scans(scans)
        return scans

    def route(self, scan: LaserScan) -> tuple[str, ...]:
        """The controllers ``scan`` goes to, in order: the follower, safety, or both."""
        if scan.sector == FOLLOWER_SECTOR:
            return _TO_FOLLOWER
        if scan.sector == SAFETY_SECTOR:
            return _TO_SAFETY
        if scan.sector is None and self._rotation:
            return _TO_BOTH
        return _TO_NONE

    # ------------------------------------------------------------------ the steps

    def side(self, scan: LaserScan, now: float, *, op: int | None = None) -> Drive | None:
        """The follower step; its command, or None (no output due) without a wall estimate."""
        n = self._op(op)
        drive = self.stack.on_side_scan(scan, now)
        listeners = self.listeners
        listeners.on_step(SideStep(t=now, op=n, sector=scan.sector, seq=scan.seq, stamp=scan.stamp))
        listeners.on_follower(now, drive, self.stack.follower)
        return drive

    def measured_speed(self, telemetry: Telemetry | None, now: float) -> MeasuredSpeed:
        """The speed ``telemetry`` gives and whether it arrived within ``vesc.telemetry_stale``."""
        if telemetry is None:
            return NO_SPEED
        return MeasuredSpeed(
            self.stack.conversion.erpm_to_speed(telemetry.erpm),
            now - telemetry.received <= self._telemetry_stale,
        )

    def cone(
        self, scan: LaserScan, now: float, speed: MeasuredSpeed, *, op: int | None = None
    ) -> SafetyStatus:
        """The safety step on the front cone; an output is always due after it."""
        n = self._op(op)
        status = self.stack.on_cone_scan(scan, now, speed.speed, speed.fresh)
        # The speed safety used is an input replay cannot rebuild from the packets.
        self.listeners.on_step(
            ConeStep(
                t=now,
                op=n,
                sector=scan.sector,
                seq=scan.seq,
                stamp=scan.stamp,
                measured_speed=speed.speed,
                speed_fresh=speed.fresh,
            )
        )
        self.listeners.on_safety(now, status, scan)
        return status

    def tick(self, now: float, *, op: int | None = None) -> SafetyStatus:
        """The fixed-rate tick: safety's stale-scan watchdog (after :meth:`poll`)."""
        n = self._op(op)
        status = self.stack.on_tick(now)
        self.listeners.on_step(TickStep(t=now, op=n, packets=self.packets))
        self.listeners.on_safety(now, status, None)
        return status

    def check(self, now: float, *, op: int | None = None) -> SafetyStatus:
        """Safety's stale check before a joystick-driven output.

        A gate that just opened makes navigation live at once: safety's STOP zero must
        outrank it before that output, not at the next scan or tick.
        """
        n = self._op(op)
        status = self.stack.on_tick(now)
        self.listeners.on_step(CheckStep(t=now, op=n))
        self.listeners.on_safety(now, status, None)
        return status

    # ------------------------------------------------------------------ teleop's actions

    def submit(self, name: str, drive: Drive, now: float, *, op: int | None = None) -> None:
        """A teleop command to arbiter input ``name``."""
        n = self._op(op)
        step = SubmitStep(t=now, op=n, input=name, speed=drive.speed, steering=drive.steering)
        self.listeners.on_step(step)
        self.stack.arbiter.submit(name, drive, now)

    def set_gate(
        self, name: str, enabled: bool, now: float, reason: str, *, op: int | None = None
    ) -> None:
        """Open or close the gate of arbiter input ``name``."""
        n = self._op(op)
        self.listeners.on_step(GateStep(t=now, op=n, input=name, enabled=enabled, reason=reason))
        self.stack.arbiter.set_gate(name, enabled, now, reason)

    def set_estop(self, active: bool, now: float, reason: str, *, op: int | None = None) -> None:
        """Latch or release the e-stop."""
        n = self._op(op)
        self.listeners.on_step(EstopStep(t=now, op=n, active=active, reason=reason))
        self.stack.arbiter.set_estop(active, now, reason)

    def joystick(self, now: float, state: JoystickState) -> None:
        """The joystick changed (for the listeners: its state and the gates it left)."""
        arbiter = self.stack.arbiter
        gates = {
            "teleop_gate": arbiter.gate(TELEOP),
            "navigation_gate": arbiter.gate(NAVIGATION),
            "estop": arbiter.estop,
        }
        self.listeners.on_joystick(now, state, gates)

    # ------------------------------------------------------------------ the output

    def output(
        self,
        now: float,
        cause: str | None,
        scan: LaserScan | None = None,
        *,
        op: int | None = None,
        seq: int | None = None,
    ) -> PendingOutput:
        """The arbiter's output at ``now`` and its VESC command, numbered.

        ``cause`` is ``side``, ``cone``, ``tick`` or ``joystick``; ``scan`` the scan
        behind it (its ``seq`` is recorded; replay gives the recorded ``seq`` instead).
        Write ``command`` and then call :meth:`sent`.
        """
        n = self._op(op)
        out, command = self.stack.output(now)
        return PendingOutput(
            n, now, out, command, cause, scan, scan.seq if scan is not None else seq
        )

    def sent(self, pending: PendingOutput, written: float | None, *, held: bool = False) -> None:
        """``pending``'s frame was written at ``written`` (None: the transport dropped it,
        or, ``held``, it was not written because the VESC already had this command).

        Also for a frame not written: the arbiter's limits stage moved on anyway.
        """
        drive = pending.output.drive
        step = OutputStep(
            t=pending.t,
            op=pending.op,
            speed=drive.speed,
            steering=drive.steering,
            active=pending.output.active,
            cause=pending.cause,
            seq=pending.seq,
            sent=written is not None,
            held=held,
        )
        self.listeners.on_output(step, pending.scan, written)

    def telemetry(self, now: float, telemetry: Telemetry | None) -> None:
        """Tell the listeners about a telemetry sample they have not seen."""
        if telemetry is not None and telemetry is not self._last_telemetry:
            self._last_telemetry = telemetry
            speed = self.stack.conversion.erpm_to_speed(telemetry.erpm)
            self.listeners.on_telemetry(now, telemetry, speed)


class ImmediateEdge:
    """The cycle on a simulated clock: each scan handled the moment it completes, each
    output written at once (zero latency).

    ``write(command, now)`` takes each output's VESC command; ``speed(now)`` gives the
    measured speed for a safety step. The lockstep scenarios and replay on packets alone
    drive the cycle through this.
    """

    def __init__(
        self,
        cycle: ControlCycle,
        *,
        write: Callable[[VescCommand, float], None] | None = None,
        speed: Callable[[float], MeasuredSpeed] = lambda _now: NO_SPEED,
    ) -> None:
        self.cycle = cycle
        self._write = write
        self._speed = speed

    def scans(self, scans: Iterable[LaserScan], now: float) -> None:
        """Each scan to its controllers, with an output after each step that makes one."""
        cycle = self.cycle
        for scan in scans:
            for controller in cycle.route(scan):
                if controller == FOLLOWER_SECTOR:
                    if cycle.side(scan, now) is not None:
                        self.output(now, "side", scan)
                else:
                    cycle.cone(scan, now, self._speed(now))
                    self.output(now, "cone", scan)

    def tick(self, now: float) -> None:
        """The output loop's tick: rotation timeouts, the stale-scan watchdog, the re-send."""
        self.scans(self.cycle.poll(now), now)
        self.cycle.tick(now)
        self.output(now, "tick")

    def output(self, now: float, cause: str, scan: LaserScan | None = None) -> None:
        """The output at ``now``, written at once."""
        pending = self.cycle.output(now, cause, scan)
        if self._write is not None:
            self._write(pending.command, now)
        self.cycle.sent(pending, now)
