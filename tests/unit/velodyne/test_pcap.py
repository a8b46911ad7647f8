"""The stdlib pcap reader: byte orders, timestamp resolutions and link layers."""

from __future__ import annotations

import ipaddress
import struct
from pathlib import Path

import pytest

from drivers.velodyne.pcap import PcapError, PcapStats, read_pcap

PAYLOAD = bytes(range(256)) * 4 + b"velodyne"


def ipv4_udp(
    payload: bytes, *, src: str = "192.168.1.201", dport: int = 2368, frag: int = 0, proto: int = 17
) -> bytes:
    udp = struct.pack(">HHHH", 2368, dport, 8 + len(payload), 0) + payload
    hdr = struct.pack(
        ">BBHHHBBH4s4s",
        0x45,
        0,
        20 + len(udp),
        1,
        frag,
        64,
        proto,
        0,
        ipaddress.IPv4Address(src).packed,
        ipaddress.IPv4Address("192.168.1.77").packed,
    )
    return hdr + udp


def ipv6_udp(payload: bytes, *, src: str = "fe80::1", dport: int = 2368) -> bytes:
    udp = struct.pack(">HHHH", 2368, dport, 8 + len(payload), 0) + payload
    hdr = struct.pack(
        ">IHBB16s16s",
        6 << 28,
        len(udp),
        17,
        64,
        ipaddress.IPv6Address(src).packed,
        ipaddress.IPv6Address("fe80::2").packed,
    )
    return hdr + udp


def ether(ip: bytes, ethertype: int = 0x0800, vlans: int = 0) -> bytes:
    head = b"\x01" * 6 + b"\x02" * 6
    for _ in range(vlans):
        head += struct.pack(">HH", 0x8100, 7)
    return head + struct.pack(">H", ethertype) + ip


def sll(ip: bytes) -> bytes:
    return struct.pack(">HHH8sH", 0, 1, 6, b"\x03" * 8, 0x0800) + ip


def sll2(ip: bytes) -> bytes:
    return struct.pack(">HHIHBB8s", 0x0800, 0, 2, 1, 0, 6, b"\x03" * 8) + ip


def write_pcap(
    path: Path,
    frames: list[bytes],
    *,
    link: int = 1,
    order: str = "<",
    nano: bool = False,
    t0: float = 1000.25,
) -> None:
    magic = 0xA1B23C4D if nano else 0xA1B2C3D4
    out = struct.pack(order + "IHHiIII", magic, 2, 4, 0, 0, 65535, link)
    for i, f in enumerate(frames):
        t = t0 + i * 0.5
        sec = int(t)
        frac = round((t - sec) * (1e9 if nano else 1e6))
        out += struct.pack(order + "IIII", sec, frac, len(f), len(f)) + f
    path.write_bytes(out)


@pytest.mark.parametrize("order", ["<", ">"])
@pytest.mark.parametrize("nano", [False, True])
def test_byte_orders_and_resolutions(tmp_path: Path, order: str, nano: bool) -> None:
    p = tmp_path / "x.pcap"
    write_pcap(
        p, [ether(ipv4_udp(PAYLOAD)), ether(ipv4_udp(b"pos", dport=8308))], order=order, nano=nano
    )
    recs = list(read_pcap(p))
    assert [(r.src_ip, r.dst_port, r.payload) for r in recs] == [
        ("192.168.1.201", 2368, PAYLOAD),
        ("192.168.1.201", 8308, b"pos"),
    ]
    assert recs[0].timestamp == pytest.approx(1000.25, abs=1e-6)
    assert recs[1].timestamp == pytest.approx(1000.75, abs=1e-6)


@pytest.mark.parametrize(
    ("link", "frame"),
    [
        (1, ether(ipv4_udp(PAYLOAD), vlans=1)),
        (1, ether(ipv4_udp(PAYLOAD), vlans=2)),
        (113, sll(ipv4_udp(PAYLOAD))),
        (276, sll2(ipv4_udp(PAYLOAD))),
        (101, ipv4_udp(PAYLOAD)),
        (228, ipv4_udp(PAYLOAD)),
    ],
    ids=["vlan", "qinq", "sll", "sll2", "raw", "ipv4"],
)
def test_link_layers(tmp_path: Path, link: int, frame: bytes) -> None:
    p = tmp_path / "x.pcap"
    write_pcap(p, [frame], link=link)
    (rec,) = read_pcap(p)
    assert rec.payload == PAYLOAD and rec.dst_port == 2368 and rec.src_ip == "192.168.1.201"


def test_ipv6(tmp_path: Path) -> None:
    p = tmp_path / "x.pcap"
    write_pcap(p, [ether(ipv6_udp(PAYLOAD), ethertype=0x86DD)])
    (rec,) = read_pcap(p)
    assert rec.src_ip == "fe80::1" and rec.payload == PAYLOAD


def test_skips_and_counts(tmp_path: Path) -> None:
    p = tmp_path / "x.pcap"
    frames = [
        ether(ipv4_udp(PAYLOAD, proto=6)),  # TCP
        ether(ipv4_udp(PAYLOAD, frag=0x2000)),  # more fragments
        ether(b"\x00" * 30, ethertype=0x0806),  # ARP
        ether(ipv4_udp(PAYLOAD))[:-10],  # cut by the snaplen
        ether(ipv4_udp(PAYLOAD)),
    ]
    write_pcap(p, frames)
    data = p.read_bytes()
    p.write_bytes(data + b"\x00" * 7)  # the file ends inside a record header
    st = PcapStats()
    recs = list(read_pcap(p, stats=st))
    assert len(recs) == 1
    assert (st.records, st.not_udp, st.fragments, st.truncated) == (5, 2, 1, 1)
    assert st.truncated_file


def test_rejects_pcapng_and_garbage(tmp_path: Path) -> None:
    p = tmp_path / "x.pcapng"
    p.write_bytes(b"\x0a\x0d\x0d\x0a" + bytes(40))
    with pytest.raises(PcapError, match="pcapng"):
        list(read_pcap(p))
    p.write_bytes(b"hello world, not a capture")
    with pytest.raises(PcapError, match="not a libpcap"):
        list(read_pcap(p))
    p.write_bytes(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 147))
    with pytest.raises(PcapError, match="link type 147"):
        list(read_pcap(p))
