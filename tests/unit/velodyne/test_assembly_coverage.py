"""Coverage: a scan says which bins no accepted packet's firings covered (issue 20).

A lost, late or out-of-order packet leaves a hole in the scan. Its bins read ``inf``
like free space, so the scan must say they were not looked at.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.messages import LaserScan
from drivers.velodyne.assembly import LaserScanProjector, MountPose, RotationAssembler
from tests.unit.velodyne.synth import stream

FRONT = (-math.radians(30), math.radians(30))


def _assembler(yaw_deg: float = 0.0, step_records: bool = False) -> RotationAssembler:
    asm = RotationAssembler(
        LaserScanProjector(mode="ring", mount=MountPose(yaw=math.radians(yaw_deg)))
    )
    asm.add_sector("front", *FRONT)
    asm._per_record_windows = step_records
    return asm


def _feed(
    asm: RotationAssembler, payloads: list[bytes], times: np.ndarray, step: int = 1
) -> list[LaserScan]:
    out: list[LaserScan] = []
    for i in range(0, len(payloads), step):
        out += asm.feed(payloads[i : i + step], list(times[i : i + step]))
    return out


def _sensor_angle(scan: LaserScan, yaw_deg: float) -> np.ndarray:
    """Each bin's clockwise sensor azimuth (deg, 0..360) for a mount of ``yaw_deg``."""
    return np.mod(yaw_deg - np.degrees(scan.angles), 360.0)


@pytest.mark.parametrize("step", [1, 7, 40])
@pytest.mark.parametrize("yaw_deg", [0.0, 60.0])
def test_a_whole_stream_covers_every_bin(step: int, yaw_deg: float) -> None:
    payloads, times = stream(500, start_deg=17.0)
    scans = _feed(_assembler(yaw_deg), payloads, times, step)
    assert len([s for s in scans if s.sector is None]) >= 4
    assert len([s for s in scans if s.sector == "front"]) >= 4
    for s in scans:
        assert s.covered is not None and s.covered.shape == s.ranges.shape
        assert s.covered.all(), (s.sector, s.seq, np.flatnonzero(~s.covered))
        assert s.uncovered == 0


@pytest.mark.parametrize("step_records", [False, True])
@pytest.mark.parametrize("step", [1, 16])
def test_a_lost_packet_leaves_its_bins_uncovered(step: int, step_records: bool) -> None:
    payloads, times = stream(500)
    # The lost packet spans sensor azimuths [az0, az0 + span]; the front sector at yaw 0 is
    # sensor azimuths 330..30 deg; pick a packet in it (packet 0 starts at azimuth 0).
    lost = 228  # 3 turns and 9 deg in: inside the front sector, clear of the cut
    spec_span = 360.0 / 75.35
    az0 = (lost * spec_span) % 360.0
    kept = [p for i, p in enumerate(payloads) if i != lost]
    t_kept = np.delete(times, lost)
    scans = _feed(_assembler(step_records=step_records), kept, t_kept, step)
    holes = [s for s in scans if s.uncovered]
    front = [s for s in holes if s.sector == "front"]
    rotation = [s for s in holes if s.sector is None]
    assert len(front) == 1 and len(rotation) == 1, [(s.sector, s.seq) for s in holes]
    for s in (front[0], rotation[0]):
        assert s.covered is not None
        az = _sensor_angle(s, 0.0)[~s.covered]
        # The hole is the lost packet's span (less the tolerance at its edges), no more.
        lo = (az0 - 0.5) % 360.0
        hi = (az0 + spec_span + 0.5) % 360.0
        inside = (az >= lo) & (az <= hi) if lo < hi else (az >= lo) | (az <= hi)
        assert inside.all(), az
        assert spec_span * 0.5 <= s.uncovered * 0.25 <= spec_span + 0.5
    # The other scans are whole.
    assert all(s.covered is not None and s.covered.all() for s in scans if s.uncovered == 0)
    assert sum(1 for s in scans if s.uncovered) == 2


def test_a_late_packet_is_left_out_and_uncovered() -> None:
    payloads, times = stream(500)
    order = list(range(500))
    order[226], order[227] = order[227], order[226]  # 226 arrives after 227: late
    scans = _feed(_assembler(), [payloads[i] for i in order], times[order], 1)
    assert any(s.sector == "front" and s.uncovered for s in scans)


def test_a_timed_out_scan_marks_what_never_came() -> None:
    payloads, times = stream(260)
    asm = _assembler()
    scans = _feed(asm, payloads[:240], times[:240])  # the sensor stops mid-rotation
    scans += asm.poll(float(times[239]) + 1.0)
    timed = [s for s in scans if not s.complete and s.sector is None]
    assert timed and timed[0].covered is not None
    assert 0 < timed[0].uncovered < timed[0].ranges.size


def test_synthetic_scans_need_no_mask() -> None:
    s = LaserScan(-math.pi, 0.1, np.full(10, np.inf), stamp=0.0, oldest=0.0, received=0.0)
    assert s.covered is None and s.uncovered == 0


@pytest.mark.parametrize("step", [1, 3, 9, 40])
def test_the_small_batch_arc_loop_makes_the_vectorised_arcs(
    step: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``_cover`` adds a few packets' arcs in a Python loop, more in numpy: the same arcs."""
    import drivers.velodyne.assembly as assembly

    payloads, t = stream(700, rpm=600.0, start_deg=33.0)
    lost = set(range(100, 700, 97)) | {350, 351, 352}  # gaps: arcs that do not merge
    keep = [i for i in range(len(payloads)) if i not in lost]
    payloads, t = [payloads[i] for i in keep], t[keep]
    runs: list[tuple[list[LaserScan], list[list[list[float]]]]] = []
    for loop_packets in (assembly._COVER_LOOP_PACKETS, 0):
        monkeypatch.setattr(assembly, "_COVER_LOOP_PACKETS", loop_packets)
        asm = _assembler(yaw_deg=60.0)
        asm._defer = False  # every batch through _cover as it is cut
        scans = _feed(asm, payloads, t, step)
        runs.append((scans, [list(map(list, w.cover)) for w in asm._windows]))
    (a, arcs_a), (b, arcs_b) = runs
    assert arcs_a == arcs_b
    assert len(a) == len(b) and any(s.uncovered for s in a)
    for x, y in zip(a, b, strict=True):
        assert x.covered is not None and y.covered is not None
        assert np.array_equal(x.covered, y.covered)
