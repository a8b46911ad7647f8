"""Velodyne position packets (UDP port 8308, 512 bytes): timestamp, PPS, GPRMC.

Payload offsets (VLP-16 manual): 198 = uint32 LE us past the hour, 202 = PPS status
(0 absent, 1 synchronising, 2 locked, 3 error), 206 = the NMEA $GPRMC sentence,
NUL-padded. Older sensors (HDL-32E) leave the PPS byte 0 and the NMEA empty when no
GPS is connected. Pure and synchronous, with the same error contract as the data
packet codec: only ``VelodyneDecodeError`` escapes ``decode_position_packet``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Literal

from drivers.velodyne.codec import BytesLike, VelodyneDecodeError

__all__ = [
    "POSITION_PACKET_SIZE",
    "Gprmc",
    "PositionPacket",
    "decode_position_packet",
    "encode_position_packet",
]

POSITION_PACKET_SIZE = 512
_TS_OFFSET = 198
_PPS_OFFSET = 202
_NMEA_OFFSET = 206

PpsStatus = Literal["absent", "synchronizing", "locked", "error", "unknown"]
_PPS_NAMES: dict[int, PpsStatus] = {0: "absent", 1: "synchronizing", 2: "locked", 3: "error"}


@dataclass(frozen=True)
class Gprmc:
    """The fields of a $GPRMC sentence that matter for time and place.

    ``latitude``/``longitude`` are degrees (north/east positive), None when empty;
    ``valid`` is the status field ("A" = valid fix); ``checksum_ok`` is False when
    the sentence's ``*hh`` checksum is missing or wrong.
    """

    utc_time: str  # hhmmss[.ss]
    valid: bool
    latitude: float | None
    longitude: float | None
    speed_knots: float | None
    course_deg: float | None
    date: str  # ddmmyy
    checksum_ok: bool


@dataclass(frozen=True)
class PositionPacket:
    """A decoded position packet."""

    timestamp_us: int  # us past the hour
    pps_byte: int
    nmea: str  # the sentence without padding and line ending, "" if none
    gprmc: Gprmc | None  # parsed when ``nmea`` is a $GPRMC sentence

    @property
    def pps(self) -> PpsStatus:
        """The PPS status by name."""
        return _PPS_NAMES.get(self.pps_byte, "unknown")


def _float(field: str) -> float | None:
    try:
        return float(field) if field else None
    except ValueError:
        return None


def _coord(value: str, hemi: str, degree_digits: int) -> float | None:
    if len(value) <= degree_digits:
        return None
    try:
        deg = int(value[:degree_digits]) + float(value[degree_digits:]) / 60.0
    except ValueError:
        return None
    return -deg if hemi in ("S", "W") else deg


def parse_gprmc(sentence: str) -> Gprmc | None:
    """Parse a $GPRMC (or $GNRMC) sentence; None if it is not one."""
    if not sentence.startswith(("$GPRMC", "$GNRMC")):
        return None
    body, star, check = sentence[1:].partition("*")
    checksum_ok = False
    if star and len(check) >= 2:
        calc = 0
        for ch in body.encode("ascii", "replace"):
            calc ^= ch
        try:
            checksum_ok = int(check[:2], 16) == calc
        except ValueError:
            checksum_ok = False
    f = body.split(",")
    f += [""] * (10 - len(f))
    return Gprmc(
        utc_time=f[1],
        valid=f[2] == "A",
        latitude=_coord(f[3], f[4], 2),
        longitude=_coord(f[5], f[6], 3),
        speed_knots=_float(f[7]),
        course_deg=_float(f[8]),
        date=f[9],
        checksum_ok=checksum_ok,
    )


def decode_position_packet(payload: BytesLike) -> PositionPacket:
    """Decode a 512-byte position packet."""
    try:
        size = len(payload)
    except Exception as exc:
        raise VelodyneDecodeError(f"payload is not bytes: {type(payload).__name__}") from exc
    if size != POSITION_PACKET_SIZE:
        hint = " (1206 bytes is a data packet, port 2368)" if size == 1206 else ""
        raise VelodyneDecodeError(
            f"position packet must be {POSITION_PACKET_SIZE} bytes, got {size}{hint}"
        )
    try:
        data = bytes(payload)
        ts = struct.unpack_from("<I", data, _TS_OFFSET)[0]
        pps = data[_PPS_OFFSET]
        raw = data[_NMEA_OFFSET:].split(b"\x00", 1)[0]
        nmea = raw.decode("ascii", "replace").strip()
        return PositionPacket(timestamp_us=ts, pps_byte=pps, nmea=nmea, gprmc=parse_gprmc(nmea))
    except Exception as exc:  # the contract: nothing but VelodyneDecodeError escapes
        raise VelodyneDecodeError(f"undecodable position packet: {exc!r}") from exc


def encode_position_packet(timestamp_us: int, pps_byte: int = 2, nmea: str = "") -> bytes:
    """Build a 512-byte position packet (for the simulator and tests).

    ``nmea`` is written as ASCII followed by CR LF (if not empty) and NUL padding.
    Raises ``ValueError`` if a value does not fit.
    """
    if not 0 <= timestamp_us <= 0xFFFFFFFF:
        raise ValueError("timestamp_us must fit in uint32")
    if not 0 <= pps_byte <= 0xFF:
        raise ValueError("pps_byte must be a byte")
    text = nmea.encode("ascii")
    if text and not text.endswith(b"\r\n"):
        text += b"\r\n"
    if len(text) > POSITION_PACKET_SIZE - _NMEA_OFFSET:
        raise ValueError(f"nmea is longer than {POSITION_PACKET_SIZE - _NMEA_OFFSET} bytes")
    buf = bytearray(POSITION_PACKET_SIZE)
    struct.pack_into("<IB", buf, _TS_OFFSET, timestamp_us, pps_byte)
    buf[_NMEA_OFFSET : _NMEA_OFFSET + len(text)] = text
    return bytes(buf)
