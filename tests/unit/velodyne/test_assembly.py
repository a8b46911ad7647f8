"""Rotation and sector assembly on synthetic streams."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.messages import LaserScan
from drivers.velodyne.assembly import LaserScanProjector, MountPose, RotationAssembler
from drivers.velodyne.codec import decode_packets, encode_packet
from tests.unit.velodyne.synth import packets_per_rotation, room_scene, stream, wall_scene

PPR = packets_per_rotation()  # 75.35 at 600 RPM


def feed_all(
    asm: RotationAssembler, payloads: list[bytes], times, step: int = 1
) -> list[tuple[int, LaserScan]]:
    """Feed ``step`` packets per call; (index of the last packet fed, scan) per output."""
    out = []
    for i in range(0, len(payloads), step):
        for s in asm.feed(payloads[i : i + step], list(times[i : i + step])):
            out.append((min(i + step, len(payloads)) - 1, s))
    return out


def full(scans: list[tuple[int, LaserScan]]) -> list[LaserScan]:
    return [s for _i, s in scans if s.sector is None]


def test_cuts_at_the_wrap_per_point_not_per_packet() -> None:
    # Start mid-rotation; the wrap falls inside packets (blocks are 0.4 deg apart).
    payloads, times = stream(400, start_deg=123.45)
    asm = RotationAssembler(LaserScanProjector(mode="ring"), keep_points=True)
    scans = full(feed_all(asm, payloads, times))
    rots = asm.pop_rotations()
    assert len(scans) == len(rots) == asm.rotations
    turns = (123.45 + 400 / PPR * 360.0) / 360.0
    assert asm.rotations == math.floor(turns) - 1  # the first, partial turn is dropped
    for rot in rots:
        a = np.degrees(rot.azimuth.astype(np.float64))
        assert a[0] < 0.5 and a[-1] > 359.5  # starts right after the cut, ends right before
        assert np.all(np.diff(a) >= 0)  # one turn only: no "double vision"
        assert rot.x.size == pytest.approx(PPR * 384, rel=0.01)
        s = rot.scan
        assert s.oldest < s.stamp <= s.received
        assert s.stamp - s.oldest == pytest.approx(0.1, abs=0.002)  # one turn at 600 RPM
        assert np.all(
            np.isclose(s.ranges[np.isfinite(s.ranges)], 5.0 * math.cos(math.radians(1)), atol=0.01)
        )


def test_cut_angle_is_configurable() -> None:
    payloads, times = stream(300)
    asm = RotationAssembler(cut_angle=math.radians(90.0), keep_points=True)
    feed_all(asm, payloads, times, step=7)
    rots = asm.pop_rotations()
    assert rots
    for rot in rots:
        a = np.degrees(rot.azimuth.astype(np.float64))
        assert a[0] == pytest.approx(90.0, abs=0.3)
        assert a[-1] == pytest.approx(90.0, abs=0.3)
        assert float(np.mod(a - 90.0, 360.0).max()) > 359.5


def test_batching_does_not_change_the_scans() -> None:
    payloads, times = stream(320, start_deg=10.0)
    a = RotationAssembler()
    a.add_sector("left", math.radians(30), math.radians(150))
    b = RotationAssembler()
    b.add_sector("left", math.radians(30), math.radians(150))
    one = [s for _i, s in feed_all(a, payloads, times, step=1)]
    many = [s for _i, s in feed_all(b, payloads, times, step=13)]
    assert [(s.sector, s.seq) for s in one] == [(s.sector, s.seq) for s in many]
    for x, y in zip(one, many, strict=True):
        assert np.array_equal(x.ranges, y.ranges)
        assert (x.stamp, x.oldest, x.received) == pytest.approx((y.stamp, y.oldest, y.received))


def test_a_backlog_read_late_is_stamped_by_the_sensor_clock() -> None:
    # The same stream, read on time, and with a stall: from packet 200 on the reader
    # fell 80 ms behind and took every queued packet at once. The stamps are the
    # sensor's (to within the offset's drift allowance), not the time of the read.
    payloads, times = stream(600)
    late = np.array(times, dtype=np.float64)
    late[200:320] = times[320] + 0.08  # all read together, 80 ms after the last was sent
    late[320:] += 0.08  # and the rest arrives 80 ms late too
    on_time = feed_all(RotationAssembler(), payloads, times)
    stalled = feed_all(RotationAssembler(), payloads, late, step=1)
    a, b = full(on_time), full(stalled)
    assert [s.seq for s in a] == [s.seq for s in b]
    for x, y in zip(a, b, strict=True):
        assert y.stamp == pytest.approx(x.stamp, abs=1e-3)
        assert y.oldest == pytest.approx(x.oldest, abs=1e-3)
    # A scan completed inside the backlog was received when it was read, and its data
    # is older than that by the backlog.
    in_backlog = [(i, s) for i, s in stalled if s.sector is None and 200 <= i < 320]
    assert in_backlog
    for i, scan in in_backlog:
        assert scan.received == late[i]
        assert scan.received - scan.stamp > 0.05


def test_decoded_batches_can_be_fed() -> None:
    payloads, times = stream(200)
    asm = RotationAssembler()
    scans = asm.feed(decode_packets(b"".join(payloads), 200), times)
    assert len(scans) == asm.rotations >= 1


def test_timeout_closes_a_rotation_with_lost_packets() -> None:
    payloads, times = stream(120, start_deg=350.0)  # wraps after ~2 packets
    asm = RotationAssembler(timeout=0.3)
    feed_all(asm, payloads[:60], times[:60])  # then the sensor goes quiet
    t = float(times[59])
    assert asm.poll(t + 0.1) == []
    scans = asm.poll(t + 0.3)
    assert len(scans) == 1 and scans[0].sector is None
    assert not scans[0].complete  # its missing bins read inf: safety must not trust it
    assert asm.rotations_timed_out == 1
    assert asm.poll(t + 1.0) == []  # closed once
    assert scans[0].received == pytest.approx(t)


def test_loss_and_reordering_are_counted() -> None:
    payloads, times = stream(200)
    kept = payloads[:50] + payloads[55:100] + [payloads[101], payloads[100]] + payloads[102:]
    kept_t = list(times[:50]) + list(times[55:100]) + [times[101], times[100]] + list(times[102:])
    asm = RotationAssembler()
    feed_all(asm, kept, kept_t)
    # 100 arrives after 101: reordered (and left out), not lost.
    assert asm.reordered_packets == 1
    assert asm.lost_packets == 5
    assert asm.packets == 200 - 5 - 1


def test_invalid_input_is_counted_not_raised() -> None:
    payloads, _times = stream(10)
    asm = RotationAssembler()
    bad = bytearray(payloads[3])
    bad[0] = 0
    asm.feed([payloads[0], b"short", bytes(bad), payloads[1]], [1.0, 1.1, 1.2, 1.3])
    asm.feed(b"x" * 100, 1.4)
    assert asm.invalid_packets == 3 and asm.packets == 2


def test_sector_scan_arrives_before_the_rotation_ends() -> None:
    payloads, times = stream(400, start_deg=5.0)
    asm = RotationAssembler()
    lo, hi = math.radians(60.0), math.radians(120.0)  # the robot's left
    asm.add_sector("left", lo, hi)
    out = feed_all(asm, payloads, times)
    sectors = [(i, s) for i, s in out if s.sector == "left"]
    rotations = [(i, s) for i, s in out if s.sector is None]
    assert len(sectors) >= len(rotations) >= 3
    for i, s in sectors:
        # Upright sensor, no yaw: robot angle 60..120 deg = sensor azimuth 240..300 deg.
        blk = decode_packets(payloads[i], 1).firing_azimuth.astype(np.float64)
        prev = decode_packets(payloads[i - 1], 1).firing_azimuth.astype(np.float64)
        assert math.degrees(blk.max()) > 300.0  # the packet that completed it is past the end
        assert math.degrees(prev.max()) < 303.0  # ... and came right after the sector's end
        assert s.angle_min == pytest.approx(lo, abs=s.angle_increment)
        assert s.angle_min + (len(s) - 1) * s.angle_increment <= hi + 1e-9
        assert np.all(np.isfinite(s.ranges))
        assert s.oldest < s.stamp <= s.received
        assert s.stamp - s.oldest == pytest.approx(0.1 * 60 / 360, abs=0.004)
    # Each sector scan comes well before the end of the rotation it belongs to.
    for i, _s in sectors[1:]:
        nxt = [j for j, _r in rotations if j >= i]
        if nxt:
            assert nxt[0] - i > 0.1 * PPR
    # Its bins match the full rotation's bins over the same sector.
    sec = sectors[1][1]
    rot = next(r for j, r in rotations if j > sectors[1][0])
    first = round((sec.angle_min - rot.angle_min) / rot.angle_increment)
    assert np.allclose(rot.ranges[first : first + len(sec)], sec.ranges)


def test_sector_straddling_the_cut_is_whole() -> None:
    payloads, times = stream(300, start_deg=100.0)
    asm = RotationAssembler()
    asm.add_sector("front", -math.radians(30), math.radians(30))
    out = feed_all(asm, payloads, times)
    fronts = [s for _i, s in out if s.sector == "front"]
    assert len(fronts) >= 3
    for s in fronts:
        assert np.all(np.isfinite(s.ranges)) and len(s) == 241  # 60 deg / 0.25 + 1


def test_mount_yaw_rotates_the_scan() -> None:
    # A wall 2 m to the robot's left (y = +2); the sensor is yawed by 60 deg.
    mount = MountPose(yaw=math.radians(60.0))
    payloads, times = stream(200, scene=wall_scene(2.0), mount=mount)
    asm = RotationAssembler(LaserScanProjector(mount=mount, mode="ring", range_max=50.0))
    scans = full(feed_all(asm, payloads, times, step=10))
    assert scans
    s = scans[-1]
    ang = s.angles
    assert np.all((ang >= -math.pi) & (ang < math.pi))
    left = np.argmin(np.abs(ang - math.pi / 2))
    assert s.ranges[left] == pytest.approx(2.0, abs=0.02)
    assert float(np.min(s.ranges)) == pytest.approx(2.0, abs=0.02)
    assert ang[int(np.argmin(s.ranges))] == pytest.approx(math.pi / 2, abs=math.radians(1.5))
    right = np.abs(ang + math.pi / 2) < math.radians(60)
    assert np.all(np.isinf(s.ranges[right]))  # nothing on the right
    # Without the yaw in the projector the wall would appear 60 deg off.
    wrong = RotationAssembler(LaserScanProjector(mode="ring", range_max=50.0))
    w = full(feed_all(wrong, payloads, times, step=10))[-1]
    assert w.angles[int(np.argmin(w.ranges))] == pytest.approx(
        math.radians(30), abs=math.radians(1.5)
    )


def test_mount_offset_and_band_mode() -> None:
    # Sensor 0.3 m above the robot origin and 0.2 m forward, in a 5 m room.
    mount = MountPose(x=0.2, z=0.3)
    payloads, times = stream(200, scene=room_scene(5.0))
    band = RotationAssembler(LaserScanProjector(mount=mount, mode="band", z_min=0.2, z_max=0.4))
    s = full(feed_all(band, payloads, times, step=20))[-1]
    ang = s.angles
    front = np.argmin(np.abs(ang))
    back = np.argmin(np.abs(np.abs(ang) - math.pi))
    # Only the near-horizontal rings fall in the band; ranges are from the robot origin.
    assert s.ranges[front] == pytest.approx(5.0 + 0.2, abs=0.05)
    assert s.ranges[back] == pytest.approx(5.0 - 0.2, abs=0.05)
    empty = RotationAssembler(LaserScanProjector(mount=mount, mode="band", z_min=3.0, z_max=4.0))
    e = full(feed_all(empty, payloads, times, step=20))[-1]
    assert np.all(np.isinf(e.ranges))


def test_range_min_drops_near_returns() -> None:
    dist = np.full((12, 32), 0.3)
    dist[6:] = 1.0
    pkt = encode_packet(np.arange(12) * 0.4, dist, timestamp_us=0)
    proj = LaserScanProjector(mode="band", z_min=-5, z_max=5)
    s = proj.scan(decode_packets(pkt, 1), stamp=0.0, oldest=0.0, received=0.0)
    finite = s.ranges[np.isfinite(s.ranges)]
    assert finite.size and np.all(finite >= 0.4)


def test_sector_validation() -> None:
    asm = RotationAssembler()
    with pytest.raises(ValueError):
        asm.add_sector("bad", 1.0, 0.5)
    asm.add_sector("ok", -0.1, 0.1)
    with pytest.raises(ValueError, match="already"):
        asm.add_sector("ok", -0.1, 0.1)
    assert asm.sectors == ("ok",)
    asm.remove_sector("ok")
    assert asm.sectors == ()


def test_dual_return_stream_assembles() -> None:
    payloads, times = stream(500, return_mode="dual")
    asm = RotationAssembler(keep_points=True)
    feed_all(asm, payloads, times, step=8)
    rots = asm.pop_rotations()
    assert rots and asm.lost_packets == 0
    r = rots[0]
    assert np.all(np.diff(r.azimuth.astype(np.float64)) >= 0)  # a cut never splits a pair
    assert len(rots) == asm.rotations >= 2 and all(x.x.size > 50_000 for x in rots)
    # Both returns are kept; in this scene they are equal, so half are duplicates.
    assert r.duplicate.mean() == pytest.approx(0.5, abs=0.01)
    assert r.scan.stamp - r.scan.oldest == pytest.approx(0.1, abs=0.002)
