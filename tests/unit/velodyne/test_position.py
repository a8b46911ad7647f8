"""Position packets (port 8308): timestamp, PPS status, GPRMC."""

from __future__ import annotations

import pytest

from drivers.velodyne.codec import VelodyneDecodeError
from drivers.velodyne.position import (
    decode_position_packet,
    encode_position_packet,
    parse_gprmc,
)

SENTENCE = "$GPRMC,081802.00,A,3649.7478558,N,00224.4542928,W,0.034,212.5,210116,0.0,E,A*2E"


def test_round_trip_and_fields() -> None:
    p = decode_position_packet(encode_position_packet(1_082_374_769, 2, SENTENCE))
    assert p.timestamp_us == 1_082_374_769
    assert p.pps == "locked"
    assert p.nmea == SENTENCE
    g = p.gprmc
    assert g is not None and g.valid and g.checksum_ok
    assert g.utc_time == "081802.00" and g.date == "210116"
    assert g.latitude == pytest.approx(36 + 49.7478558 / 60)
    assert g.longitude == pytest.approx(-(2 + 24.4542928 / 60))


def test_empty_nmea_and_bad_checksum() -> None:
    p = decode_position_packet(encode_position_packet(5, 0))
    assert p.nmea == "" and p.gprmc is None and p.pps == "absent"
    bad = parse_gprmc(SENTENCE[:-2] + "00")
    assert bad is not None and not bad.checksum_ok


def test_wrong_size_raises() -> None:
    with pytest.raises(VelodyneDecodeError, match="512 bytes, got 1206"):
        decode_position_packet(bytes(1206))
