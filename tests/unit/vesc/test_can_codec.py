"""The VESC CAN codec: the reference's ids and payloads, STATUS round trips."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.vesc import can_codec
from drivers.vesc.can_codec import (
    CanFrame,
    CanPacketId,
    Status1,
    Status2,
    Status3,
    Status4,
    Status5,
    Status6,
    decode_can_command,
    decode_status,
    encode_status,
    make_id,
    split_id,
)
from drivers.vesc.protocol import VescDecodeError


def test_reference_vectors() -> None:
    assert can_codec.encode_can_set_duty(1, 0.1) == CanFrame(0x00000001, bytes.fromhex("00002710"))
    assert can_codec.encode_can_set_rpm(1, 1000) == CanFrame(0x00000301, bytes.fromhex("000003e8"))
    assert can_codec.encode_can_servo(1, 0.5) == CanFrame(0x00000801, bytes.fromhex("fe020c01f4"))


def test_ids() -> None:
    assert make_id(42, CanPacketId.SET_RPM) == (3 << 8) | 42
    assert split_id(make_id(7, CanPacketId.STATUS_6)) == (7, 58)
    assert [
        p.value
        for p in (
            CanPacketId.STATUS,
            CanPacketId.STATUS_2,
            CanPacketId.STATUS_3,
            CanPacketId.STATUS_4,
            CanPacketId.STATUS_5,
            CanPacketId.STATUS_6,
        )
    ] == [9, 14, 15, 16, 27, 58]
    with pytest.raises(ValueError):
        make_id(256, 3)


def test_set_frames_scaling_and_rejects() -> None:
    assert can_codec.encode_can_set_current(5, -2.5).data == struct.pack(">i", -2500)
    assert can_codec.encode_can_set_current_brake(5, 20).data == struct.pack(">i", 20000)
    assert can_codec.encode_can_set_current_brake(5, 20).arbitration_id == 0x205
    assert can_codec.encode_can_set_pos(5, 90).data == struct.pack(">i", 90_000_000)
    assert can_codec.encode_can_set_handbrake(5, 1).arbitration_id == (12 << 8) | 5
    bads: list[Callable[[], object]] = [
        lambda: can_codec.encode_can_set_rpm(1, math.nan),
        lambda: can_codec.encode_can_set_duty(1, 1.2),
        lambda: can_codec.encode_can_set_current_brake(1, -1),
        lambda: can_codec.encode_can_servo(1, 40.0),
        lambda: can_codec.encode_can_short_buffer(1, b"1234567"),
    ]
    for bad in bads:
        with pytest.raises(ValueError):
            bad()


def test_short_buffer_reply_mode() -> None:
    fr = can_codec.encode_can_short_buffer(
        3, b"\x04", sender_id=9, mode=can_codec.ShortBufferMode.REPLY
    )
    assert fr == CanFrame((8 << 8) | 3, b"\x09\x00\x04")
    cmd = decode_can_command(*fr)
    assert (cmd.sender_id, cmd.mode, cmd.inner) == (9, 0, b"\x04")


def test_decode_commands() -> None:
    cmd = decode_can_command(*can_codec.encode_can_set_rpm(1, -1234))
    assert (cmd.controller_id, cmd.packet, cmd.value) == (1, CanPacketId.SET_RPM, -1234.0)
    with pytest.raises(VescDecodeError):
        decode_can_command(make_id(1, CanPacketId.SET_RPM), b"\x00\x01")
    with pytest.raises(VescDecodeError):
        decode_can_command(make_id(1, CanPacketId.STATUS), b"\x00" * 8)


def test_status_layouts_by_hand() -> None:
    data = struct.pack(">ihh", -4614, 123, -456)
    assert decode_status(make_id(2, 9), data) == Status1(2, -4614.0, 12.3, -0.456)
    data5 = struct.pack(">ihh", 98765, 121, 0)
    assert decode_status(make_id(2, 27), data5) == Status5(2, 98765, 12.1)
    data4 = struct.pack(">hhhh", 315, 280, -15, 500)
    assert decode_status(make_id(2, 16), data4) == Status4(2, 31.5, 28.0, -1.5, 10.0)
    assert decode_status(make_id(2, CanPacketId.SET_RPM), b"\x00" * 4) is None
    with pytest.raises(VescDecodeError):
        decode_status(make_id(2, 9), b"\x00" * 5)


STATUSES = [
    Status1(1, 20620.0, 12.3, 0.065),
    Status2(1, 1.2345, 0.0001),
    Status3(1, 15.4321, 2.0),
    Status4(1, 31.4, -5.2, 3.3, 12.5),
    Status5(1, -123456, 12.3),
    Status6(1, 1.234, 0.0, 3.3, 0.5),
]


@pytest.mark.parametrize("status", STATUSES)
def test_status_round_trip(status: can_codec.StatusFrame) -> None:
    fr = encode_status(status)
    assert len(fr.data) == 8
    assert decode_status(*fr) == status


@given(st.integers(-(2**31), 2**31 - 1), st.integers(-32768, 32767), st.integers(-32768, 32767))
@settings(max_examples=150)
def test_status1_property(erpm: int, cur: int, duty: int) -> None:
    s = decode_status(make_id(0, 9), struct.pack(">ihh", erpm, cur, duty))
    assert s == Status1(0, float(erpm), cur / 10, duty / 1000)
    assert encode_status(s).data == struct.pack(">ihh", erpm, cur, duty)
