"""Read UDP datagrams from classic libpcap capture files (``.pcap``).

``read_pcap(path)`` yields ``PcapRecord(timestamp, src_ip, dst_port, payload)`` for
every complete, unfragmented UDP datagram over IPv4 or IPv6, in file order.

Supported: classic libpcap files in both byte orders, with microsecond
(magic a1b2c3d4) and nanosecond (a1b23c4d) timestamps; link types Ethernet (1), with
any number of 802.1Q / 802.1ad VLAN tags, Linux cooked capture v1 (SLL, 113) and v2
(SLL2, 276), raw IP (101, 228, 229) and BSD loopback (0). pcapng is not supported
(re-save with ``editcap -F pcap``); it raises ``PcapError`` saying so.

Why the standard library (``struct``) and not dpkt or scapy: the classic format is
a 24-byte header plus 16-byte record headers, and the link and IP layers needed
here are a few fixed offsets, so about a hundred lines cover it. A dependency would
add install weight for the car's image (scapy is large and slow to import) and, for
dpkt, one more package whose API we would track, for no gain in what we can read.
"""

from __future__ import annotations

import ipaddress
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, NamedTuple

__all__ = ["PcapError", "PcapRecord", "PcapStats", "read_pcap"]

_MAGIC = {
    b"\xd4\xc3\xb2\xa1": ("<", 1e-6),  # little-endian, microseconds
    b"\xa1\xb2\xc3\xd4": (">", 1e-6),
    b"\x4d\x3c\xb2\xa1": ("<", 1e-9),  # little-endian, nanoseconds
    b"\xa1\xb2\x3c\x4d": (">", 1e-9),
}
_PCAPNG = b"\x0a\x0d\x0d\x0a"

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276

_VLAN_TYPES = (0x8100, 0x88A8, 0x9100)
_ETH_IPV4 = 0x0800
_ETH_IPV6 = 0x86DD
_UDP = 17


class PcapError(ValueError):
    """The file is not a classic libpcap capture this reader understands."""


class PcapRecord(NamedTuple):
    """One UDP datagram: capture time (s since the epoch), source IP, destination port, payload."""

    timestamp: float
    src_ip: str
    dst_port: int
    payload: bytes


@dataclass
class PcapStats:
    """What ``read_pcap`` saw besides the datagrams it yielded."""

    records: int = 0
    udp: int = 0
    not_udp: int = 0
    fragments: int = 0
    truncated: int = 0  # datagrams cut short by the capture's snaplen
    truncated_file: bool = False  # the file ended inside a record
    link_type: int = -1


def read_pcap(path: str | Path, *, stats: PcapStats | None = None) -> Iterator[PcapRecord]:
    """Yield the UDP datagrams of a classic libpcap file (see the module docstring).

    Pass a ``PcapStats`` to learn what was skipped. Raises ``PcapError`` for a file
    that is not a classic pcap or has an unsupported link type.
    """
    st = stats if stats is not None else PcapStats()
    with open(path, "rb") as fh:
        yield from _read(fh, st, str(path))


def _read(fh: BinaryIO, st: PcapStats, name: str) -> Iterator[PcapRecord]:
    header = fh.read(24)
    if len(header) < 24:
        raise PcapError(f"{name}: too short for a pcap header ({len(header)} bytes)")
    magic = header[:4]
    if magic == _PCAPNG:
        raise PcapError(f"{name}: pcapng is not supported; convert with 'editcap -F pcap'")
    if magic not in _MAGIC:
        raise PcapError(f"{name}: not a libpcap file (magic {magic.hex()})")
    order, tick = _MAGIC[magic]
    link = struct.unpack(order + "I", header[20:24])[0] & 0x0FFFFFFF  # upper bits: FCS info
    st.link_type = link
    if link not in (
        LINKTYPE_NULL,
        LINKTYPE_ETHERNET,
        LINKTYPE_RAW,
        LINKTYPE_LINUX_SLL,
        LINKTYPE_IPV4,
        LINKTYPE_IPV6,
        LINKTYPE_LINUX_SLL2,
    ):
        raise PcapError(f"{name}: unsupported link type {link}")
    rec_hdr = struct.Struct(order + "IIII")
    while True:
        rh = fh.read(16)
        if not rh:
            return
        if len(rh) < 16:
            st.truncated_file = True
            return
        sec, frac, incl, _orig = rec_hdr.unpack(rh)
        frame = fh.read(incl)
        if len(frame) < incl:
            st.truncated_file = True
            return
        st.records += 1
        rec = _udp_of(frame, link, order, st)
        if rec is not None:
            src, dport, payload = rec
            st.udp += 1
            yield PcapRecord(sec + frac * tick, src, dport, payload)


