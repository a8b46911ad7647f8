"""The runtime: one anyio task graph that drives the car's control cycle on real time.

What a scan, a tick or a joystick action does is the
:class:`~firmware_host.control_cycle.ControlCycle`'s (the same cycle replay and the
lockstep scenarios drive); this module keeps what only a real run has: the tasks that
feed it, the send path to the VESC, and supervision (health, systemd, signals, the
zero on every exit). Recording, the live view and the latency histograms are the
cycle's listeners; the runtime starts their tasks and stops them, and knows no more.

Tasks, in one task group (the VESC transport's I/O loop runs in an outer group
so it outlives the control tasks and can carry the final zero):

- ``lidar``: UDP datagrams -> rotation and sector assembly -> the newest
  follower-sector scan and safety-cone scan, each on a one-slot memory stream
  where the newest scan wins and a replaced one is counted as dropped;
- ``follower``: side sector -> wall fit and PD -> ``navigation`` input;
- ``safety``: front cone and the follower's wall line -> DRIVE/STOP ->
  ``safety`` input;
- ``teleop``: the joystick's dead-man gates, e-stop and 50 Hz teleop repeat;
- ``output``: a deadline-scheduled loop (``arbiter.rate_hz``) that runs the
  LIDAR watchdog, closes timed-out rotations, re-sends the current output,
  expires stale inputs and sends an explicit zero when nothing is live;
- ``health``: the once-a-second summary line and systemd ``STATUS=``;
- ``watchdog``: ``WATCHDOG=1`` every ``WATCHDOG_USEC/2``, only while the
  output loop has ticked recently;
- ``signals``: SIGTERM, SIGINT, SIGHUP and every other signal that would end the
  process (``STOP_SIGNALS``) -> ``STOPPING=1`` and a clean stop.

The command path is event-driven: a controller's new command is written to
the VESC by the controller's own task, at once; the output loop only keeps it
alive. Every exit path (a task raising, a signal, a device failing at start)
ends with a zero command sent under a shielded cancel scope, then the listeners
are stopped (the recording's last steps) and the logs flushed.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import math
import signal
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import anyio
import structlog
from anyio.abc import TaskStatus
from anyio.streams.memory import MemoryObjectReceiveStream, MemoryObjectSendStream

from control.messages import LaserScan
from drivers.joystick import JoystickDevice
from drivers.velodyne.udp import VelodyneReceiver
from drivers.vesc.ackermann import VescCommand
from drivers.vesc.transport import VescTransport
from firmware_host.config import Config
from firmware_host.control_cycle import ControlCycle, CycleListener
from firmware_host.control_stack import FOLLOWER_SECTOR, SAFETY_SECTOR
from firmware_host.estop_store import EstopStore
from firmware_host.logs import flush_logs
from firmware_host.rate_loop import FixedRateLoop
from firmware_host.sdnotify import SdNotifier, watchdog_interval
from firmware_host.stats import Histogram, RateMeter
from firmware_host.steps import OutputStep
from firmware_host.teleop import TeleopStats, run_teleop
from firmware_host.wiring import make_joystick, make_receiver, make_vesc

log = structlog.get_logger(__name__)

# Exit codes: 0 clean stop (signal), 1 a fault (task crash, device failure).
EXIT_OK = 0
EXIT_FAULT = 1

#: Signals whose default action ends the process: each stops the runtime cleanly, so the
#: zero goes out first. SIGHUP comes from a closed terminal or a dropped ssh session.
#: SIGPIPE is not here: Python ignores it (a write to a closed pipe raises instead, and a
#: failed log write must not stop the car). SIGABRT is the systemd watchdog's (it dumps
#: the stuck stack) and SIGKILL cannot be caught; the VESC's own timeout covers those.
STOP_SIGNALS: tuple[signal.Signals, ...] = (
    signal.SIGTERM,
    signal.SIGINT,
    signal.SIGHUP,
    signal.SIGQUIT,
    signal.SIGUSR1,
    signal.SIGUSR2,
    signal.SIGALRM,
    signal.SIGXCPU,
)


#: s: the LIDAR task is awake this long before a packet may complete a scan (the rotor
#: speed's estimate, the event loop's timer and scheduling jitter).
LIDAR_WAKE_MARGIN = 0.002
#: s: a shorter sleep saves less than the wake-up costs.
LIDAR_MIN_SLEEP = 0.002
#: s: the longest the LIDAR task leaves datagrams in the socket.
LIDAR_MAX_SLEEP = 0.05


class DeviceError(RuntimeError):
    """A device could not be opened; the message says which, where and what to check."""


def _warn_on_vesc_timeout(timeout: float) -> None:
    """The VESC's own timeout is the last line when this process stalls: say if it is long."""
    if timeout == 0.0 or timeout > 0.5:
        log.warning(
            "vesc.firmware_timeout_long",
            vesc_timeout_assumed_s=timeout,
            meaning=(
                "a stalled runtime leaves the last command in force this long"
                if timeout
                else "disabled: a stalled runtime leaves the last command in force for good"
            ),
            hint="set it to 0.2 s in VESC Tool (App Settings, General, Timeout) and "
            "vesc.firmware_timeout to match; see docs/install.md",
        )


