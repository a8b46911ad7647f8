"""The simulated VESC: speaks the real serial and CAN protocols to the real driver.

Two layers:

- :class:`SimVesc`, a pure core driven from a plain loop: ``handle_bytes(data, now)``
  takes bytes the host wrote and returns the reply bytes; ``handle_can(id, data, now)``
  takes a CAN frame; ``poll(now)`` applies the firmware's command timeout and returns
  the STATUS frames due on CAN. Time is always an argument, so the scenario runner can
  drive it in lockstep.
- thin async wrappers: :class:`SimVescPty` (the device end of a pty, with an optional
  symlink that behaves like udev's ``/dev/vesc``: removed on unplug, re-pointed on
  replug) and :class:`SimVescCan` (frames on a python-can bus, e.g. ``virtual``).

The vehicle model reads the actuator state (:class:`VescActuatorState` protocol:
``mode``, ``commanded_erpm``, ``duty``, ``current``, ``brake_current``, ``servo``,
``last_command_time``, ``timed_out``, and the SI views ``commanded_speed`` and
``commanded_steering``) and supplies the measured motion with :meth:`SimVesc.set_motion`
(speed in m/s, signed distance in m); the GET_VALUES replies and STATUS frames report
ERPM and tachometer from those.

Firmware behaviour reproduced (bldc ``commands.c``, ``timeout.c``, ``comm_can.c``):
SET_DUTY / SET_CURRENT / SET_CURRENT_BRAKE / SET_RPM / SET_POS / SET_HANDBRAKE / ALIVE
reset the command timeout (default 1000 ms); SET_SERVO_POS and GET_VALUES do not; on
expiry the motor gets ``timeout_brake_current`` (0 A = coast), the timeout flag is set
in the GET_VALUES status byte, and the servo holds. The servo is clamped to [0, 1].
"""

from __future__ import annotations

import contextlib
import math
import os
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import anyio
import can
import structlog

from drivers.vesc import can_codec, protocol
from drivers.vesc.ackermann import AckermannConversion
from drivers.vesc.can_codec import CanFrame, CanPacketId
from drivers.vesc.protocol import CommPacketId, FwVersion, Unframer, Values, VescDecodeError

__all__ = [
    "DEFAULT_FIRMWARE",
    "SimVesc",
    "SimVescCan",
    "SimVescCounters",
    "SimVescPty",
    "VescActuatorState",
]

log = structlog.get_logger(__name__)

#: What the simulated VESC reports: FW 6.05 on a "60" (VESC 6) board.
DEFAULT_FIRMWARE = FwVersion(
    major=6,
    minor=5,
    hw_name="60",
    uuid=bytes.fromhex("3a0047000f51353433393537"),
    pairing_done=False,
    test_version=0,
    hw_type=0,
    cfg_num=1,
    phase_filters=0,
    qml_hw=0,
    qml_app=0,
    nrf_flags=0,
    fw_name="",
    hw_crc=0x1234ABCD,
)

# Commands that reset the firmware's command timeout.
_RESETS_TIMEOUT = frozenset(
    {
        CommPacketId.SET_DUTY,
        CommPacketId.SET_CURRENT,
        CommPacketId.SET_CURRENT_BRAKE,
        CommPacketId.SET_RPM,
        CommPacketId.SET_POS,
        CommPacketId.SET_HANDBRAKE,
        CommPacketId.ALIVE,
    }
)

_CAN_TO_COMM = {
    CanPacketId.SET_DUTY: CommPacketId.SET_DUTY,
    CanPacketId.SET_CURRENT: CommPacketId.SET_CURRENT,
    CanPacketId.SET_CURRENT_BRAKE: CommPacketId.SET_CURRENT_BRAKE,
    CanPacketId.SET_RPM: CommPacketId.SET_RPM,
    CanPacketId.SET_POS: CommPacketId.SET_POS,
    CanPacketId.SET_CURRENT_HANDBRAKE: CommPacketId.SET_HANDBRAKE,
}


