"""The VESC CAN protocol (pure): extended ids, SET_* frames, STATUS 1-6.

Verified against vedderb/bldc ``comm/comm_can.c`` (see shared/reference/vesc.md §3):

- the 29-bit extended id is ``controller_id | (packet_id << 8)``, 255 = broadcast;
- SET_* payloads are big-endian i32 with the serial scales, and every one of them
  resets the VESC's command timeout;
- there is no servo frame: a COMM packet of at most 6 bytes goes in
  CAN_PACKET_PROCESS_SHORT_BUFFER as ``[sender_id, mode, packet...]``, mode 0 asking
  for a reply and mode 2 for none;
- STATUS frames are off by default on the VESC (msgs_r1 = r2 = 0) and must be enabled
  in its app configuration.

The codec works on ``CanFrame`` tuples, so it does not depend on python-can.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import NamedTuple

from drivers.vesc import protocol

__all__ = [
    "BROADCAST_ID",
    "DEFAULT_SENDER_ID",
    "CanFrame",
    "CanPacketId",
    "DecodedCanCommand",
    "ShortBufferMode",
    "Status1",
    "Status2",
    "Status3",
    "Status4",
    "Status5",
    "Status6",
    "StatusFrame",
    "decode_can_command",
    "decode_status",
    "encode_can_servo",
    "encode_can_set_current",
    "encode_can_set_current_brake",
    "encode_can_set_duty",
    "encode_can_set_handbrake",
    "encode_can_set_pos",
    "encode_can_set_rpm",
    "encode_can_short_buffer",
    "encode_status",
    "make_id",
    "split_id",
]

BROADCAST_ID = 255
#: The sender id the host puts in PROCESS_SHORT_BUFFER frames (the reference vector).
DEFAULT_SENDER_ID = 0xFE


class CanPacketId(enum.IntEnum):
    """CAN_PACKET_ID values (datatypes.h) used by this driver."""

    SET_DUTY = 0
    SET_CURRENT = 1
    SET_CURRENT_BRAKE = 2
    SET_RPM = 3
    SET_POS = 4
    FILL_RX_BUFFER = 5
    FILL_RX_BUFFER_LONG = 6
    PROCESS_RX_BUFFER = 7
    PROCESS_SHORT_BUFFER = 8
    STATUS = 9
    SET_CURRENT_REL = 10
    SET_CURRENT_HANDBRAKE = 12
    STATUS_2 = 14
    STATUS_3 = 15
    STATUS_4 = 16
    PING = 17
    PONG = 18
    STATUS_5 = 27
    STATUS_6 = 58


class ShortBufferMode(enum.IntEnum):
    """The ``commands_send`` byte of PROCESS_SHORT_BUFFER."""

    REPLY = 0
    NO_REPLY = 2


class CanFrame(NamedTuple):
    """An extended-id CAN frame: 29-bit ``arbitration_id`` and up to 8 data bytes."""

    arbitration_id: int
    data: bytes


def _check_controller(controller_id: int) -> None:
    if not isinstance(controller_id, int) or not 0 <= controller_id <= 255:
        raise ValueError(f"controller_id must be 0..255, got {controller_id!r}")


def make_id(controller_id: int, packet: int) -> int:
    """The extended id ``controller_id | (packet << 8)``."""
    _check_controller(controller_id)
    if not 0 <= packet <= 0x1FFFFF:
        raise ValueError(f"packet id out of range: {packet}")
    return controller_id | (int(packet) << 8)


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(controller_id, packet_id) of an extended id."""
    return arbitration_id & 0xFF, (arbitration_id >> 8) & 0x1FFFFF


_I32 = struct.Struct(">i")
_I16 = struct.Struct(">h")
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
_I16_MIN, _I16_MAX = -(2**15), 2**15 - 1


# The same checked scaling as the serial payloads (one definition, in protocol).
_scaled = protocol.scaled_int


def _set_frame(
    controller_id: int, packet: CanPacketId, name: str, value: float, scale: float
) -> CanFrame:
    return CanFrame(
        make_id(controller_id, packet), _I32.pack(_scaled(name, value, scale, _I32_MIN, _I32_MAX))
    )


def encode_can_set_duty(controller_id: int, duty: float) -> CanFrame:
    """CAN_PACKET_SET_DUTY: duty in [-1, 1], i32 x 1e5."""
    frame = _set_frame(controller_id, CanPacketId.SET_DUTY, "duty", duty, 1e5)
    if not -1.0 <= duty <= 1.0:
        raise ValueError(f"duty={duty!r} is outside [-1, 1]")
    return frame


def encode_can_set_current(controller_id: int, amps: float) -> CanFrame:
    """CAN_PACKET_SET_CURRENT: motor current in A, i32 x 1e3."""
    return _set_frame(controller_id, CanPacketId.SET_CURRENT, "current", amps, 1e3)


