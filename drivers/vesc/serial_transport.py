"""The VESC over USB/UART serial (pyserial opened non-blocking, reads on the event loop).

One event loop, no threads: the port is opened by pyserial (which sets raw mode and the
baud rate) with ``timeout=0``, the fd is non-blocking, reads wait with
``anyio.wait_readable(fd)`` and writes go through one :class:`anyio.Lock` so frames
never interleave (the ROS driver's "todo - definately need mutex").

Lifecycle (``run()``):

1. open the port; on failure log once per outage and retry with backoff
   (doubling from ``reconnect_min`` up to ``reconnect_max``);
2. handshake: COMM_FW_VERSION, re-sent every ``reply_timeout`` until answered or
   ``handshake_timeout`` passes (a VESC may still be booting); the firmware, hardware
   name and UUID are logged. A firmware this driver cannot decode is refused (refusing
   is safer than misreading): the port is closed, ``refused`` says why (logged once per
   refused VESC), no command is sent to it, and step 1 repeats, so the right VESC is
   taken as soon as it is plugged in. (``raise_on_refusal`` raises
   :class:`VescFirmwareError` out of ``run()`` instead, for a one-off probe);
3. poll GET_VALUES at ``poll_hz``; each reply times out after ``reply_timeout``, so a
   silent VESC leaves its telemetry to go stale (``telemetry_fresh`` turns False) and
   ``counters.reply_timeouts`` counts it;
4. when the port vanishes (OSError, which covers SerialException, including a write to
   a pty whose master closed) the error is logged once, the port closed, and step 1
   repeats; commands sent meanwhile are dropped and counted, never raised.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os

import anyio
import serial
import structlog

from drivers.vesc import protocol
from drivers.vesc.ackermann import VescCommand
from drivers.vesc.protocol import (
    CommPacketId,
    FwVersion,
    Unframer,
    VescDecodeError,
    encode_command,
)
from drivers.vesc.transport import Telemetry, VescTransport, require_positive

__all__ = ["SUPPORTED_MIN", "VescFirmwareError", "VescSerialTransport", "encode_command"]

log = structlog.get_logger(__name__)

#: The oldest firmware whose GET_VALUES layout this driver decodes.
SUPPORTED_MIN = (5, 2)
#: The newest firmware major verified against the source; newer ones get a warning.
VERIFIED_MAX_MAJOR = 7

_FW_VERSION_FRAME = protocol.frame(protocol.encode_fw_version())
_GET_VALUES_FRAME = protocol.frame(protocol.encode_get_values())


class VescFirmwareError(RuntimeError):
    """The VESC runs a firmware this driver refuses (cannot decode its replies)."""


class _NoAnswer(OSError):
    """The port opened but the VESC did not answer FW_VERSION in time."""


class VescSerialTransport(VescTransport):
    """A VESC on a serial port (``/dev/vesc`` via udev, or a pty in tests).

    Args:
        port: the device path; may be a symlink that is re-pointed on replug.
        baudrate: the UART baud rate (USB CDC ignores it).
        poll_hz: GET_VALUES poll rate.
        reply_timeout: seconds to wait for each reply.
        reconnect_max: the longest wait between reconnect tries.
        reconnect_min: the first wait after a failure (doubles up to ``reconnect_max``).
        handshake_timeout: how long to keep asking FW_VERSION before giving up the port.
        write_timeout: a write that cannot finish within this is an I/O error.
        silent_after: consecutive reply timeouts after which the VESC is logged silent.
        exclusive: lock the port (flock) so a second process cannot share it.
        stats_interval: seconds between summary log lines (only when something changed).
        raise_on_refusal: raise :class:`VescFirmwareError` out of ``run()`` for a refused
            firmware, instead of refusing it and waiting for another VESC.
    """

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        poll_hz: float = 50.0,
        reply_timeout: float = 0.1,
        reconnect_max: float = 0.5,
        *,
        reconnect_min: float = 0.05,
        handshake_timeout: float = 1.0,
        write_timeout: float = 0.1,
        silent_after: int = 5,
        exclusive: bool = True,
        stats_interval: float = 1.0,
        raise_on_refusal: bool = False,
    ) -> None:
        super().__init__()
        require_positive(
            poll_hz=poll_hz,
            reply_timeout=reply_timeout,
            reconnect_max=reconnect_max,
            reconnect_min=reconnect_min,
            handshake_timeout=handshake_timeout,
            write_timeout=write_timeout,
        )
        self.port = port
        self.baudrate = baudrate
        self.poll_hz = poll_hz
        self.reply_timeout = reply_timeout
        self.reconnect_max = reconnect_max
        self.reconnect_min = min(reconnect_min, reconnect_max)
        self.handshake_timeout = handshake_timeout
        self.write_timeout = write_timeout
        self.silent_after = silent_after
        self.exclusive = exclusive
        self.stats_interval = stats_interval
        self.raise_on_refusal = raise_on_refusal

        self.unframer = Unframer()
        #: Consecutive GET_VALUES requests without a reply (0 while replies flow).
        self.missed_replies = 0
        self._ser: serial.Serial | None = None
        self._fd: int | None = None
        self._lock: anyio.Lock | None = None
        self._session_scope: anyio.CancelScope | None = None
        self._io_error: OSError | None = None
        self._fw_payload: bytes | None = None
        self._fw_event: anyio.Event | None = None
        self._values_event: anyio.Event | None = None
        self._ever_connected = False
        self._session_connected = False
        self._last_stats: dict[str, int] = {}
        self._next_stats = 0.0

    # ------------------------------------------------------------ run loop

    async def run(self) -> None:
        """Connect, handshake, poll; reconnect on I/O errors. Runs until cancelled.

        Raises:
            VescFirmwareError: the VESC's firmware cannot be decoded by this driver, only
                with ``raise_on_refusal``; otherwise it is refused and retried.
        """
        # fast_acquire: an uncontended acquire does not yield to the event loop, so a
        # command is written at once, not after whatever else is ready.
        self._lock = anyio.Lock(fast_acquire=True)
        backoff = self.reconnect_min
        outage_logged = False
        while True:
            self._session_connected = False
            try:
                ser = self._open()
                try:
                    await self._session(ser)
                finally:
                    self._set_connected(False)
                    with anyio.CancelScope(shield=True):
                        await self._close()
            except VescFirmwareError as exc:
                if self.raise_on_refusal:
                    raise
                if self.refused != str(exc):
                    # Once per refused VESC; the handshakes that follow stay quiet.
                    log.error(
                        "vesc.serial.firmware_refused",
                        port=self.port,
                        error=str(exc),
                        action="not driving this VESC; waiting for one this driver decodes",
                    )
                self.refused = str(exc)
                outage_logged = True
            except OSError as exc:
                if self._session_connected:
                    # A working connection ended: a new outage starts now.
                    outage_logged = False
                    backoff = self.reconnect_min
                else:
                    self.counters.connect_failures += 1
                if not outage_logged:
                    # Logged once per outage; the retries that follow stay quiet.
                    if isinstance(exc, _NoAnswer):
                        event = "vesc.serial.no_answer"
                    elif self._ever_connected:
                        event = "vesc.serial.disconnected"
                    else:
                        event = "vesc.serial.unavailable"
                    log.warning(
                        event, port=self.port, error=str(exc), retry_max_s=self.reconnect_max
                    )
                    outage_logged = True
            await anyio.sleep(backoff)
            backoff = min(backoff * 2.0, self.reconnect_max)

    def _open(self) -> serial.Serial:
        ser = serial.Serial(
            self.port,
            self.baudrate,
            timeout=0,
            write_timeout=0,
            exclusive=self.exclusive,
        )
        try:
            fd = ser.fileno()
            os.set_blocking(fd, False)
        except BaseException:
            ser.close()
            raise
        self._ser = ser
        self._fd = fd
        self.unframer.reset()
        return ser

    async def _close(self) -> None:
        assert self._lock is not None
        # Take the write lock so no sender is inside a write on the fd being closed.
        async with self._lock:
            ser, fd = self._ser, self._fd
            self._ser = None
            self._fd = None
            if fd is not None:
                anyio.notify_closing(fd)
            if ser is not None:
                # The device may already be gone; there is nothing left to release then.
                with contextlib.suppress(OSError):
                    ser.close()

    async def _session(self, ser: serial.Serial) -> None:
        """One connection: reader + handshake + poller. Raises OSError when it ends."""
        fd = ser.fileno()
        self._io_error = None
        outcome: BaseException | None = None
        async with anyio.create_task_group() as tg:
            self._session_scope = tg.cancel_scope
            tg.start_soon(self._reader, fd)
            try:
                fw = await self._handshake()
            except (VescFirmwareError, OSError) as exc:
                # Raised outside the task group below, so callers see the plain exception.
                outcome = exc
                tg.cancel_scope.cancel()
            else:
                self._on_connected(fw)
                await self._poll_loop()
        self._session_scope = None
        if outcome is not None:
            raise outcome
        if self._io_error is not None:
            raise self._io_error

    def _fail(self, exc: OSError) -> None:
        """An I/O error: end the session (the run loop logs it once and reconnects)."""
        if self._io_error is None:
            self._io_error = exc
        self._set_connected(False)
        if self._session_scope is not None:
            self._session_scope.cancel()

    def _on_connected(self, fw: FwVersion) -> None:
        reconnect = self._ever_connected
        if reconnect:
            self.counters.reconnects += 1
        self._ever_connected = True
        self._session_connected = True
        self.firmware = fw
        self.refused = None
        self.missed_replies = 0
        self._set_connected(True)
        log.info(
            "vesc.serial.connected",
            port=self.port,
            firmware=fw.version_str,
            hw_name=fw.hw_name,
            uuid=fw.uuid_hex,
            fw_name=fw.fw_name,
            hw_type=fw.hw_type,
            reconnect=reconnect,
            reconnects=self.counters.reconnects,
        )

    # ------------------------------------------------------------ handshake

    async def _handshake(self) -> FwVersion:
        self._fw_payload = None
        deadline = anyio.current_time() + self.handshake_timeout
        while True:
            payload = self._received_fw_payload()
            if payload is not None:
                return self.check_firmware(payload, self.port)
            if anyio.current_time() >= deadline:
                raise _NoAnswer(
                    errno.ETIMEDOUT, f"no FW_VERSION reply within {self.handshake_timeout} s"
                )
            self._fw_event = anyio.Event()
            await self._raw_write_locked(_FW_VERSION_FRAME)
            self.counters.frames_sent += 1
            with anyio.move_on_after(self.reply_timeout):
                await self._fw_event.wait()

    def _received_fw_payload(self) -> bytes | None:
        # A method, so the type checker does not carry the narrowing across awaits.
        return self._fw_payload

    @staticmethod
    def check_firmware(payload: bytes, port: str = "?") -> FwVersion:
        """Decode a FW_VERSION reply and refuse a firmware this driver cannot decode."""
        try:
            fw = protocol.decode_fw_version(payload)
        except VescDecodeError as exc:
            raise VescFirmwareError(
                f"VESC on {port}: cannot decode its FW_VERSION reply ({exc}); "
                f"payload {payload.hex()}"
            ) from exc
        if fw.version < SUPPORTED_MIN:
            raise VescFirmwareError(
                f"VESC on {port} runs firmware {fw.version_str} (hw {fw.hw_name!r}); this "
                f"driver decodes firmware {SUPPORTED_MIN[0]}.{SUPPORTED_MIN[1]:02d} to "
                f"{VERIFIED_MAX_MAJOR}.x only (older GET_VALUES layouts and command ids "
                "differ). Update the VESC firmware with VESC Tool."
            )
        if fw.major > VERIFIED_MAX_MAJOR:
            log.warning(
                "vesc.serial.firmware_unverified",
                port=port,
                firmware=fw.version_str,
                verified_max=f"{VERIFIED_MAX_MAJOR}.x",
            )
        return fw

    # ------------------------------------------------------------ reading

    async def _reader(self, fd: int) -> None:
        while True:
            try:
                await anyio.wait_readable(fd)
                data = os.read(fd, 4096)
            except BlockingIOError:
                continue  # a spurious wake-up
            except OSError as exc:
                self._fail(exc)
                return
            if not data:
                self._fail(OSError(errno.EIO, "the serial device returned EOF"))
                return
            self._dispatch(self.unframer.feed(data))

    def _dispatch(self, payloads: list[bytes]) -> None:
        c = self.counters
        u = self.unframer
        c.garbage = u.garbage
        c.crc_errors = u.bad_crc
        for payload in payloads:
            c.frames_received += 1
            kind = payload[0]
            if kind == CommPacketId.GET_VALUES:
                try:
                    values = protocol.decode_values(payload)
                except VescDecodeError:
                    c.decode_errors += 1
                    continue
                self._telemetry = Telemetry.from_values(values, anyio.current_time())
                c.telemetry_received += 1
                if self._values_event is not None:
                    self._values_event.set()
            elif kind == CommPacketId.FW_VERSION:
                self._fw_payload = payload
                if self._fw_event is not None:
                    self._fw_event.set()
            # Anything else (replies to commands we never send) is ignored.

    # ------------------------------------------------------------ polling

    async def _poll_loop(self) -> None:
        period = 1.0 / self.poll_hz
        nxt = anyio.current_time()
        self._next_stats = nxt + self.stats_interval
        while True:
            event = anyio.Event()
            self._values_event = event
            try:
                await self._raw_write_locked(_GET_VALUES_FRAME)
            except OSError as exc:
                self._fail(exc)
                return
            self.counters.frames_sent += 1
            with anyio.move_on_after(self.reply_timeout):
                await event.wait()
            if event.is_set():
                if self.missed_replies >= self.silent_after:
                    log.info(
                        "vesc.serial.replies_resumed", port=self.port, missed=self.missed_replies
                    )
                self.missed_replies = 0
            else:
                self.counters.reply_timeouts += 1
                self.missed_replies += 1
                # A garbage header could be holding back later frames: give up on it.
                self._dispatch(self.unframer.expire())
                if self.missed_replies == self.silent_after:
                    log.warning(
                        "vesc.serial.silent",
                        port=self.port,
                        missed=self.missed_replies,
                        reply_timeout_s=self.reply_timeout,
                    )
            now = anyio.current_time()
            if now >= self._next_stats:
                self._log_stats(now)
            nxt += period
            if now > nxt:  # overran: skip the missed ticks, never burst
                nxt += math.ceil((now - nxt) / period) * period
            await anyio.sleep_until(nxt)

    def _log_stats(self, now: float) -> None:
        self._next_stats = now + self.stats_interval
        snap = self.counters.as_dict()
        watched = ("garbage", "crc_errors", "reply_timeouts", "decode_errors", "commands_dropped")
        if any(snap[k] != self._last_stats.get(k, 0) for k in watched):
            log.info("vesc.serial.stats", port=self.port, **{k: snap[k] for k in watched})
        self._last_stats = snap

    # ------------------------------------------------------------ writing

    async def _raw_write_locked(self, data: bytes) -> None:
        assert self._lock is not None
        async with self._lock:
            await self._raw_write(data)

    async def _raw_write(self, data: bytes) -> None:
        """Write all of ``data`` (caller holds the lock); OSError on failure or timeout."""
        fd = self._fd
        if fd is None:
            raise OSError(errno.ENODEV, "the serial port is closed")
        # One os.write for the whole command (both frames); the deadline is set up only
        # when the port's buffer is full, which is rare.
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        if n == len(data):
            return
        view = memoryview(data)[n:]
        # TimeoutError is an OSError: a stalled write takes the reconnect path.
        with anyio.fail_after(self.write_timeout):
            while view:
                try:
                    n = os.write(fd, view)
                except BlockingIOError:
                    n = 0
                if n:
                    view = view[n:]
                else:
                    await anyio.wait_writable(fd)

    def _validate(self, command: VescCommand) -> None:
        encode_command(command)

    async def _write_command(self, command: VescCommand) -> bool:
        data = encode_command(command)  # ValueError for a bad command, before any I/O
        if self._lock is None:
            return False
        try:
            async with self._lock:
                if self._fd is None:
                    return False
                await self._raw_write(data)
        except OSError as exc:
            self.counters.write_errors += 1
            self._fail(exc)
            return False
        self.counters.frames_sent += 2
        return True
