"""The VESC over CAN (python-can: any interface; tests use ``interface="virtual"``).

Commands go out as CAN_PACKET_SET_RPM (or SET_CURRENT_BRAKE) plus the servo in a
no-reply PROCESS_SHORT_BUFFER; telemetry comes from the STATUS frames the VESC
broadcasts (which must be enabled in its app configuration: msgs_r1 / msgs_r2 are 0 by
default). There is no handshake on CAN, so ``firmware`` stays None.

Reading: when the bus has a file descriptor (SocketCAN) the loop waits with
``anyio.wait_readable(bus.fileno())`` and drains ``bus.recv(0)``; otherwise (the
virtual bus) it polls ``bus.recv(0)`` every ``recv_poll_interval``, which costs one
cheap queue check per poll. No python-can Notifier thread is used.

Errors: a ``can.CanError`` on send is counted and logged (the first of a streak, then
summaries); ``max_send_errors`` in a row, a receive error or a bus-off error frame shut
the bus down and rebuild it with backoff (``≤ reconnect_max``). Error frames are
counted and summarised.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from typing import Any

import anyio
import can
import structlog

from drivers.vesc import can_codec
from drivers.vesc.ackermann import VescCommand
from drivers.vesc.can_codec import CanFrame, Status1, Status2, Status3, Status4, Status5
from drivers.vesc.protocol import VescDecodeError
from drivers.vesc.transport import Telemetry, VescTransport, require_positive

__all__ = ["VescCanTransport"]

log = structlog.get_logger(__name__)

#: linux/can/error.h: the controller went bus-off.
CAN_ERR_BUSOFF = 0x40


class _BusFailed(Exception):
    """Internal: the bus must be rebuilt."""


class VescCanTransport(VescTransport):
    """A VESC on a CAN bus.

    Args:
        interface: python-can interface name (``socketcan``, ``virtual``, ...).
        channel: python-can channel (``can0``, or any name for ``virtual``).
        bitrate: bus bit rate (ignored by interfaces that have none).
        controller_id: the VESC's CAN id.
        sender_id: this host's id in PROCESS_SHORT_BUFFER frames.
        reconnect_max: the longest wait between bus rebuild tries.
        recv_poll_interval: polling period when the bus has no file descriptor.
        send_timeout: passed to ``bus.send``.
        max_send_errors: consecutive send errors after which the bus is rebuilt.
        bus_kwargs: extra keyword arguments for ``can.Bus``.
        bus_factory: builds the bus instead of ``can.Bus(...)`` (for tests).
        stats_interval: seconds between summary log lines (only when something changed).
    """

    def __init__(
        self,
        interface: str,
        channel: str,
        bitrate: int = 500000,
        controller_id: int = 0,
        *,
        sender_id: int = can_codec.DEFAULT_SENDER_ID,
        reconnect_max: float = 0.5,
        reconnect_min: float = 0.05,
        recv_poll_interval: float = 0.005,
        send_timeout: float = 0.01,
        max_send_errors: int = 3,
        bus_kwargs: Mapping[str, Any] | None = None,
        bus_factory: Callable[[], can.BusABC] | None = None,
        stats_interval: float = 1.0,
    ) -> None:
        super().__init__()
        if not 0 <= controller_id <= 254:
            raise ValueError(f"controller_id must be 0..254, got {controller_id}")
        require_positive(
            reconnect_max=reconnect_max,
            reconnect_min=reconnect_min,
            recv_poll_interval=recv_poll_interval,
        )
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.controller_id = controller_id
        self.sender_id = sender_id
        self.reconnect_max = reconnect_max
        self.reconnect_min = min(reconnect_min, reconnect_max)
        self.recv_poll_interval = recv_poll_interval
        self.send_timeout = send_timeout
        self.max_send_errors = max_send_errors
        self.bus_kwargs = dict(bus_kwargs or {})
        self.bus_factory = bus_factory
        self.stats_interval = stats_interval

        self._bus: can.BusABC | None = None
        self._lock: anyio.Lock | None = None
        self._session_scope: anyio.CancelScope | None = None
        self._failure: str | None = None
        self._send_error_streak = 0
        self._ever_connected = False
        # The latest of each STATUS kind, merged into the telemetry.
        self._s2: Status2 | None = None
        self._s3: Status3 | None = None
        self._s4: Status4 | None = None
        self._s5: Status5 | None = None
        self._last_stats: dict[str, int] = {}
        self._next_stats = 0.0

    # ------------------------------------------------------------ run loop

    def _make_bus(self) -> can.BusABC:
        if self.bus_factory is not None:
            return self.bus_factory()
        return can.Bus(
            interface=self.interface,
            channel=self.channel,
            bitrate=self.bitrate,
            **self.bus_kwargs,
        )

    async def run(self) -> None:
        """Build the bus, receive STATUS frames, rebuild on errors. Until cancelled."""
        self._lock = anyio.Lock()
        backoff = self.reconnect_min
        outage_logged = False
        while True:
            try:
                bus = self._make_bus()
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                self.counters.connect_failures += 1
                if not outage_logged:
                    log.warning(
                        "vesc.can.unavailable",
                        interface=self.interface,
                        channel=self.channel,
                        error=str(exc),
                        retry_max_s=self.reconnect_max,
                    )
                    outage_logged = True
            else:
                try:
                    self._bus = bus
                    self._on_connected()
                    outage_logged = False
                    backoff = self.reconnect_min
                    reason = await self._session(bus)
                    log.warning(
                        "vesc.can.bus_failed",
                        interface=self.interface,
                        channel=self.channel,
                        reason=reason,
                        retry_max_s=self.reconnect_max,
                    )
                    outage_logged = True
                finally:
                    self._set_connected(False)
                    with anyio.CancelScope(shield=True):
                        await self._shutdown_bus()
            await anyio.sleep(backoff)
            backoff = min(backoff * 2.0, self.reconnect_max)

    def _on_connected(self) -> None:
        if self._ever_connected:
            self.counters.reconnects += 1
        self._ever_connected = True
        self._send_error_streak = 0
        self._failure = None
        self._set_connected(True)
        log.info(
            "vesc.can.connected",
            interface=self.interface,
            channel=self.channel,
            bitrate=self.bitrate,
            controller_id=self.controller_id,
            reconnects=self.counters.reconnects,
        )

    async def _shutdown_bus(self) -> None:
        assert self._lock is not None
        async with self._lock:
            bus, self._bus = self._bus, None
            if bus is not None:
                with contextlib.suppress(Exception):
                    # Whatever a backend raises while closing, the bus is gone anyway.
                    bus.shutdown()

    def _fail(self, reason: str) -> None:
        if self._failure is None:
            self._failure = reason
        if self._session_scope is not None:
            self._session_scope.cancel()

    async def _session(self, bus: can.BusABC) -> str:
        """Receive until the bus must be rebuilt; return why."""
        try:
            fd: int | None = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            fd = None
        if fd is not None and fd < 0:
            fd = None
        self._next_stats = anyio.current_time() + self.stats_interval
        with anyio.CancelScope() as scope:
            self._session_scope = scope
            try:
                while True:
                    if fd is not None:
                        await anyio.wait_readable(fd)
                    else:
                        await anyio.sleep(self.recv_poll_interval)
                    self._drain(bus)
                    now = anyio.current_time()
                    if now >= self._next_stats:
                        self._log_stats(now)
            except (can.CanError, OSError, anyio.ClosedResourceError) as exc:
                self._fail(f"receive failed: {exc}")
        self._session_scope = None
        return self._failure or "cancelled"

    def _drain(self, bus: can.BusABC) -> None:
        while True:
            msg = bus.recv(0)
            if msg is None:
                return
            self.counters.frames_received += 1
            if msg.is_error_frame:
                self.counters.error_frames += 1
                if self.counters.error_frames == 1:
                    log.warning("vesc.can.error_frame", arbitration_id=hex(msg.arbitration_id))
                if msg.arbitration_id & CAN_ERR_BUSOFF:
                    self._fail("bus-off")
                continue
            if msg.is_extended_id and not msg.is_remote_frame:
                self._on_frame(msg.arbitration_id, bytes(msg.data), msg)

    def _on_frame(self, arbitration_id: int, data: bytes, msg: can.Message) -> None:
        if arbitration_id & 0xFF != self.controller_id:
            return
        try:
            status = can_codec.decode_status(arbitration_id, data)
        except VescDecodeError:
            self.counters.decode_errors += 1
            return
        if status is None:
            return
        now = anyio.current_time()
        if isinstance(status, Status1):
            self._telemetry = self._merge(status, now)
            self.counters.telemetry_received += 1
            return
        if isinstance(status, Status2):
            self._s2 = status
        elif isinstance(status, Status3):
            self._s3 = status
        elif isinstance(status, Status4):
            self._s4 = status
        elif isinstance(status, Status5):
            self._s5 = status
        else:
            return
        t = self._telemetry
        if t is not None:
            # Keep the ERPM's receive time: freshness is about the speed reading.
            self._telemetry = self._merge(
                Status1(self.controller_id, t.erpm, t.current_motor, t.duty), t.received
            )

    def _merge(self, s1: Status1, received: float) -> Telemetry:
        s2, s3, s4, s5 = self._s2, self._s3, self._s4, self._s5
        return Telemetry(
            received=received,
            erpm=s1.erpm,
            duty=s1.duty,
            current_motor=s1.current_motor,
            v_in=s5.v_in if s5 else None,
            current_in=s4.current_in if s4 else None,
            temp_fet_c=s4.temp_fet_c if s4 else None,
            temp_motor_c=s4.temp_motor_c if s4 else None,
            tachometer=s5.tachometer if s5 else None,
            amp_hours=s2.amp_hours if s2 else None,
            amp_hours_charged=s2.amp_hours_charged if s2 else None,
            watt_hours=s3.watt_hours if s3 else None,
            watt_hours_charged=s3.watt_hours_charged if s3 else None,
            pid_pos_deg=s4.pid_pos_deg if s4 else None,
            controller_id=self.controller_id,
            source="can",
        )

    def _log_stats(self, now: float) -> None:
        self._next_stats = now + self.stats_interval
        snap = self.counters.as_dict()
        watched = ("error_frames", "send_errors", "decode_errors", "commands_dropped")
        if any(snap[k] != self._last_stats.get(k, 0) for k in watched):
            log.info("vesc.can.stats", channel=self.channel, **{k: snap[k] for k in watched})
        self._last_stats = snap

    # ------------------------------------------------------------ sending

    def _frames(self, command: VescCommand) -> tuple[CanFrame, CanFrame]:
        cid = self.controller_id
        if command.brake_current is not None:
            motor = can_codec.encode_can_set_current_brake(cid, command.brake_current)
        else:
            motor = can_codec.encode_can_set_rpm(cid, command.erpm)
        servo = can_codec.encode_can_servo(cid, command.servo, sender_id=self.sender_id)
        return motor, servo

    def _validate(self, command: VescCommand) -> None:
        self._frames(command)

    async def _write_command(self, command: VescCommand) -> bool:
        frames = self._frames(command)  # ValueError for a bad command, before any I/O
        if self._lock is None:
            return False
        async with self._lock:
            bus = self._bus
            if bus is None:
                return False
            try:
                for fr in frames:
                    bus.send(
                        can.Message(
                            arbitration_id=fr.arbitration_id, data=fr.data, is_extended_id=True
                        ),
                        timeout=self.send_timeout,
                    )
                    self.counters.frames_sent += 1
            except (can.CanError, OSError) as exc:
                self.counters.send_errors += 1
                self._send_error_streak += 1
                if self._send_error_streak == 1:
                    log.warning("vesc.can.send_error", channel=self.channel, error=str(exc))
                if self._send_error_streak >= self.max_send_errors:
                    self._fail(f"{self._send_error_streak} send errors in a row: {exc}")
                return False
        self._send_error_streak = 0
        return True