def encode_can_set_current_brake(controller_id: int, amps: float) -> CanFrame:
    """CAN_PACKET_SET_CURRENT_BRAKE: brake current in A (>= 0), i32 x 1e3."""
    frame = _set_frame(controller_id, CanPacketId.SET_CURRENT_BRAKE, "brake current", amps, 1e3)
    if amps < 0:
        raise ValueError(f"brake current={amps!r} must be >= 0")
    return frame


def encode_can_set_rpm(controller_id: int, erpm: float) -> CanFrame:
    """CAN_PACKET_SET_RPM: ERPM, i32."""
    return _set_frame(controller_id, CanPacketId.SET_RPM, "erpm", erpm, 1.0)


def encode_can_set_pos(controller_id: int, deg: float) -> CanFrame:
    """CAN_PACKET_SET_POS: position in degrees, i32 x 1e6."""
    return _set_frame(controller_id, CanPacketId.SET_POS, "position", deg, 1e6)


def encode_can_set_handbrake(controller_id: int, amps: float) -> CanFrame:
    """CAN_PACKET_SET_CURRENT_HANDBRAKE: handbrake current in A (>= 0), i32 x 1e3."""
    frame = _set_frame(
        controller_id, CanPacketId.SET_CURRENT_HANDBRAKE, "handbrake current", amps, 1e3
    )
    if amps < 0:
        raise ValueError(f"handbrake current={amps!r} must be >= 0")
    return frame


def encode_can_short_buffer(
    controller_id: int,
    packet: bytes | bytearray,
    *,
    sender_id: int = DEFAULT_SENDER_ID,
    mode: ShortBufferMode = ShortBufferMode.NO_REPLY,
) -> CanFrame:
    """CAN_PACKET_PROCESS_SHORT_BUFFER carrying a COMM packet of 1..6 bytes."""
    _check_controller(sender_id)
    if not 1 <= len(packet) <= 6:
        raise ValueError(f"a short buffer carries 1..6 bytes, got {len(packet)}")
    return CanFrame(
        make_id(controller_id, CanPacketId.PROCESS_SHORT_BUFFER),
        bytes((sender_id, int(mode))) + bytes(packet),
    )


def encode_can_servo(
    controller_id: int, pos: float, *, sender_id: int = DEFAULT_SENDER_ID
) -> CanFrame:
    """The servo over CAN: COMM_SET_SERVO_POS in a no-reply PROCESS_SHORT_BUFFER."""
    return encode_can_short_buffer(
        controller_id, protocol.encode_set_servo_pos(pos), sender_id=sender_id
    )


@dataclass(frozen=True)
class DecodedCanCommand:
    """A host-to-VESC CAN frame, decoded (what the simulated VESC receives).

    For SET_* ``value`` is in the serial units; for PROCESS_SHORT_BUFFER ``inner`` is
    the COMM packet, ``sender_id`` and ``mode`` its header.
    """

    controller_id: int
    packet: CanPacketId
    value: float | None = None
    inner: bytes | None = None
    sender_id: int | None = None
    mode: int | None = None


_SET_SCALES: dict[int, float] = {
    CanPacketId.SET_DUTY: 1e5,
    CanPacketId.SET_CURRENT: 1e3,
    CanPacketId.SET_CURRENT_BRAKE: 1e3,
    CanPacketId.SET_RPM: 1.0,
    CanPacketId.SET_POS: 1e6,
    CanPacketId.SET_CURRENT_HANDBRAKE: 1e3,
}


def decode_can_command(arbitration_id: int, data: bytes | bytearray) -> DecodedCanCommand:
    """Decode a SET_* or PROCESS_SHORT_BUFFER frame; raises VescDecodeError."""
    controller_id, packet_id = split_id(arbitration_id)
    try:
        packet = CanPacketId(packet_id)
    except ValueError:
        raise protocol.VescDecodeError(f"unsupported CAN packet id {packet_id}") from None
    scale = _SET_SCALES.get(packet)
    if scale is not None:
        if len(data) < 4:
            raise protocol.VescDecodeError(f"{packet.name}: need 4 bytes, got {len(data)}")
        return DecodedCanCommand(controller_id, packet, _I32.unpack_from(data, 0)[0] / scale)
    if packet is CanPacketId.PROCESS_SHORT_BUFFER:
        if len(data) < 3:
            raise protocol.VescDecodeError(f"PROCESS_SHORT_BUFFER: need 3 bytes, got {len(data)}")
        return DecodedCanCommand(
            controller_id, packet, inner=bytes(data[2:]), sender_id=data[0], mode=data[1]
        )
    raise protocol.VescDecodeError(f"{packet.name} is not a command this codec decodes")


# --------------------------------------------------------------------------- STATUS


@dataclass(frozen=True)
class Status1:
    """CAN_PACKET_STATUS: ERPM, motor current (A), duty."""

    controller_id: int
    erpm: float
    current_motor: float
    duty: float


@dataclass(frozen=True)
class Status2:
    """CAN_PACKET_STATUS_2: Ah drawn and charged."""

    controller_id: int
    amp_hours: float
    amp_hours_charged: float


@dataclass(frozen=True)
class Status3:
    """CAN_PACKET_STATUS_3: Wh drawn and charged."""

    controller_id: int
    watt_hours: float
    watt_hours_charged: float


