"""The four real captures: counts, rotations, RPM, factory bytes, rings, ranges, position packets.

Captures are found in tests/data/velodyne (shipped, see NOTICE.md there) or
../shared/data/velodyne; a test is skipped, naming the file, when neither has it.
"""

from __future__ import annotations

import itertools
import math
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from drivers.velodyne.assembly import LaserScanProjector, RotationAssembler
from drivers.velodyne.codec import VelodyneDecoder
from drivers.velodyne.pcap import PcapStats, read_pcap
from drivers.velodyne.position import decode_position_packet
from tests.conftest import find_data


@dataclass(frozen=True)
class Expected:
    file: str
    model: str | None  # configured model (None: trust the product byte)
    decoded_as: str
    data: int
    position: int
    product: int
    rpm: float
    rotations: int
    max_range: float
    dead_rings: tuple[int, ...] = ()


CAPTURES = [
    Expected("sample_velodyne_vlp16_gps.pcap", None, "VLP-16", 293, 57, 0x22, 600, 3, 3.0),
    # Old firmware: the HDL-32E byte on a VLP-16; configured as VLP-16 it must decode.
    Expected(
        "vlp-16-test-90deg-1-50-frames.pcap", "VLP-16", "VLP-16", 1902, 367, 0x21, 1200, 50, 30
    ),
    Expected("monterey-first-100-packets.pcap", None, "HDL-32E", 2702, 299, 0x21, 720, 17, 130),
    # Laser 11 (-2.67 deg, ring 21) returns nothing anywhere in this capture (checked
    # on the raw bytes: every record 11 is 0), so that ring is present but empty.
    Expected("sample_velodyne_hdl32.pcap", None, "HDL-32E", 500, 0, 0x21, 540, 2, 90, (21,)),
]


@dataclass
class Capture:
    data: list[bytes]
    times: list[float]
    position: list[bytes]
    stats: PcapStats


_CACHE: dict[Path, Capture] = {}


def load(name: str) -> Capture:
    path = find_data(f"velodyne/{name}")
    if path not in _CACHE:
        st = PcapStats()
        data, times, position = [], [], []
        for rec in read_pcap(path, stats=st):
            if rec.dst_port == 2368:
                data.append(rec.payload)
                times.append(rec.timestamp)
            elif rec.dst_port == 8308:
                position.append(rec.payload)
        _CACHE[path] = Capture(data, times, position, st)
    return _CACHE[path]


def raw_block_azimuths(data: list[bytes]) -> list[int]:
    """Every block's azimuth, in order, read with plain struct (independent of the codec)."""
    return [struct.unpack_from("<H", p, 100 * b + 2)[0] % 36000 for p in data for b in range(12)]


@pytest.fixture(params=CAPTURES, ids=[c.file for c in CAPTURES])
def case(request: pytest.FixtureRequest) -> tuple[Expected, Capture]:
    exp: Expected = request.param
    return exp, load(exp.file)


def test_packet_counts_and_factory_bytes(case: tuple[Expected, Capture]) -> None:
    exp, cap = case
    assert len(cap.data) == exp.data
    assert len(cap.position) == exp.position
    assert all(len(p) == 1206 for p in cap.data)
    dec = VelodyneDecoder(exp.model)
    b = dec.decode_many(b"".join(cap.data), len(cap.data))  # must not raise
    assert b.model == exp.decoded_as
    assert Counter(b.packet_product_id.tolist()) == {exp.product: exp.data}
    assert Counter(b.packet_return_mode.tolist()) == {0x37: exp.data}
    assert b.return_mode == "strongest"
    want_mismatch = exp.data if exp.product != b.spec.product_id else 0
    assert dec.model_mismatches == want_mismatch


def test_rings_and_ranges(case: tuple[Expected, Capture]) -> None:
    exp, cap = case
    b = VelodyneDecoder(exp.model).decode_many(b"".join(cap.data), len(cap.data))
    n = b.spec.n_lasers
    assert set(np.unique(b.ring).tolist()) == set(range(n))
    with_returns = set(np.unique(b.ring[b.valid]).tolist())
    assert with_returns == set(range(n)) - set(exp.dead_rings)
    d = b.distance[b.valid]
    assert float(d.min()) > 0.1
    assert float(d.max()) < exp.max_range
    assert np.all(np.isfinite(b.x[b.valid]))
    assert np.allclose(np.hypot(np.hypot(b.x, b.y), b.z)[b.valid], d, rtol=1e-5, atol=1e-5)


def test_zero_share_of_the_mrpt_vlp16() -> None:
    cap = load("sample_velodyne_vlp16_gps.pcap")
    b = VelodyneDecoder().decode_many(b"".join(cap.data), len(cap.data))
    assert 1.0 - b.valid.mean() == pytest.approx(0.347, abs=0.001)  # README: 34.7 %
    assert float(np.nanmax(b.distance)) == pytest.approx(2.8, abs=0.1)  # indoor, <= 2.8 m


def test_rpm(case: tuple[Expected, Capture]) -> None:
    exp, cap = case
    b = VelodyneDecoder(exp.model).decode_many(b"".join(cap.data), len(cap.data))
    az = b.firing_azimuth[::384].astype(np.float64)
    turns = np.mod(np.diff(az), 2 * math.pi).sum() / (2 * math.pi)
    seconds = float(np.diff(b.packet_timestamp_us.astype(np.int64)).sum()) * 1e-6
    assert turns / seconds * 60.0 == pytest.approx(exp.rpm, rel=0.02)


def test_rotations_cut_per_point(case: tuple[Expected, Capture]) -> None:
    exp, cap = case
    asm = RotationAssembler(LaserScanProjector(mode="ring"), model=exp.model, keep_points=True)
    scans = []
    for i in range(0, len(cap.data), 50):
        scans += asm.feed(cap.data[i : i + 50], cap.times[i : i + 50])
    assert asm.rotations == exp.rotations
    assert len([s for s in scans if s.sector is None]) == exp.rotations
    assert asm.lost_packets == 0 and asm.reordered_packets == 0 and asm.invalid_packets == 0
    assert asm.rotations_timed_out == 0
    # Independently: complete turns = wraps of the block azimuth sequence, minus one.
    az = raw_block_azimuths(cap.data)
    wraps = sum(1 for a, b in itertools.pairwise(az) if b < a - 18000)
    assert exp.rotations == wraps - 1
    for rot in asm.pop_rotations():
        a = rot.azimuth.astype(np.float64)
        # One turn, no more: the azimuth never wraps inside a rotation.
        assert np.all(np.diff(a) > -math.pi)
        assert float(a.max() - a.min()) > math.radians(355)
        assert rot.scan.oldest < rot.scan.stamp <= rot.scan.received
        assert np.isfinite(rot.scan.ranges).sum() > 0.3 * rot.scan.ranges.size


def test_position_packets() -> None:
    cap = load("sample_velodyne_vlp16_gps.pcap")
    pos = [decode_position_packet(p) for p in cap.position]
    assert all(p.pps == "locked" for p in pos)
    g = pos[0].gprmc
    assert g is not None and g.valid and g.checksum_ok and g.date == "210116"
    old = [decode_position_packet(p) for p in load("vlp-16-test-90deg-1-50-frames.pcap").position]
    assert all(p.nmea == "" for p in old)
    mont = [decode_position_packet(p) for p in load("monterey-first-100-packets.pcap").position]
    g2 = mont[0].gprmc
    assert g2 is not None and g2.date == "111212" and g2.checksum_ok
    assert g2.latitude == pytest.approx(37 + 7.8324 / 60)
