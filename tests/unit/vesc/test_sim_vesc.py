"""The simulated VESC's pure core, driven in lockstep (no I/O, time passed in)."""

from __future__ import annotations

import pytest

from drivers.sim.vesc import SimVesc
from drivers.vesc import can_codec, protocol
from drivers.vesc.can_codec import CanPacketId
from drivers.vesc.protocol import Unframer, frame


def timed_out(sim: SimVesc) -> bool:
    # A function, so the type checker does not narrow the attribute across calls.
    return sim.timed_out


def replies(data: bytes) -> list[bytes]:
    return Unframer().feed(data)


def test_handshake_and_values_from_motion() -> None:
    sim = SimVesc(controller_id=3)
    (fw,) = replies(sim.handle_bytes(frame(protocol.encode_fw_version()), 0.0))
    info = protocol.decode_fw_version(fw)
    assert info.version == (6, 5) and info.hw_name == "60"

    sim.set_motion(speed=1.0, distance=0.0)
    sim.set_motion(speed=1.0, distance=2.0)
    sim.set_motion(speed=-1.0, distance=1.0)
    (vals,) = replies(sim.handle_bytes(frame(protocol.encode_get_values()), 0.1))
    v = protocol.decode_values(vals)
    assert v.erpm == -4614.0
    assert v.tachometer == sim.conversion.distance_to_tachometer(1.0)
    t1, t2 = (sim.conversion.distance_to_tachometer(d) for d in (1.0, 2.0))
    assert v.tachometer_abs == t2 + (t2 - t1)  # |0 -> 2 m| + |2 m -> 1 m| in steps
    assert v.v_in == 12.0 and v.controller_id == 3 and v.fault == "FAULT_CODE_NONE"
    assert not v.timeout


def test_commands_and_servo_clamp() -> None:
    sim = SimVesc()
    sim.handle_bytes(
        frame(protocol.encode_set_rpm(2000)) + frame(protocol.encode_set_servo_pos(1.7)), 1.0
    )
    assert (sim.mode, sim.commanded_erpm, sim.servo) == ("rpm", 2000.0, 1.0)
    assert sim.commanded_speed == pytest.approx(2000 / 4614)
    assert sim.last_command_time == 1.0
    sim.handle_bytes(frame(protocol.encode_set_current_brake(12.5)), 1.1)
    assert (sim.mode, sim.brake_current, sim.commanded_erpm) == ("brake", 12.5, 0.0)
    sim.handle_bytes(frame(protocol.encode_set_duty(-0.25)), 1.2)
    assert (sim.mode, sim.duty) == ("duty", -0.25)
    sim.handle_bytes(frame(protocol.encode_forward_can(0, protocol.encode_set_rpm(300))), 1.3)
    assert (sim.mode, sim.commanded_erpm) == ("rpm", 300.0)
    sim.handle_bytes(frame(protocol.encode_forward_can(9, protocol.encode_set_rpm(999))), 1.4)
    assert sim.commanded_erpm == 300.0 and sim.counters.forwarded_ignored == 1


def test_firmware_timeout() -> None:
    sim = SimVesc(timeout=1.0, timeout_brake_current=0.0)
    sim.handle_bytes(
        frame(protocol.encode_set_rpm(3000)) + frame(protocol.encode_set_servo_pos(0.3)), 0.0
    )
    # Servo and GET_VALUES do not reset the timeout.
    sim.handle_bytes(frame(protocol.encode_set_servo_pos(0.4)), 0.6)
    sim.handle_bytes(frame(protocol.encode_get_values()), 0.9)
    sim.poll(1.0)
    assert sim.mode == "rpm" and not timed_out(sim)
    sim.poll(1.01)
    assert timed_out(sim) and sim.mode == "timeout"
    assert sim.commanded_erpm == 0.0 and sim.brake_current == 0.0
    assert sim.servo == 0.4  # the servo holds
    (vals,) = replies(sim.handle_bytes(frame(protocol.encode_get_values()), 1.05))
    assert protocol.decode_values(vals).timeout
    # A new command clears it.
    sim.handle_bytes(frame(protocol.encode_set_rpm(100)), 1.1)
    assert not timed_out(sim) and sim.mode == "rpm"
    # ALIVE keeps it alive.
    for t in (1.8, 2.6, 3.4):
        sim.handle_bytes(frame(protocol.encode_alive()), t)
        sim.poll(t + 0.05)
    assert not timed_out(sim) and sim.commanded_erpm == 100.0
    assert sim.counters.timeouts == 1


def test_502_reply_and_mute_and_garbage() -> None:
    sim = SimVesc(include_status_byte=False)
    (vals,) = replies(sim.handle_bytes(frame(protocol.encode_get_values()), 0.0))
    assert len(vals) == 73 and not protocol.decode_values(vals).has_status
    sim.mute = True
    assert sim.handle_bytes(frame(protocol.encode_get_values()), 0.1) == b""
    sim.mute = False
    sim.garbage = b"\x55\x02\x00"
    u = Unframer()
    assert len(u.feed(sim.handle_bytes(frame(protocol.encode_get_values()), 0.2))) == 1
    assert u.garbage > 0


def test_counts_crc_errors_and_unknown() -> None:
    sim = SimVesc()
    bad = bytearray(frame(protocol.encode_set_rpm(5)))
    bad[-2] ^= 1
    sim.handle_bytes(bytes(bad) + b"\xff\xfe", 0.0)
    assert sim.unframer.bad_crc == 1 and sim.unframer.bad_start >= 2
    sim.handle_bytes(frame(b"\x63") + frame(b"\x08\x00"), 0.0)
    assert sim.counters.unknown_commands == 1 and sim.counters.malformed == 1
    assert sim.mode == "none"


def test_can_commands_and_status_rates() -> None:
    sim = SimVesc(controller_id=7, can_rate1_hz=50.0, can_rate2_hz=5.0)
    sim.handle_can(*can_codec.encode_can_set_rpm(7, 4614), 0.0)
    sim.handle_can(*can_codec.encode_can_servo(7, 0.6), 0.0)
    sim.handle_can(*can_codec.encode_can_set_rpm(8, 9999), 0.0)  # another VESC's
    assert (sim.commanded_erpm, sim.servo) == (4614.0, 0.6)
    assert sim.counters.can_ignored == 1
    sim.set_motion(1.0, 0.5)
    frames = []
    t = 0.0
    while t < 1.0 - 1e-9:
        frames += sim.poll(t)
        t += 0.001
    kinds = [can_codec.split_id(f.arbitration_id)[1] for f in frames]
    assert kinds.count(CanPacketId.STATUS) == 50
    assert kinds.count(CanPacketId.STATUS_5) == 50
    assert kinds.count(CanPacketId.STATUS_4) == 5
    s1 = can_codec.decode_status(*frames[0])
    assert isinstance(s1, can_codec.Status1) and s1.erpm == 4614.0
    # Timeout over CAN too: no SET_* for 1 s.
    sim.poll(1.01)
    assert timed_out(sim) and sim.commanded_erpm == 0.0 and sim.servo == 0.6


def test_on_command_callback() -> None:
    seen: list[tuple[str, float]] = []
    sim = SimVesc(on_command=lambda s, now: seen.append((s.mode, now)))
    sim.handle_bytes(frame(protocol.encode_set_rpm(1)), 0.5)
    assert seen == [("rpm", 0.5)]