@dataclass(frozen=True)
class Status4:
    """CAN_PACKET_STATUS_4: FET and motor temperature (degC), input current, PID pos."""

    controller_id: int
    temp_fet_c: float
    temp_motor_c: float
    current_in: float
    pid_pos_deg: float


@dataclass(frozen=True)
class Status5:
    """CAN_PACKET_STATUS_5: tachometer (motor steps, signed) and input voltage."""

    controller_id: int
    tachometer: int
    v_in: float


@dataclass(frozen=True)
class Status6:
    """CAN_PACKET_STATUS_6: ADC1..3 (V) and the PPM input, each float16 x 1e3."""

    controller_id: int
    adc1: float
    adc2: float
    adc3: float
    ppm: float


StatusFrame = Status1 | Status2 | Status3 | Status4 | Status5 | Status6

_STATUS1 = struct.Struct(">ihh")
_II = struct.Struct(">ii")
_HHHH = struct.Struct(">hhhh")
_STATUS5 = struct.Struct(">ih")
_STATUS5_TX = struct.Struct(">ihh")  # the firmware appends a reserved i16 (0)


def decode_status(arbitration_id: int, data: bytes | bytearray) -> StatusFrame | None:
    """Decode a STATUS 1-6 frame; None if the id is not a STATUS packet.

    Raises VescDecodeError when a STATUS frame is too short.
    """
    cid, packet = split_id(arbitration_id)
    try:
        if packet == CanPacketId.STATUS:
            erpm, cur, duty = _STATUS1.unpack_from(data, 0)
            return Status1(cid, float(erpm), cur / 10.0, duty / 1000.0)
        if packet == CanPacketId.STATUS_2:
            a, b = _II.unpack_from(data, 0)
            return Status2(cid, a / 1e4, b / 1e4)
        if packet == CanPacketId.STATUS_3:
            a, b = _II.unpack_from(data, 0)
            return Status3(cid, a / 1e4, b / 1e4)
        if packet == CanPacketId.STATUS_4:
            t_fet, t_mot, i_in, pid = _HHHH.unpack_from(data, 0)
            return Status4(cid, t_fet / 10.0, t_mot / 10.0, i_in / 10.0, pid / 50.0)
        if packet == CanPacketId.STATUS_5:
            tacho, v_in = _STATUS5.unpack_from(data, 0)
            return Status5(cid, tacho, v_in / 10.0)
        if packet == CanPacketId.STATUS_6:
            a1, a2, a3, ppm = _HHHH.unpack_from(data, 0)
            return Status6(cid, a1 / 1e3, a2 / 1e3, a3 / 1e3, ppm / 1e3)
    except struct.error:
        raise protocol.VescDecodeError(
            f"STATUS packet {packet} too short: {len(data)} bytes"
        ) from None
    return None


def encode_status(status: StatusFrame) -> CanFrame:
    """Encode a STATUS frame as the VESC sends it (for the simulated VESC and tests)."""

    def i16(name: str, x: float, s: float) -> int:
        return _scaled(name, x, s, _I16_MIN, _I16_MAX)

    def i32(name: str, x: float, s: float) -> int:
        return _scaled(name, x, s, _I32_MIN, _I32_MAX)

    s = status
    cid = s.controller_id
    if isinstance(s, Status1):
        data = _STATUS1.pack(
            i32("erpm", s.erpm, 1), i16("current", s.current_motor, 10), i16("duty", s.duty, 1000)
        )
        return CanFrame(make_id(cid, CanPacketId.STATUS), data)
    if isinstance(s, Status2):
        data = _II.pack(i32("Ah", s.amp_hours, 1e4), i32("Ah charged", s.amp_hours_charged, 1e4))
        return CanFrame(make_id(cid, CanPacketId.STATUS_2), data)
    if isinstance(s, Status3):
        data = _II.pack(i32("Wh", s.watt_hours, 1e4), i32("Wh charged", s.watt_hours_charged, 1e4))
        return CanFrame(make_id(cid, CanPacketId.STATUS_3), data)
    if isinstance(s, Status4):
        data = _HHHH.pack(
            i16("temp_fet", s.temp_fet_c, 10),
            i16("temp_motor", s.temp_motor_c, 10),
            i16("current_in", s.current_in, 10),
            i16("pid_pos", s.pid_pos_deg, 50),
        )
        return CanFrame(make_id(cid, CanPacketId.STATUS_4), data)
    if isinstance(s, Status5):
        data = _STATUS5_TX.pack(i32("tachometer", s.tachometer, 1), i16("v_in", s.v_in, 10), 0)
        return CanFrame(make_id(cid, CanPacketId.STATUS_5), data)
    data = _HHHH.pack(
        i16("adc1", s.adc1, 1e3),
        i16("adc2", s.adc2, 1e3),
        i16("adc3", s.adc3, 1e3),
        i16("ppm", s.ppm, 1e3),
    )
    return CanFrame(make_id(cid, CanPacketId.STATUS_6), data)