class VescActuatorState(Protocol):
    """What the vehicle model reads from the simulated VESC.

    ``mode`` is one of ``"none"`` (nothing commanded since boot), ``"rpm"``,
    ``"duty"``, ``"current"``, ``"brake"``, ``"handbrake"``, ``"pos"`` or
    ``"timeout"`` (the firmware timeout fired: brake with ``brake_current``,
    0 A = coast). ``commanded_erpm`` is non-zero only in ``"rpm"`` mode.
    """

    @property
    def mode(self) -> str: ...
    @property
    def commanded_erpm(self) -> float: ...
    @property
    def duty(self) -> float: ...
    @property
    def current(self) -> float: ...
    @property
    def brake_current(self) -> float: ...
    @property
    def servo(self) -> float: ...
    @property
    def last_command_time(self) -> float | None: ...
    @property
    def timed_out(self) -> bool: ...
    @property
    def commanded_speed(self) -> float: ...
    @property
    def commanded_steering(self) -> float: ...


@dataclass
class SimVescCounters:
    """What the simulated VESC saw."""

    commands: int = 0
    get_values: int = 0
    fw_version: int = 0
    replies_sent: int = 0
    unknown_commands: int = 0
    malformed: int = 0
    timeouts: int = 0
    can_frames: int = 0
    can_ignored: int = 0
    can_replies_unsupported: int = 0
    forwarded_ignored: int = 0
    status_frames_sent: int = 0


@dataclass
class _StatusGroup:
    packets: tuple[CanPacketId, ...]
    rate_hz: float
    next_due: float | None = None


