"""Data packet codec: layout, geometry, timing, dual return, model handling, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from drivers.velodyne.codec import (
    RETURN_LAST,
    RETURN_STRONGEST,
    VelodyneDecodeError,
    VelodyneDecoder,
    check_packets,
    decode_packet,
    decode_packets,
    encode_packet,
    encode_packets,
)
from drivers.velodyne.models import HDL_32E, MODELS, PUCK_HI_RES, VLP_16, VLP_32C, get_model

AZ = np.arange(12) * 0.4  # a 600 RPM-like block step


def _packet(model: str = "VLP-16", *, dist: float = 5.0, az=AZ, **kw: object) -> bytes:
    return encode_packet(az, np.full((12, 32), dist), timestamp_us=123456, model=model, **kw)


# ------------------------------------------------------------------ model tables


def test_vlp16_rings_follow_ros_order() -> None:
    assert VLP_16.ring_of_laser[0] == 0  # -15 deg
    assert VLP_16.ring_of_laser[14] == 7  # -1 deg
    assert VLP_16.ring_of_laser[1] == 8  # +1 deg
    assert VLP_16.ring_of_laser[15] == 15
    assert VLP_16.horizontal_ring == 8


def test_hdl32e_rings_interleave() -> None:
    assert [int(HDL_32E.ring_of_laser[i]) for i in range(4)] == [0, 16, 1, 17]
    assert HDL_32E.horizontal_ring == int(HDL_32E.ring_of_laser[15])  # the 0 deg laser


@pytest.mark.parametrize("spec", list(MODELS.values()), ids=list(MODELS))
def test_rings_ascend_in_elevation(spec) -> None:
    elev = np.asarray(spec.elevation_deg)[spec.laser_of_ring]
    assert np.all(np.diff(elev) > 0)


def test_packet_rates_match_the_manuals() -> None:
    assert VLP_16.packet_rate_hz() == pytest.approx(753.5, abs=0.1)
    assert VLP_16.packet_rate_hz(dual=True) == pytest.approx(1507.0, abs=0.2)
    assert HDL_32E.packet_rate_hz() == pytest.approx(1808.4, abs=0.1)
    assert VLP_32C.packet_rate_hz() == pytest.approx(1507.0, abs=0.2)


def test_get_model_accepts_loose_names() -> None:
    assert get_model("vlp16") is VLP_16
    assert get_model("Puck Hi-Res") is PUCK_HI_RES
    with pytest.raises(ValueError, match="known"):
        get_model("HDL-64E")


# ------------------------------------------------------------------ layout and geometry


def test_raw_layout_byte_exact() -> None:
    dist = np.zeros((12, 32))
    dist[0, 0] = 102.308  # 51154 counts of 2 mm
    inten = np.zeros((12, 32), dtype=np.uint8)
    inten[0, 0] = 77
    pkt = encode_packet(AZ, dist, inten, timestamp_us=0x01020304, return_mode="last")
    assert len(pkt) == 1206
    assert pkt[0:2] == b"\xff\xee"
    assert pkt[2:4] == (0).to_bytes(2, "little")
    assert pkt[4:6] == (51154).to_bytes(2, "little") and pkt[6] == 77
    assert pkt[102:104] == (40).to_bytes(2, "little")  # block 1 azimuth 0.40 deg
    assert pkt[1200:1204] == bytes([4, 3, 2, 1])
    assert pkt[1204] == 0x38 and pkt[1205] == 0x22


def test_distance_units_and_no_return() -> None:
    d = np.zeros((12, 32))
    d[0, 0] = 102.308
    b = decode_packet(encode_packet(AZ, d, timestamp_us=0))
    assert b.distance[0] == pytest.approx(102.308, abs=1e-4)
    assert np.isnan(b.distance[1]) and not b.valid[1]
    assert np.isnan(b.x[1]) and np.isnan(b.y[1]) and np.isnan(b.z[1])
    assert b.valid.sum() == 1
    b32 = decode_packet(encode_packet(AZ, np.full((12, 32), 10.0), timestamp_us=0, model="VLP-32C"))
    raw = int.from_bytes(
        encode_packet(AZ, np.full((12, 32), 10.0), timestamp_us=0, model="VLP-32C")[4:6], "little"
    )
    assert raw == 2500  # 4 mm units
    assert b32.distance[0] == pytest.approx(10.0, abs=1e-5)


def test_xyz_rep103_clockwise_azimuth() -> None:
    az = np.full(12, 90.0)
    b = decode_packet(encode_packet(az, np.full((12, 32), 4.0), timestamp_us=0))
    # Laser 0 of block 0 fires at the block azimuth: 90 deg clockwise = the right side.
    el = math.radians(-15.0)
    assert b.x[0] == pytest.approx(0.0, abs=1e-5)
    assert b.y[0] == pytest.approx(-4.0 * math.cos(el), abs=1e-4)
    assert b.z[0] == pytest.approx(4.0 * math.sin(el), abs=1e-4)
    assert b.elevation[0] == pytest.approx(el)
    assert b.ring[0] == 0 and b.laser_id[0] == 0 and b.laser_id[16] == 0


def test_vlp16_azimuth_interpolation_and_last_block() -> None:
    b = decode_packet(_packet())
    az = np.degrees(b.azimuth.astype(np.float64)).reshape(12, 32)
    gap = 0.4
    # Record k of block n: az[n] + gap * (2.304 (k % 16) + 55.296 (k // 16)) / 110.592.
    for k in (0, 1, 15, 16, 31):
        want = AZ[3] + gap * (2.304 * (k % 16) + 55.296 * (k // 16)) / 110.592
        assert az[3, k] == pytest.approx(want, abs=1e-4)
    # Block 11 reuses block 10's gap.
    assert az[11, 16] == pytest.approx(AZ[11] + gap / 2, abs=1e-4)


def test_azimuth_wraps_into_range() -> None:
    az = (359.2 + np.arange(12) * 0.4) % 360.0
    b = decode_packet(_packet(az=az))
    assert np.all((b.azimuth >= 0) & (b.azimuth < 2 * math.pi))
    assert np.degrees(float(b.azimuth[16])) == pytest.approx(359.4, abs=1e-3)  # 359.2 + 0.2
    assert np.degrees(float(b.azimuth[2 * 32 + 16])) == pytest.approx(0.2, abs=1e-3)


def test_raw_azimuth_36000_is_zero() -> None:
    pkt = bytearray(_packet())
    pkt[2:4] = (36000).to_bytes(2, "little")
    b = decode_packet(bytes(pkt))
    assert float(b.azimuth[0]) == pytest.approx(0.0, abs=1e-6)


def test_time_offsets_per_model() -> None:
    b = decode_packet(_packet())
    t = b.time_offset.reshape(12, 32).astype(np.float64) * 1e6
    assert t[0, 0] == 0.0
    assert t[2, 5] == pytest.approx(55.296 * 4 + 2.304 * 5, abs=1e-3)
    assert t[2, 21] == pytest.approx(55.296 * 5 + 2.304 * 5, abs=1e-3)
    h = decode_packet(_packet("HDL-32E")).time_offset.reshape(12, 32).astype(np.float64) * 1e6
    assert h[3, 7] == pytest.approx(46.08 * 3 + 1.152 * 7, abs=1e-3)
    c = decode_packet(_packet("VLP-32C")).time_offset.reshape(12, 32).astype(np.float64) * 1e6
    assert c[3, 7] == pytest.approx(55.296 * 3 + 2.304 * 3, abs=1e-3)  # lasers fire in pairs


def test_vlp32c_azimuth_offsets() -> None:
    b = decode_packet(_packet("VLP-32C", az=np.full(12, 100.0)))
    az = np.degrees(b.azimuth.astype(np.float64)).reshape(12, 32)
    assert az[0, 0] == pytest.approx(101.4, abs=1e-3)  # laser 0: +1.4 deg
    assert az[0, 1] == pytest.approx(95.8, abs=1e-3)  # laser 1: -4.2 deg
    assert np.degrees(float(b.firing_azimuth[1])) == pytest.approx(100.0, abs=1e-3)


# ------------------------------------------------------------------ dual return


def test_dual_return_kinds_duplicates_and_timing() -> None:
    az = np.repeat(np.arange(6) * 0.4, 2)  # pairs share an azimuth
    dist = np.full((12, 32), 7.0)
    dist[0::2] = 9.0  # last returns (even blocks) farther
    dist[2, 3] = dist[3, 3] = 4.0  # one record where last == strongest
    dist[4, 5] = 0.0  # no last return, but a strongest one
    b = decode_packet(encode_packet(az, dist, timestamp_us=5, return_mode="dual"))
    assert b.return_mode == "dual"
    kind = b.return_kind.reshape(12, 32)
    assert np.all(kind[0::2] == RETURN_LAST) and np.all(kind[1::2] == RETURN_STRONGEST)
    dup = b.duplicate.reshape(12, 32)
    assert dup[3, 3] and not dup[2, 3] and dup.sum() == 1
    assert b.valid.reshape(12, 32)[5, 5] and not b.valid.reshape(12, 32)[4, 5]
    t = b.time_offset.reshape(12, 32)
    assert np.array_equal(t[0], t[1]) and np.array_equal(t[10], t[11])
    assert float(t[2, 0]) * 1e6 == pytest.approx(110.592, abs=1e-3)
    a = np.degrees(b.azimuth.astype(np.float64)).reshape(12, 32)
    assert np.allclose(a[0], a[1]) and np.allclose(a[10], a[11])
    assert a[0, 16] == pytest.approx(0.2, abs=1e-4)  # half the pair-to-pair gap
    assert a[10, 16] == pytest.approx(2.2, abs=1e-4)  # last pair reuses the previous gap


def test_single_return_modes() -> None:
    assert decode_packet(_packet()).return_mode == "strongest"
    last = decode_packet(_packet(return_mode="last"))
    assert last.return_mode == "last" and np.all(last.return_kind == RETURN_LAST)
    assert not decode_packet(_packet()).duplicate.any()


def test_mixed_modes_in_one_batch() -> None:
    az = np.repeat(np.arange(6) * 0.4, 2)
    single = _packet()
    dual = encode_packet(az, np.full((12, 32), 3.0), timestamp_us=9, return_mode="dual")
    b = decode_packets(single + dual, 2)
    assert b.packet_return_mode.tolist() == [0x37, 0x39]
    assert np.array_equal(b.time_offset[:384], decode_packet(single).time_offset)
    assert np.array_equal(b.time_offset[384:], decode_packet(dual).time_offset)
    assert np.array_equal(b.return_kind[384:], decode_packet(dual).return_kind)


# ------------------------------------------------------------------ model handling


def test_configured_model_overrides_and_counts_mismatch() -> None:
    pkt = _packet(product_id=0x21)  # a 2014 VLP-16 writes the HDL-32E byte
    dec = VelodyneDecoder("VLP-16")
    b = dec.decode(pkt)
    assert b.model == "VLP-16" and b.product_id == 0x21
    assert np.degrees(float(b.elevation[0])) == pytest.approx(-15.0)
    dec.decode_many(pkt * 3, 3)
    assert dec.model_mismatches == 4
    auto = VelodyneDecoder(None).decode(pkt)
    assert auto.model == "HDL-32E"


def test_unknown_product_without_model_raises_with_reason() -> None:
    with pytest.raises(VelodyneDecodeError, match="product byte 0x23"):
        decode_packet(_packet(product_id=0x23))
    assert decode_packet(_packet(product_id=0x23), model="VLP-16").model == "VLP-16"


def test_unknown_return_mode_decodes_as_strongest() -> None:
    pkt = bytearray(_packet())
    pkt[1204] = 0x00
    dec = VelodyneDecoder("VLP-16")
    b = dec.decode(bytes(pkt))
    assert b.return_mode == "strongest" and dec.unknown_return_modes == 1


# ------------------------------------------------------------------ errors


def test_errors_say_what_is_wrong() -> None:
    with pytest.raises(VelodyneDecodeError, match="1206 bytes, got 1205"):
        decode_packet(_packet()[:-1])
    with pytest.raises(VelodyneDecodeError, match="position packet"):
        decode_packet(bytes(512))
    bad = bytearray(_packet())
    bad[5 * 100] = 0x00
    with pytest.raises(VelodyneDecodeError, match="block 5 flag"):
        decode_packet(bytes(bad))
    bad = bytearray(_packet())
    bad[302:304] = (40000).to_bytes(2, "little")
    with pytest.raises(VelodyneDecodeError, match="azimuth 40000"):
        decode_packet(bytes(bad))
    with pytest.raises(VelodyneDecodeError, match="too short"):
        decode_packets(_packet(), 2)
    with pytest.raises(VelodyneDecodeError):
        decode_packet("not bytes")  # type: ignore[arg-type]
    with pytest.raises(VelodyneDecodeError):
        decode_packet(_packet(), model="HDL-64E")


def test_batch_errors_name_the_packet_and_skip_invalid() -> None:
    good = _packet()
    bad = bytearray(good)
    bad[0] = 0
    buf = good + bytes(bad) + good
    with pytest.raises(VelodyneDecodeError, match="packet 1 of 3"):
        decode_packets(buf, 3)
    assert check_packets(buf, 3).tolist() == [True, False, True]
    b = decode_packets(buf, 3, skip_invalid=True)
    assert b.n_packets == 2
    with pytest.raises(VelodyneDecodeError, match="no valid"):
        decode_packets(bytes(bad), 1, skip_invalid=True)


def test_batched_equals_per_packet() -> None:
    rng = np.random.default_rng(1)
    pkts = [
        encode_packet(
            rng.uniform(0, 360, 12), rng.uniform(0, 50, (12, 32)), timestamp_us=i, model="HDL-32E"
        )
        for i in range(5)
    ]
    batch = decode_packets(b"".join(pkts), 5)
    for i, p in enumerate(pkts):
        one = decode_packet(p)
        sl = slice(i * 384, (i + 1) * 384)
        for name in ("distance", "azimuth", "x", "y", "z", "intensity", "ring", "time_offset"):
            assert np.array_equal(getattr(batch, name)[sl], getattr(one, name), equal_nan=True)
    assert batch.packet_timestamp_us.tolist() == [0, 1, 2, 3, 4]


def test_encode_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match=r"\(12,\)"):
        encode_packet(np.zeros(11), np.zeros((12, 32)), timestamp_us=0)
    with pytest.raises(ValueError, match="maximum"):
        encode_packet(AZ, np.full((12, 32), 200.0), timestamp_us=0)
    with pytest.raises(ValueError, match=">= 0"):
        encode_packet(AZ, np.full((12, 32), -1.0), timestamp_us=0)
    with pytest.raises(ValueError, match="uint32"):
        encode_packet(AZ, np.zeros((12, 32)), timestamp_us=-1)
    with pytest.raises(ValueError, match=r"0\.\.255"):
        encode_packet(AZ, np.zeros((12, 32)), np.full((12, 32), 300), timestamp_us=0)
    # nan = no return; a tiny positive distance stays a return.
    d = np.zeros((12, 32))
    d[0, 0], d[0, 1] = np.nan, 0.0004
    b = decode_packet(encode_packet(AZ, d, timestamp_us=0))
    assert not b.valid[0] and b.valid[1]


# ------------------------------------------------------------------ decode . encode


@st.composite
def _packets(draw: st.DrawFn) -> tuple[str, str, np.ndarray, np.ndarray, np.ndarray, int]:
    model = draw(st.sampled_from(sorted(MODELS)))
    mode = draw(st.sampled_from(["strongest", "last", "dual"]))
    spec = get_model(model)
    az = draw(hnp.arrays(np.float64, 12, elements=st.floats(0, 359.99, allow_nan=False)))
    az = np.round(az, 2)
    top = 65535 * spec.distance_unit
    dist = draw(
        hnp.arrays(
            np.float64,
            (12, 32),
            elements=st.one_of(
                st.just(0.0), st.floats(spec.distance_unit, top - 0.01, allow_nan=False)
            ),
        )
    )
    inten = draw(hnp.arrays(np.uint8, (12, 32)))
    ts = draw(st.integers(0, 3_599_999_999))
    return model, mode, az, dist, inten, ts


@settings(max_examples=150, deadline=None)
@given(_packets())
def test_decode_encode_is_identity(case) -> None:
    model, mode, az, dist, inten, ts = case
    spec = get_model(model)
    pkt = encode_packet(az, dist, inten, timestamp_us=ts, model=model, return_mode=mode)
    b = decode_packet(pkt, model=model)
    assert b.model == model and b.timestamp_us == ts and b.return_mode == mode
    assert b.product_id == spec.product_id
    got = b.distance.reshape(12, 32).astype(np.float64)
    valid = dist > 0
    assert np.array_equal(b.valid.reshape(12, 32), valid)
    assert np.all(np.abs(got[valid] - dist[valid]) <= spec.distance_unit / 2 + 1e-4 * dist[valid])
    assert np.array_equal(b.intensity.reshape(12, 32), inten)
    # The first record of each block is fired at the block azimuth.
    first = np.degrees(b.firing_azimuth.reshape(12, 32)[:, 0].astype(np.float64))
    err = (first - az + 180.0) % 360.0 - 180.0
    assert np.all(np.abs(err) < 0.005)
    # And the bytes round-trip exactly.
    again = encode_packets(
        np.round(first, 2)[None],
        np.where(valid, got, 0.0)[None],
        b.intensity.reshape(1, 12, 32),
        timestamp_us=np.array([ts]),
        model=model,
        return_mode=mode,
    )
    assert again == pkt