class LatestSlot:
    """A one-slot memory stream where the newest item wins; replaced items are counted."""

    def __init__(self, name: str) -> None:
        self.name = name
        send, recv = anyio.create_memory_object_stream[LaserScan](1)
        self._send: MemoryObjectSendStream[LaserScan] = send
        self.receive: MemoryObjectReceiveStream[LaserScan] = recv
        # The producer keeps its own receive handle so it can discard the stale item.
        self._drain: MemoryObjectReceiveStream[LaserScan] = recv.clone()
        self.dropped = 0
        self.published = 0

    def publish(self, item: LaserScan) -> None:
        """Offer ``item``; never blocks."""
        try:
            self._send.send_nowait(item)
        except anyio.WouldBlock:
            try:
                self._drain.receive_nowait()
                self.dropped += 1
            except anyio.WouldBlock:
                pass
            self._send.send_nowait(item)
        self.published += 1


class ResendPolicy:
    """Which outputs go on the wire: fewer writes, the same commands on the VESC.

    A command goes out when it differs from the last one written, when it is a stop
    (every stop is written: a lost or corrupted stop frame is repeated at the next tick,
    as before), when ``interval`` has passed since the last write (the VESC's own timeout
    stays fed), and after the transport reconnected or dropped a write (the VESC's state
    is then unknown). Otherwise it is held: the VESC already runs it.
    """

    def __init__(self, interval: float) -> None:
        self.interval = interval
        self.held = 0
        self._last: VescCommand | None = None
        self._last_time = -math.inf
        self._reconnects = -1

    def due(self, command: VescCommand, now: float, reconnects: int) -> bool:
        """Whether ``command`` must be written at ``now``."""
        if (
            command.is_stop
            or command != self._last
            or reconnects != self._reconnects
            or now - self._last_time >= self.interval
        ):
            return True
        self.held += 1
        return False

    def wrote(self, command: VescCommand, written: float | None, reconnects: int) -> None:
        """The outcome of a write: ``written`` is its time, None when it was dropped."""
        if written is None:
            self._last = None  # the VESC may not have it: the next output goes out
            return
        self._last = command
        self._last_time = written
        self._reconnects = reconnects


class GcPacer:
    """The garbage collector run between control events, never inside one.

    :meth:`start` (once the runtime is ready) collects, freezes what start-up allocated
    (configuration, tables, modules: it lives as long as the process, and the collector
    no longer walks it) and turns automatic collection off. :meth:`step`, which the
    output loop calls right after its write, runs the generation CPython would have run
    by now, by the same allocation thresholds, so no collection lands between a scan's
    last packet and its command. :meth:`stop` undoes it all.
    """

    def __init__(self) -> None:
        self.collections = [0, 0, 0]
        self.pause = Histogram()  # s per collection
        self._active = False
        self._was_enabled = True

    def start(self) -> None:
        """Collect, freeze the survivors, and take collection off the allocator."""
        if self._active:
            return
        gc.collect()
        gc.freeze()
        self._was_enabled = gc.isenabled()
        gc.disable()
        self._active = True

    def step(self) -> None:
        """Collect the youngest generations that are due (no-op when none is)."""
        if not self._active:
            return
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = gc.get_threshold()
        if c0 < t0:
            return
        generation = (2 if c2 >= t2 else 1) if c1 >= t1 else 0
        t = time.perf_counter()
        gc.collect(generation)
        self.pause.add(time.perf_counter() - t)
        self.collections[generation] += 1

    def stop(self) -> None:
        """Automatic collection as it was, the frozen objects collectable again."""
        if not self._active:
            return
        self._active = False
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()