class SimVesc:
    """The pure core of the simulated VESC (no I/O, time passed in).

    Args:
        controller_id: the VESC's CAN id (also reported in GET_VALUES).
        firmware: the FW_VERSION reply.
        conversion: speed <-> ERPM and distance <-> tachometer (the same maps the
            driver uses, so the vehicle's speed reads back exactly).
        timeout: the firmware's command timeout in s (APPCONF_TIMEOUT_MSEC / 1000);
            0 disables it.
        timeout_brake_current: A applied on timeout (APPCONF_TIMEOUT_BRAKE_CURRENT).
        v_in: the battery voltage reported.
        can_status_r1 / can_rate1_hz, can_status_r2 / can_rate2_hz: the STATUS packets
            sent on CAN and their rates (the firmware's msgs_r1/rate_1, msgs_r2/rate_2;
            a real VESC ships with both off).
        include_status_byte: False gives the FW 5.02 GET_VALUES reply.
        on_command: called as ``on_command(self, now)`` after each applied command.
    """

    def __init__(
        self,
        *,
        controller_id: int = 0,
        firmware: FwVersion = DEFAULT_FIRMWARE,
        conversion: AckermannConversion | None = None,
        timeout: float = 1.0,
        timeout_brake_current: float = 0.0,
        v_in: float = 12.0,
        temp_fet_c: float = 30.0,
        temp_motor_c: float = 28.0,
        can_status_r1: Sequence[CanPacketId] = (CanPacketId.STATUS, CanPacketId.STATUS_5),
        can_rate1_hz: float = 50.0,
        can_status_r2: Sequence[CanPacketId] = (
            CanPacketId.STATUS_2,
            CanPacketId.STATUS_3,
            CanPacketId.STATUS_4,
        ),
        can_rate2_hz: float = 5.0,
        include_status_byte: bool = True,
        on_command: Callable[[SimVesc, float], None] | None = None,
    ) -> None:
        self.controller_id = controller_id
        self.firmware = firmware
        self.conversion = conversion if conversion is not None else AckermannConversion()
        self.timeout = timeout
        self.timeout_brake_current = timeout_brake_current
        self.v_in = v_in
        self.temp_fet_c = temp_fet_c
        self.temp_motor_c = temp_motor_c
        self.include_status_byte = include_status_byte
        self.on_command = on_command
        self._status_groups = [
            _StatusGroup(tuple(can_status_r1), can_rate1_hz),
            _StatusGroup(tuple(can_status_r2), can_rate2_hz),
        ]

        # Actuator state (read by the vehicle model).
        self.mode = "none"
        self.commanded_erpm = 0.0
        self.duty = 0.0
        self.current = 0.0
        self.brake_current = 0.0
        self.position_deg = 0.0
        self.servo = 0.5
        self.last_command_time: float | None = None
        self.last_servo_time: float | None = None
        self.timed_out = False

        # Measured motion (supplied by the vehicle model).
        self.speed = 0.0
        self.distance = 0.0
        self._tacho = 0
        self._tacho_abs = 0

        #: Test hooks: ``mute`` stops all replies (a silent VESC); ``garbage`` is
        #: written before every reply (line noise the driver must resync through).
        self.mute = False
        self.garbage = b""

        self.unframer = Unframer()
        self.counters = SimVescCounters()

    # ------------------------------------------------------------ vehicle side

    @property
    def commanded_speed(self) -> float:
        """The commanded speed in m/s (0 unless in ``"rpm"`` mode)."""
        if self.mode != "rpm":
            return 0.0
        return self.conversion.erpm_to_speed(self.commanded_erpm)

    @property
    def commanded_steering(self) -> float:
        """The steering angle (rad) the servo position corresponds to."""
        return self.conversion.servo_to_steering(self.servo)

    @property
    def erpm(self) -> float:
        """The ERPM the VESC measures (from the vehicle's speed)."""
        c = self.conversion
        return c.speed_to_erpm_gain * self.speed + c.speed_to_erpm_offset

    @property
    def tachometer(self) -> int:
        """The tachometer (motor steps, signed) from the distance travelled."""
        return self._tacho

    def set_motion(self, speed: float, distance: float) -> None:
        """Supply the measured speed (m/s) and signed distance travelled (m)."""
        if not (math.isfinite(speed) and math.isfinite(distance)):
            raise ValueError("speed and distance must be finite")
        self.speed = speed
        self.distance = distance
        tacho = self.conversion.distance_to_tachometer(distance)
        self._tacho_abs += abs(tacho - self._tacho)
        self._tacho = tacho

    def set_speed(self, speed: float) -> None:
        """Supply the measured speed only (distance unchanged)."""
        self.set_motion(speed, self.distance)

    # ------------------------------------------------------------ timeout

    def poll(self, now: float) -> list[CanFrame]:
        """Advance to ``now``: apply the command timeout; return the STATUS frames due."""
        self._check_timeout(now)
        out: list[CanFrame] = []
        for group in self._status_groups:
            if not group.packets or group.rate_hz <= 0:
                continue
            if group.next_due is None:
                group.next_due = now
            if now >= group.next_due:
                out.extend(self._status_frame(p) for p in group.packets)
                period = 1.0 / group.rate_hz
                group.next_due += period
                if group.next_due <= now:  # fell behind: skip, never burst
                    group.next_due = now + period
        self.counters.status_frames_sent += len(out)
        return out

    def _check_timeout(self, now: float) -> None:
        if (
            self.timeout > 0
            and not self.timed_out
            and self.last_command_time is not None
            and now - self.last_command_time > self.timeout
        ):
            self.timed_out = True
            self.counters.timeouts += 1
            self.mode = "timeout"
            self.commanded_erpm = 0.0
            self.duty = 0.0
            self.current = 0.0
            self.brake_current = self.timeout_brake_current
            log.info("sim.vesc.timeout", after_s=self.timeout, brake_current=self.brake_current)

    # ------------------------------------------------------------ commands

    def _apply(self, cmd: CommPacketId, value: float | None, now: float) -> None:
        self._check_timeout(now)
        self.counters.commands += 1
        if cmd is CommPacketId.SET_SERVO_POS:
            assert value is not None
            self.servo = min(max(value, 0.0), 1.0)
            self.last_servo_time = now
        else:
            if cmd is CommPacketId.SET_RPM:
                assert value is not None
                self.mode, self.commanded_erpm = "rpm", value
            elif cmd is CommPacketId.SET_CURRENT_BRAKE:
                assert value is not None
                self.mode, self.commanded_erpm, self.brake_current = "brake", 0.0, abs(value)
            elif cmd is CommPacketId.SET_DUTY:
                assert value is not None
                self.mode, self.commanded_erpm, self.duty = "duty", 0.0, value
            elif cmd is CommPacketId.SET_CURRENT:
                assert value is not None
                self.mode, self.commanded_erpm, self.current = "current", 0.0, value
            elif cmd is CommPacketId.SET_HANDBRAKE:
                assert value is not None
                self.mode, self.commanded_erpm, self.brake_current = "handbrake", 0.0, abs(value)
            elif cmd is CommPacketId.SET_POS:
                assert value is not None
                self.mode, self.commanded_erpm, self.position_deg = "pos", 0.0, value
            # ALIVE changes nothing but the timeout.
            # (An ALIVE after a timeout clears the flag; the motor keeps the timeout
            # brake until a real command, as in the firmware.)
            if cmd in _RESETS_TIMEOUT:
                self.last_command_time = now
                self.timed_out = False
        if self.on_command is not None:
            self.on_command(self, now)

    def handle_payload(self, payload: bytes, now: float) -> bytes | None:
        """Process one COMM packet; return the reply payload, if any."""
        try:
            cmd = protocol.decode_command(payload)
        except VescDecodeError:
            if payload and payload[0] not in CommPacketId._value2member_map_:
                self.counters.unknown_commands += 1
            else:
                self.counters.malformed += 1
            return None
        c = cmd.command
        if c is CommPacketId.GET_VALUES:
            self._check_timeout(now)
            self.counters.get_values += 1
            return protocol.encode_values_reply(
                self.values(), include_status=self.include_status_byte
            )
        if c is CommPacketId.FW_VERSION:
            self.counters.fw_version += 1
            return protocol.encode_fw_version_reply(self.firmware)
        if c is CommPacketId.FORWARD_CAN:
            # Only one VESC here: a packet forwarded to our own id is run locally.
            if cmd.target == self.controller_id and cmd.inner:
                return self.handle_payload(cmd.inner, now)
            self.counters.forwarded_ignored += 1
            return None
        if c in _RESETS_TIMEOUT or c is CommPacketId.SET_SERVO_POS:
            self._apply(c, cmd.value, now)
            return None
        self.counters.unknown_commands += 1
        return None

    def handle_bytes(self, data: bytes, now: float) -> bytes:
        """Feed bytes from the host; return the bytes to send back (may be empty)."""
        out = bytearray()
        for payload in self.unframer.feed(data):
            reply = self.handle_payload(payload, now)
            if reply is not None and not self.mute:
                out += self.garbage
                out += protocol.frame(reply)
                self.counters.replies_sent += 1
        return bytes(out)

    def handle_can(self, arbitration_id: int, data: bytes, now: float) -> list[CanFrame]:
        """Process one extended CAN frame from the bus; return frames to send (none yet)."""
        self.counters.can_frames += 1
        target = can_codec.split_id(arbitration_id)[0]
        if target not in (self.controller_id, can_codec.BROADCAST_ID):
            self.counters.can_ignored += 1
            return []
        try:
            cmd = can_codec.decode_can_command(arbitration_id, data)
        except VescDecodeError:
            self.counters.can_ignored += 1
            return []
        comm = _CAN_TO_COMM.get(cmd.packet)
        if comm is not None:
            self._apply(comm, cmd.value, now)
            return []
        if cmd.packet is CanPacketId.PROCESS_SHORT_BUFFER and cmd.inner:
            reply = self.handle_payload(cmd.inner, now)
            if reply is not None and cmd.mode != can_codec.ShortBufferMode.NO_REPLY:
                # Replies over CAN (FILL_RX_BUFFER ...) are not simulated; the driver
                # uses the no-reply mode and STATUS frames.
                self.counters.can_replies_unsupported += 1
        return []

    # ------------------------------------------------------------ replies

    def values(self) -> Values:
        """The GET_VALUES reply for the current state."""
        erpm = self.erpm
        if self.mode == "duty":
            duty = self.duty
        else:
            # A rough duty estimate: ~2500 ERPM per volt for a typical racecar motor.
            duty = max(-0.95, min(0.95, erpm / (2500.0 * max(self.v_in, 1.0))))
        if self.mode in ("brake", "handbrake", "timeout"):
            current = -self.brake_current if erpm else 0.0
        elif self.mode == "current":
            current = self.current
        else:
            current = 0.0
        return Values(
            temp_fet_c=self.temp_fet_c,
            temp_motor_c=self.temp_motor_c,
            current_motor=current,
            current_in=current * abs(duty),
            current_id=0.0,
            current_iq=current,
            duty=round(duty, 3),
            erpm=float(round(erpm)),
            v_in=self.v_in,
            amp_hours=0.0,
            amp_hours_charged=0.0,
            watt_hours=0.0,
            watt_hours_charged=0.0,
            tachometer=self._tacho,
            tachometer_abs=self._tacho_abs,
            fault_code=0,
            pid_pos_deg=0.0,
            controller_id=self.controller_id,
            temp_mos1_c=self.temp_fet_c,
            temp_mos2_c=self.temp_fet_c,
            temp_mos3_c=self.temp_fet_c,
            vd=0.0,
            vq=0.0,
            timeout=self.timed_out,
            kill_switch=False,
            has_status=self.include_status_byte,
        )

    def _status_frame(self, packet: CanPacketId) -> CanFrame:
        v = self.values()
        cid = self.controller_id
        status: can_codec.StatusFrame
        if packet is CanPacketId.STATUS:
            status = can_codec.Status1(cid, v.erpm, v.current_motor, v.duty)
        elif packet is CanPacketId.STATUS_2:
            status = can_codec.Status2(cid, v.amp_hours, v.amp_hours_charged)
        elif packet is CanPacketId.STATUS_3:
            status = can_codec.Status3(cid, v.watt_hours, v.watt_hours_charged)
        elif packet is CanPacketId.STATUS_4:
            status = can_codec.Status4(
                cid, v.temp_fet_c, v.temp_motor_c, v.current_in, v.pid_pos_deg
            )
        elif packet is CanPacketId.STATUS_5:
            status = can_codec.Status5(cid, v.tachometer, v.v_in)
        elif packet is CanPacketId.STATUS_6:
            status = can_codec.Status6(cid, 0.0, 0.0, 0.0, 0.0)
        else:
            raise ValueError(f"{packet!r} is not a STATUS packet")
        return can_codec.encode_status(status)


