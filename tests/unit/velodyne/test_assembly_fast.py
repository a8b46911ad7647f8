"""The scan fast path against the reference logic, sector emission timing and margins.

The assembler has a fast path (raw packets, held packets, windows decided by azimuth
bounds) and the general path (decoded ``PointBatch``es, ``keep_points``) with the
per-record window logic as the reference (``_per_record_windows``, no holding). They
must give the same scans, bit for bit, however the stream is cut into feed calls.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.messages import LaserScan
from drivers.velodyne.assembly import LaserScanProjector, MountPose, RotationAssembler
from drivers.velodyne.codec import decode_packets
from drivers.velodyne.models import get_model
from tests.unit.velodyne.synth import room_scene, stream, wall_scene

SECTORS = {
    "follower": (-math.pi / 2, math.radians(30.0)),
    "safety": (-math.radians(20.0), math.radians(20.0)),
    "back": (math.radians(150.0), math.pi),  # touches the +-pi seam
}


def make(
    reference: bool = False,
    keep_points: bool = False,
    mount: MountPose | None = None,
    **kw: object,
) -> RotationAssembler:
    proj = LaserScanProjector(mount=mount or MountPose(x=0.275, z=0.15, yaw=math.radians(60)))
    asm = RotationAssembler(proj, keep_points=keep_points, **kw)  # type: ignore[arg-type]
    for name, (lo, hi) in SECTORS.items():
        asm.add_sector(name, lo, hi)
    if reference:
        asm._per_record_windows = True
        asm._defer = False
    return asm


Fed = list[tuple[range, LaserScan]]


def run(asm: RotationAssembler, payloads: list[bytes], times: np.ndarray, cuts: list[int]) -> Fed:
    """Feed the stream cut at ``cuts``; (the packets of the feed call, scan) per scan."""
    out: Fed = []
    bounds = [0, *sorted(set(c for c in cuts if 0 < c < len(payloads))), len(payloads)]
    for a, b in itertools.pairwise(bounds):
        data = payloads[a] if b - a == 1 else payloads[a:b]
        now = float(times[a]) if b - a == 1 else list(times[a:b])
        out += [(range(a, b), s) for s in asm.feed(data, now)]
    return out


def assert_same(x: Fed, y: Fed) -> None:
    """Same scans; each returned by the call that fed the packet completing it (``y``
    must be fed one packet per call, or cut as ``x``)."""
    assert [(s.sector, s.seq, s.complete) for _r, s in x] == [
        (s.sector, s.seq, s.complete) for _r, s in y
    ]
    for (rx, a), (ry, b) in zip(x, y, strict=True):
        assert ry[-1] in rx
        assert np.array_equal(a.ranges, b.ranges)
        assert (a.stamp, a.oldest, a.received) == (b.stamp, b.oldest, b.received)
        assert a.angle_min == b.angle_min and len(a) == len(b)


def hallway(n: int, **kw: object) -> tuple[list[bytes], np.ndarray]:
    mount = MountPose(x=0.275, z=0.15, yaw=math.radians(60))
    return stream(n, scene=wall_scene(-1.2), mount=mount, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("return_mode", ["strongest", "dual"])
@pytest.mark.parametrize("step", [1, 2, 9, 64])
def test_fast_path_matches_the_reference(return_mode: str, step: int) -> None:
    n = 400 if return_mode == "dual" else 200  # two turns and a bit
    payloads, times = hallway(n, start_deg=200.0, return_mode=return_mode)
    ref = run(make(reference=True), payloads, times, list(range(len(payloads))))
    assert len([s for _r, s in ref if s.sector == "safety"]) >= 2
    cuts = list(range(0, len(payloads), step))
    assert_same(run(make(), payloads, times, cuts), ref)
    # The general path (decoded batches, points kept) computes the same scans.
    assert_same(run(make(keep_points=True), payloads, times, cuts), ref)


@settings(max_examples=25, deadline=None)
@given(
    start=st.floats(0.0, 359.99),
    cut_angle=st.sampled_from([0.0, 1.0, 3.0]),
    cuts=st.lists(st.integers(1, 159), max_size=40),
    model=st.sampled_from(["VLP-16", "VLP-32C", "HDL-32E"]),
)
def test_any_feed_split_gives_the_reference_scans(
    start: float, cut_angle: float, cuts: list[int], model: str
) -> None:
    payloads, times = hallway(160, start_deg=start, model=model)
    ref = run(make(reference=True, cut_angle=cut_angle), payloads, times, list(range(160)))
    assert_same(run(make(cut_angle=cut_angle), payloads, times, cuts), ref)


def test_garbage_azimuths_and_loss_match_the_reference() -> None:
    payloads, _times = hallway(240, start_deg=10.0)
    rng = np.random.default_rng(3)
    mixed: list[bytes] = []
    for i, p in enumerate(payloads):
        if i % 37 == 5:
            continue  # lost
        b = bytearray(p)
        if i % 23 == 7:  # a block azimuth jumps (still a valid packet)
            blk = int(rng.integers(12))
            b[blk * 100 + 2 : blk * 100 + 4] = int(rng.integers(36000)).to_bytes(2, "little")
        mixed.append(bytes(b))
    t = np.arange(len(mixed)) * get_model("VLP-16").packet_duration_s() + 1.0
    ref = run(make(reference=True), mixed, t, list(range(len(mixed))))
    for step in (1, 3, 50):
        assert_same(run(make(), mixed, t, list(range(0, len(mixed), step))), ref)


def test_held_packets_are_in_a_timed_out_scan() -> None:
    payloads, times = hallway(120, start_deg=350.0)
    fast, ref = make(), make(reference=True)
    a = run(fast, payloads[:60], times[:60], list(range(60)))
    b = run(ref, payloads[:60], times[:60], list(range(60)))
    assert fast._held  # the last packets wait for a boundary...
    t = float(times[59]) + 0.35
    a += [(range(59, 60), s) for s in fast.poll(t)]
    b += [(range(59, 60), s) for s in ref.poll(t)]
    assert_same(a, b)  # ... but the timed-out scans hold them
    timed = [s for _r, s in a if not s.complete]
    assert timed and fast.rotations_timed_out == ref.rotations_timed_out == 1
    rot = next(s for s in timed if s.sector is None)
    assert rot.stamp == pytest.approx(float(times[59]))  # it holds the last packet's records
    assert fast.packets == ref.packets == 60 and not fast._held


def test_a_reused_receive_buffer_is_copied_when_held() -> None:
    payloads, times = hallway(200)
    buf = bytearray(1206)
    fast = make()
    out: Fed = []
    for i, p in enumerate(payloads):
        buf[:] = p
        out += [(range(i, i + 1), s) for s in fast.feed(memoryview(buf), float(times[i]))]
    assert_same(out, run(make(reference=True), payloads, times, list(range(200))))


def test_sector_is_emitted_by_the_packet_that_completes_it() -> None:
    # VLP-16, no mount offset: a point's robot angle is -(its firing azimuth).
    payloads, times = stream(400, start_deg=5.0)
    asm = RotationAssembler(LaserScanProjector())
    lo, hi = math.radians(60.0), math.radians(120.0)
    asm.add_sector("left", lo, hi)
    fired = []
    for i, p in enumerate(payloads):
        fired += [(i, s) for s in asm.feed(p, float(times[i])) if s.sector == "left"]
    assert len(fired) >= 4
    start, width = asm.sector_window("left")
    # The window is the sector's outer bin edges, widened by float rounding only.
    inc = asm.projector.angle_increment
    assert width == pytest.approx(hi - lo + inc, abs=1e-4)
    assert start == pytest.approx(2 * math.pi - hi - inc / 2, abs=1e-4)
    # It closes where the rotor passes the far (lower) edge of the sector's last bin.
    assert (start + width) % (2 * math.pi) == pytest.approx(2 * math.pi - lo + inc / 2, abs=1e-4)
    for i, s in fired:
        az = decode_packets(payloads[i], 1).firing_azimuth.astype(np.float64)
        prev = decode_packets(payloads[i - 1], 1).firing_azimuth.astype(np.float64)
        # This packet holds the first record past the window's end; the one before
        # does not: the scan came out as soon as it could.
        assert np.any(np.mod(az - start, 2 * math.pi) > width)
        assert np.all(np.mod(prev - start, 2 * math.pi) <= width)
        assert s.received == float(times[i])  # the arrival of the packet that completed it
        assert s.oldest < s.stamp <= s.received
        assert np.all(np.isfinite(s.ranges))


def test_margin_covers_the_laser_offsets_and_no_more() -> None:
    # VLP-32C lasers have azimuth offsets of up to +-4.2 deg: the window must take them.
    spec = get_model("VLP-32C")
    payloads, times = stream(700, model="VLP-32C", scene=room_scene(4.0))
    band = RotationAssembler(LaserScanProjector(z_min=-5.0, z_max=5.0))
    band.add_sector("front", -0.5, 0.5)
    ring = RotationAssembler(LaserScanProjector(mode="ring"))
    ring.add_sector("front", -0.5, 0.5)
    out: dict[int, list[LaserScan]] = {id(band): [], id(ring): []}
    for i, p in enumerate(payloads):
        for asm in (band, ring):
            out[id(asm)] += asm.feed(p, float(times[i]))
    inc = band.projector.angle_increment
    first, count = band.projector.sector_bins(-0.5, 0.5)
    edges = count * inc
    offsets = [math.radians(a) for a in spec.azimuth_offset_deg]
    assert band.sector_window("front")[1] == pytest.approx(
        edges + max(offsets) - min(offsets), abs=1e-4
    )
    laser = int(spec.laser_of_ring[spec.horizontal_ring])
    assert ring.sector_window("front")[1] == pytest.approx(edges, abs=1e-4)  # one offset
    edge_hi = -math.pi + (first + count - 0.5) * inc  # opens at the upper edge
    assert ring.sector_window("front")[0] == pytest.approx(
        (-edge_hi - offsets[laser]) % (2 * math.pi), abs=1e-4
    )
    for asm in (band, ring):
        scans = out[id(asm)]
        rots = [s for s in scans if s.sector is None]
        secs = [s for s in scans if s.sector == "front"]
        assert len(rots) >= 3 and len(secs) >= 4
        # In a static room no sector bin is empty: no point of a laser with an offset
        # was left out (in ring mode, one laser: a window without its offset would
        # leave the bins at one edge empty).
        for s in secs[1:4]:
            rot = min(rots, key=lambda r: abs(r.stamp - s.stamp))
            k = round((s.angle_min - rot.angle_min) / rot.angle_increment)
            assert np.all(np.isfinite(s.ranges))
            assert np.allclose(rot.ranges[k : k + len(s)], s.ranges, atol=1e-3)