@dataclass
class RuntimeStats(CycleListener):
    """What the health summary reports; the latency figures listen to the cycle's outputs."""

    latency: Histogram = field(default_factory=Histogram)  # scan's last packet -> frame written
    data_age: Histogram = field(default_factory=Histogram)  # oldest point used -> frame written
    frames: RateMeter = field(default_factory=RateMeter)
    packets: RateMeter = field(default_factory=RateMeter)
    follower_scans: RateMeter = field(default_factory=RateMeter)
    safety_scans: RateMeter = field(default_factory=RateMeter)
    commands_dropped: int = 0
    lidar_stale: int = 0
    lidar_sleeps: int = 0  # the LIDAR task slept until a packet could complete a scan
    lidar_late_wakes: int = 0  # ... and a scan completed in the backlog it woke to

    def on_output(self, output: OutputStep, scan: LaserScan | None, written: float | None) -> None:
        if written is None:
            if not output.held:
                self.commands_dropped += 1
            return
        self.frames.tick()
        if scan is not None:
            self.latency.add(written - scan.received)
            self.data_age.add(written - scan.oldest)


class Runtime:
    """The car's process. ``await Runtime(cfg).run()`` returns the exit code.

    The devices default to the ones ``cfg`` names; tests and the simulator may
    inject their own (any ``VescTransport``, a ``JoystickDevice``, a bound
    ``VelodyneReceiver``).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        vesc: VescTransport | None = None,
        joystick: JoystickDevice | None = None,
        receiver: VelodyneReceiver | None = None,
        notifier: SdNotifier | None = None,
        listeners: Sequence[CycleListener] = (),
        on_exit: tuple[Callable[[], object], ...] = (),
        startup_timeout: float = 5.0,
    ) -> None:
        self.cfg = cfg
        self.stats = RuntimeStats()
        self.cycle = ControlCycle(cfg, (self.stats, *listeners))
        self.stack = self.cycle.stack
        self.assembler = self.cycle.assembler
        self.vesc = vesc if vesc is not None else make_vesc(cfg)
        self.joystick = joystick if joystick is not None else make_joystick(cfg)
        self.receiver = receiver if receiver is not None else make_receiver(cfg)
        self.notifier = notifier if notifier is not None else SdNotifier()
        self._on_exit = on_exit
        self.startup_timeout = startup_timeout
        self.teleop_stats = TeleopStats()
        self.estop_store = EstopStore.from_settings(cfg.joystick.state_directory)
        self.output_loop = FixedRateLoop("output", cfg.arbiter.rate_hz)
        self._follower_slot = LatestSlot(FOLLOWER_SECTOR)
        self._safety_slot = LatestSlot(SAFETY_SECTOR)
        self._slots = {FOLLOWER_SECTOR: self._follower_slot, SAFETY_SECTOR: self._safety_slot}
        # fast_acquire: an uncontended acquire does not yield to the event loop, so a
        # command is not held back behind whatever else is ready (the next LIDAR batch).
        self._send_lock = anyio.Lock(fast_acquire=True)
        self.resend = ResendPolicy(cfg.vesc.resend_interval)
        self.gc = GcPacer()
        self._stop_reason: str | None = None
        self.exit_code: int | None = None
        self.ready = anyio.Event()
        self._cancel: anyio.CancelScope | None = None
        self._vesc_waited = False  # the start-up wait for the VESC is over

    @property
    def follower_slot(self) -> LatestSlot:
        """The one-slot stream of side-sector scans the follower task consumes."""
        return self._follower_slot

    @property
    def safety_slot(self) -> LatestSlot:
        """The one-slot stream of cone scans the safety task consumes."""
        return self._safety_slot

    # ------------------------------------------------------------------ the send path

    async def send_output(
        self, now: float, scan: LaserScan | None = None, *, cause: str | None = None
    ) -> None:
        """Compute the arbiter's output at ``now`` and write it to the VESC.

        ``scan`` is the scan that caused it, for the latency histograms. The
        lock keeps outputs in order: a later decision never goes out before an
        earlier one. ``cause`` (``side``, ``cone``, ``tick``, ``joystick``) goes
        to the cycle's listeners with the output.
        """
        async with self._send_lock:
            pending = self.cycle.output(now, cause, scan)
            command, vesc = pending.command, self.vesc
            reconnects = vesc.counters.reconnects
            if not self.resend.due(command, now, reconnects):
                self.cycle.sent(pending, None, held=True)
                return
            written = await vesc.send(command)
            self.resend.wrote(command, written, reconnects)
        # (A write cancelled at shutdown loses this output; no later one exists.)
        self.cycle.sent(pending, written)

    async def send_zero(self, reason: str) -> None:
        """Send the stop command, shielded from cancellation and bounded in time."""
        command: VescCommand = self.stack.zero_command()
        written: float | None = None
        # A start-up failure elsewhere (the LIDAR port) can come before the start-up wait
        # for the VESC's handshake: then wait for it (up to the start-up bound), so the
        # zero still goes out. Otherwise 0.5 s, so a stop stays fast.
        first_connect = not self._vesc_waited and not self.vesc.connected
        bound = min(self.startup_timeout, 3.0) if first_connect else 0.5
        with anyio.CancelScope(shield=True), anyio.move_on_after(bound) as scope:
            await self.vesc.wait_connected()
            async with self._send_lock:
                written = await self.vesc.send(command)
                self.resend.wrote(command, written, self.vesc.counters.reconnects)
        log.warning(
            "runtime.zero_sent"
            if not scope.cancelled_caught and written is not None
            else "runtime.zero_not_sent",
            reason=reason,
            connected=self.vesc.connected,
        )

    # ------------------------------------------------------------------ tasks

    def _route(self, scans: list[LaserScan]) -> None:
        for scan in scans:
            for controller in self.cycle.route(scan):
                self._slots[controller].publish(scan)

    async def _lidar_task(self) -> None:
        receiver, cycle, assembler, stats = self.receiver, self.cycle, self.assembler, self.stats
        # A backlog older than this is never left in the socket: the output loop's
        # timeouts (assembler.poll) must see the packets that came.
        longest = min(LIDAR_MAX_SLEEP, 0.25 * assembler.timeout)
        slept = False
        while True:
            # Whatever is queued is decoded in one vectorised pass; a lone packet is not held.
            batch = await receiver.receive_batch(64)
            stats.packets.tick(len(batch))
            scans = cycle.feed([p for p, _ in batch], [t for _, t in batch])
            if slept and scans:
                stats.lidar_late_wakes += 1  # the completing packet waited in the socket
            self._route(scans)
            if slept:
                # The backlog's work now, not in the feed of the packet that completes a scan.
                assembler.flush()
            # Until a packet may complete a scan, the ones that come complete nothing:
            # sleep and read them in one batch (one wake-up instead of one per datagram),
            # awake LIDAR_WAKE_MARGIN before the first that may, so it is read on arrival.
            due = assembler.quiet_until()
            slept = False
            if due is not None:
                delay = min(due - LIDAR_WAKE_MARGIN - anyio.current_time(), longest)
                if delay >= LIDAR_MIN_SLEEP:
                    stats.lidar_sleeps += 1
                    slept = True
                    await anyio.sleep(delay)

    async def _follower_task(self) -> None:
        async for scan in self._follower_slot.receive:
            now = anyio.current_time()
            self.stats.follower_scans.tick()
            if self.cycle.side(scan, now) is not None:
                await self.send_output(now, scan, cause="side")

    async def _safety_task(self) -> None:
        async for scan in self._safety_slot.receive:
            now = anyio.current_time()
            self.stats.safety_scans.tick()
            before = self.stack.safety.state
            speed = self.cycle.measured_speed(self.vesc.telemetry, now)
            status = self.cycle.cone(scan, now, speed)
            if status.state is not before:
                log.info(
                    "safety.state",
                    state=status.state.value,
                    reason=status.reason.value,
                    closest=status.closest_range,
                    speed=round(status.speed, 3),
                    speed_cap=round(status.speed_cap, 3)
                    if math.isfinite(status.speed_cap)
                    else None,
                )
            await self.send_output(now, scan, cause="cone")

    async def _output_tick(self, now: float) -> None:
        self._route(self.cycle.poll(now))
        before = self.stack.safety.state
        status = self.cycle.tick(now)
        if status.state is not before:
            self.stats.lidar_stale += 1
            log.warning("safety.state", state=status.state.value, reason=status.reason.value)
        await self.send_output(now, cause="tick")
        self.cycle.telemetry(now, self.vesc.telemetry)
        self.gc.step()  # after the write: the next scan is tens of ms away

    async def _teleop_task(
        self, *, task_status: TaskStatus[None] = anyio.TASK_STATUS_IGNORED
    ) -> None:
        pushes = anyio.Event()
        pending = [False]

        def on_change(now: float) -> None:
            # A gate or e-stop change goes out at once, not at the next output tick.
            pending[0] = True
            pushes.set()
            self.cycle.joystick(now, self.joystick.state)

        async def pusher() -> None:
            nonlocal pushes
            while True:
                await pushes.wait()
                pushes = anyio.Event()
                if pending[0]:
                    pending[0] = False
                    now = anyio.current_time()
                    self.cycle.check(now)
                    await self.send_output(now, cause="joystick")

        async with anyio.create_task_group() as tg:
            tg.start_soon(pusher)
            await tg.start(self.joystick.run)
            self.cycle.joystick(anyio.current_time(), self.joystick.state)  # the state at start
            await tg.start(
                functools.partial(
                    run_teleop,
                    self.joystick,
                    self.cycle,
                    self.cfg.joystick,
                    on_change=on_change,
                    stats=self.teleop_stats,
                    store=self.estop_store,
                )
            )
            task_status.started()

    async def _health_task(self) -> None:
        interval = self.cfg.logging.summary_interval
        while True:
            await anyio.sleep(interval)
            summary = self.summary(anyio.current_time())
            log.info("health", **summary)
            self.notifier.status(self.status_line(summary))
            self.cycle.listeners.on_health(anyio.current_time(), summary)

    def healthy(self, now: float) -> bool:
        """The control path is alive: the output loop ticked within a few periods."""
        last = self.output_loop.last_tick
        return last is not None and now - last <= max(5 * self.output_loop.period, 0.1)

    async def _watchdog_task(self, interval: float) -> None:
        while True:
            await anyio.sleep(interval)
            if self.healthy(anyio.current_time()):
                self.notifier.watchdog()
            else:
                log.error("watchdog.withheld", reason="output loop stalled")

    async def _signal_task(self, scope: anyio.CancelScope) -> None:
        with anyio.open_signal_receiver(*STOP_SIGNALS) as signals:
            async for signum in signals:
                self._stop_reason = signal.Signals(signum).name
                self.notifier.stopping()
                log.info("runtime.stopping", signal=self._stop_reason)
                scope.cancel()
                return

    # ------------------------------------------------------------------ summary

    def summary(self, now: float) -> dict[str, Any]:
        """The per-second health figures."""
        s = self.stats
        lat = s.latency.window_ms()  # this interval's commands, not the whole run
        asm = self.assembler
        rx = self.receiver
        return {
            "packets_hz": round(s.packets.take(now), 1),
            "follower_hz": round(s.follower_scans.take(now), 1),
            "safety_hz": round(s.safety_scans.take(now), 1),
            "frames_hz": round(s.frames.take(now), 1),
            "latency_p50_ms": lat["p50"],
            "latency_p99_ms": lat["p99"],
            "data_age_p50_ms": s.data_age.window_ms()["p50"],
            "drops": {
                "scan_slots": self._follower_slot.dropped + self._safety_slot.dropped,
                "udp_size": rx.dropped_size,
                "udp_source": rx.dropped_source,
                "udp_second_sender": rx.dropped_second_source,
                "second_stream": asm.second_stream_packets,
                "lost_packets": asm.lost_packets,
                "invalid_packets": asm.invalid_packets,
                "uncovered_scans": asm.uncovered_scans,
                "commands": s.commands_dropped,
            },
            "overruns": self.output_loop.overruns,
            "lidar_wakes": {"sleeps": s.lidar_sleeps, "late": s.lidar_late_wakes},
            "commands_held": self.resend.held,
            "gc": {
                "collections": list(self.gc.collections),
                "max_ms": self.gc.pause.window_ms()["max"],
            },
            "active": self.stack.arbiter.active,
            "safety": self.stack.safety.state.value,
            "safety_reason": self.stack.safety.status.reason.value,
            "joystick": self.joystick.state.connected,
            "vesc": self.vesc.connected,
            "vesc_refused": self.vesc.refused,
            "no_estimate": self.stack.follower.no_estimate,
        }

    @staticmethod
    def status_line(summary: dict[str, Any]) -> str:
        """A short line for ``systemctl status``."""
        return (
            f"active={summary['active']} safety={summary['safety']} "
            f"lidar={summary['packets_hz']}pkt/s p99={summary['latency_p99_ms']}ms "
            f"vesc={'up' if summary['vesc'] else 'down'} joy={'up' if summary['joystick'] else 'down'}"
        )

    # ------------------------------------------------------------------ lifetime

    async def _open_devices(self) -> None:
        c = self.cfg
        try:
            await self.receiver.open()
        except OSError as exc:
            raise DeviceError(
                f"LIDAR: cannot bind UDP {c.lidar.host}:{c.lidar.port}: {exc.strerror or exc}. "
                "Check that no other racecar (or ROS velodyne driver) is running and that "
                "lidar.host is an address of this computer."
            ) from exc
        with anyio.move_on_after(self.startup_timeout):
            await self.vesc.wait_connected()
        self._vesc_waited = True
        if not self.vesc.connected:
            where = (
                f"serial port {c.vesc.port}"
                if c.vesc.transport == "serial"
                else f"CAN {c.vesc.can_interface}:{c.vesc.can_channel} id {c.vesc.controller_id}"
            )
            if self.vesc.refused is not None:
                raise DeviceError(f"VESC: refused: {self.vesc.refused}")
            raise DeviceError(
                f"VESC: no answer on {where} within {self.startup_timeout:g} s. Check the USB "
                "cable and the battery, the udev rule (systemd/99-racecar.rules gives /dev/vesc), "
                "and that this user is in group dialout."
            )

    async def run(self) -> int:
        """Run until a signal (exit 0) or a fault (exit 1). Never raises."""
        code = EXIT_FAULT
        try:
            async with anyio.create_task_group() as outer:
                outer.start_soon(self.vesc.run)
                try:
                    code = await self._run_control()
                finally:
                    await self.send_zero(self._stop_reason or "exit")
                    outer.cancel_scope.cancel()
        except Exception as exc:  # the supervisor must catch everything
            code = EXIT_FAULT
            with contextlib.suppress(Exception):  # a failing log write must not escape
                log.error(
                    "runtime.crashed",
                    error=repr(exc),
                    traceback="".join(traceback.format_exception(exc)),
                )
        finally:
            if code == EXIT_OK:
                # A clean stop: autonomy did not end in a crash (the latch itself stays).
                self.estop_store.save(estop=self.estop_store.estop, autonomy=False, durable=False)
            try:
                self.cycle.listeners.stop()  # the last steps, before the closers run
            except Exception as exc:
                log.error("runtime.close_failed", error=repr(exc))
            for close in self._on_exit:
                # Recorder and live view: closed on every exit path.
                try:
                    close()
                except Exception as exc:  # a failing closer must not hide the exit code
                    log.error("runtime.close_failed", error=repr(exc))
            self.gc.stop()
            await self.receiver.aclose()
            flush_logs()
        self.exit_code = code
        return code

    async def _run_control(self) -> int:
        try:
            await self._open_devices()
        except DeviceError as exc:
            log.error("runtime.device_error", error=str(exc))
            print(f"racecar: {exc}", file=sys.stderr)
            return EXIT_FAULT
        async with anyio.create_task_group() as tg:
            self._cancel = tg.cancel_scope
            await tg.start(self._teleop_task)
            tg.start_soon(self._lidar_task)
            tg.start_soon(self._follower_task)
            tg.start_soon(self._safety_task)
            tg.start_soon(self.output_loop.run, self._output_tick)
            tg.start_soon(self._health_task)
            tg.start_soon(self.cycle.listeners.run)
            interval = watchdog_interval()
            if interval is not None:
                tg.start_soon(self._watchdog_task, interval)
            tg.start_soon(self._signal_task, tg.cancel_scope)
            self.notifier.ready()
            self.ready.set()
            log.info(
                "runtime.ready",
                vesc=self.cfg.vesc.transport,
                lidar=f"{self.cfg.lidar.host}:{self.cfg.lidar.port}",
                joystick=self.cfg.joystick.device,
                watchdog_s=interval,
                vesc_timeout_assumed_s=self.cfg.vesc.firmware_timeout,
            )
            _warn_on_vesc_timeout(self.cfg.vesc.firmware_timeout)
            self.gc.start()
        # Only a signal cancels the group without an exception.
        return EXIT_OK if self._stop_reason is not None else EXIT_FAULT

    def request_stop(self, reason: str = "requested") -> None:
        """Ask the runtime to stop cleanly, as a signal would."""
        self._stop_reason = reason
        self.notifier.stopping()
        if self._cancel is not None:
            self._cancel.cancel()