def _udp_of(frame: bytes, link: int, order: str, st: PcapStats) -> tuple[str, int, bytes] | None:
    """The (source IP, destination port, payload) of a UDP frame, else None."""
    off = 0
    if link == LINKTYPE_ETHERNET:
        if len(frame) < 14:
            st.not_udp += 1
            return None
        etype = struct.unpack_from(">H", frame, 12)[0]
        off = 14
        while etype in _VLAN_TYPES and len(frame) >= off + 4:
            etype = struct.unpack_from(">H", frame, off + 2)[0]
            off += 4
    elif link == LINKTYPE_LINUX_SLL:
        if len(frame) < 16:
            st.not_udp += 1
            return None
        etype = struct.unpack_from(">H", frame, 14)[0]
        off = 16
    elif link == LINKTYPE_LINUX_SLL2:
        if len(frame) < 20:
            st.not_udp += 1
            return None
        etype = struct.unpack_from(">H", frame, 0)[0]
        off = 20
    elif link == LINKTYPE_NULL:
        if len(frame) < 5:
            st.not_udp += 1
            return None
        # The address family is in the capturing host's byte order; 2 is AF_INET,
        # and AF_INET6 is 24, 28 or 30 depending on the BSD.
        family = struct.unpack_from(order + "I", frame, 0)[0]
        etype = _ETH_IPV4 if family == 2 else _ETH_IPV6 if family in (24, 28, 30) else -1
        off = 4
    else:  # raw IP: the version nibble says which
        if not frame:
            st.not_udp += 1
            return None
        version = frame[0] >> 4
        etype = _ETH_IPV4 if version == 4 else _ETH_IPV6 if version == 6 else -1
    if etype == _ETH_IPV4:
        return _ipv4(frame, off, st)
    if etype == _ETH_IPV6:
        return _ipv6(frame, off, st)
    st.not_udp += 1
    return None


def _udp_payload(frame: bytes, off: int, end: int, st: PcapStats) -> tuple[int, bytes] | None:
    if end - off < 8:
        st.truncated += 1
        return None
    _sport, dport, length = struct.unpack_from(">HHH", frame, off)
    if length < 8:
        st.not_udp += 1
        return None
    if off + length > min(end, len(frame)):
        st.truncated += 1
        return None
    return dport, frame[off + 8 : off + length]


def _ipv4(frame: bytes, off: int, st: PcapStats) -> tuple[str, int, bytes] | None:
    if len(frame) < off + 20 or frame[off] >> 4 != 4:
        st.not_udp += 1
        return None
    ihl = (frame[off] & 0x0F) * 4
    total = struct.unpack_from(">H", frame, off + 2)[0]
    flags_frag = struct.unpack_from(">H", frame, off + 6)[0]
    if frame[off + 9] != _UDP:
        st.not_udp += 1
        return None
    if flags_frag & 0x3FFF:  # more-fragments flag or a fragment offset
        st.fragments += 1
        return None
    src = str(ipaddress.IPv4Address(frame[off + 12 : off + 16]))
    got = _udp_payload(frame, off + ihl, off + total, st)
    if got is None:
        return None
    return src, got[0], got[1]


def _ipv6(frame: bytes, off: int, st: PcapStats) -> tuple[str, int, bytes] | None:
    if len(frame) < off + 40 or frame[off] >> 4 != 6:
        st.not_udp += 1
        return None
    # Extension headers are not followed: a Velodyne never sends them.
    if frame[off + 6] != _UDP:
        st.not_udp += 1
        return None
    payload_len = struct.unpack_from(">H", frame, off + 4)[0]
    src = str(ipaddress.IPv6Address(frame[off + 8 : off + 24]))
    got = _udp_payload(frame, off + 40, off + 40 + payload_len, st)
    if got is None:
        return None
    return src, got[0], got[1]