# --------------------------------------------------------------------------- pty


@dataclass
class _PtyCounters:
    opens: int = 0
    unplugs: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    tx_dropped: int = 0


class SimVescPty:
    """The simulated VESC on the master end of a pty.

    :meth:`open` makes a new pty (raw mode) and, when ``link`` is given, points that
    symlink at its slave, as udev does for ``/dev/vesc``. :meth:`unplug` closes the pty
    and removes the link, so the driver's reads fail and its reopen attempts find no
    device; :meth:`open` again is the replug (a new pty, the link re-pointed).
    :meth:`run` serves the current pty until cancelled.
    """

    def __init__(self, core: SimVesc, link: str | os.PathLike[str] | None = None) -> None:
        self.core = core
        self.link = Path(link) if link is not None else None
        self.slave_name: str | None = None
        self.counters = _PtyCounters()
        self._master: int | None = None
        self._slave: int | None = None
        self._changed: anyio.Event | None = None
        self._closing_master: int | None = None

    @property
    def path(self) -> str:
        """What the driver should open: the link if any, else the slave's name."""
        if self.link is not None:
            return str(self.link)
        if self.slave_name is None:
            raise RuntimeError("the pty is not open")
        return self.slave_name

    @property
    def is_open(self) -> bool:
        """True between :meth:`open` and :meth:`unplug`."""
        return self._master is not None

    def open(self) -> str:
        """Create a new pty (the replug); return the path the driver should open."""
        if self._master is not None:
            raise RuntimeError("already open")
        master, slave = os.openpty()
        # Raw mode on the slave, so no byte is echoed or translated before the driver
        # opens it (pyserial sets raw mode too, once it does).
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_name = os.ttyname(slave)
        self.core.unframer.reset()
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.slave_name)
            os.replace(tmp, self.link)  # atomic re-point
        self.counters.opens += 1
        self._wake()
        return self.path

    def unplug(self) -> None:
        """Close the pty and remove the link: the device vanishes."""
        master, slave = self._master, self._slave
        self._master = self._slave = None
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        if master is not None:
            # Wake a run() waiting on it before the fd number can be reused.
            with contextlib.suppress(RuntimeError):
                anyio.notify_closing(master)
            os.close(master)
        if slave is not None:
            os.close(slave)
        self.counters.unplugs += 1
        self._wake()

    def _wake(self) -> None:
        if self._changed is not None:
            self._changed.set()

    async def run(self, poll_interval: float = 0.01) -> None:
        """Serve the pty: read host bytes, answer, apply the timeout. Until cancelled."""
        try:
            while True:
                master = self._master
                if master is None:
                    self._changed = anyio.Event()
                    with anyio.move_on_after(poll_interval):
                        await self._changed.wait()
                    self.core.poll(anyio.current_time())
                    continue
                data = b""
                with anyio.move_on_after(poll_interval):
                    try:
                        await anyio.wait_readable(master)
                    except (anyio.ClosedResourceError, OSError):
                        continue
                    try:
                        data = os.read(master, 4096)
                    except BlockingIOError:
                        data = b""
                    except OSError:
                        # EIO: no slave end; only when the pty is being torn down.
                        data = b""
                now = anyio.current_time()
                self.core.poll(now)
                if data and self._master == master:
                    self.counters.bytes_in += len(data)
                    reply = self.core.handle_bytes(data, now)
                    if reply:
                        self._write(master, reply)
        finally:
            if self._master is not None:
                self.unplug()

    def _write(self, master: int, data: bytes) -> None:
        try:
            n = os.write(master, data)
        except BlockingIOError:
            n = 0
        except OSError:
            n = 0
        self.counters.bytes_out += n
        if n < len(data):
            # The host is not reading; a real USB CDC device drops too.
            self.counters.tx_dropped += len(data) - n


# --------------------------------------------------------------------------- CAN


@dataclass
class SimVescCan:
    """The simulated VESC on a python-can bus (e.g. ``can.Bus(interface="virtual")``).

    :meth:`run` receives SET_* and PROCESS_SHORT_BUFFER frames for the controller id,
    and sends the STATUS frames at their rates, until cancelled.
    """

    core: SimVesc
    bus: can.BusABC
    poll_interval: float = 0.002
    send_errors: int = field(default=0)

    async def run(self) -> None:
        """Serve the bus until cancelled (the bus is not shut down here)."""
        bus = self.bus
        while True:
            while True:
                msg = bus.recv(0)
                if msg is None:
                    break
                if msg.is_extended_id and not msg.is_error_frame and not msg.is_remote_frame:
                    self.core.handle_can(msg.arbitration_id, bytes(msg.data), anyio.current_time())
            for fr in self.core.poll(anyio.current_time()):
                try:
                    bus.send(
                        can.Message(
                            arbitration_id=fr.arbitration_id, data=fr.data, is_extended_id=True
                        )
                    )
                except can.CanError:
                    self.send_errors += 1
            await anyio.sleep(self.poll_interval)
