"""The Velodyne UDP receiver over a real loopback socket, feeding the assembler."""

from __future__ import annotations

import socket

import anyio
import anyio.lowlevel
import pytest

from drivers.velodyne.assembly import RotationAssembler
from drivers.velodyne.udp import VelodyneReceiver
from tests.unit.velodyne.synth import stream

pytestmark = pytest.mark.hil


def _sender(host: str) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    return s


async def test_packets_to_scans_with_filtering_and_drops() -> None:
    payloads, _times = stream(240)  # a bit over three rotations at 600 RPM
    asm = RotationAssembler()
    asm.add_sector("front", -0.5, 0.5)
    scans = []
    async with VelodyneReceiver("127.0.0.1", 0, sensor_ip="127.0.0.1") as rx:
        assert rx.local_address is not None
        assert rx.rcvbuf_bytes_got > 0  # what the kernel granted (capped by rmem_max)
        dest = rx.local_address
        sensor = _sender("127.0.0.1")
        try:
            foreign = _sender("127.0.0.2")
        except OSError:
            pytest.skip("cannot bind 127.0.0.2 on this host")
        with sensor, foreign:
            foreign.sendto(payloads[0], dest)  # right size, wrong sender
            sensor.sendto(b"\x00" * 100, dest)  # right sender, wrong size
            sensor.sendto(payloads[0][:512], dest)
            with anyio.fail_after(10):
                for i, p in enumerate(payloads):
                    sensor.sendto(p, dest)
                    payload, now = await rx.receive()
                    assert payload == p
                    scans += asm.feed(payload, now)
                    if i % 20 == 0:
                        await anyio.lowlevel.checkpoint()
        assert rx.accepted == len(payloads)
        assert rx.dropped_source == 1
        assert rx.dropped_size == 2
        assert rx.received == len(payloads) + 3
    full = [s for s in scans if s.sector is None]
    front = [s for s in scans if s.sector == "front"]
    assert len(full) == asm.rotations >= 2
    assert len(front) >= 2
    for s in full:
        assert s.oldest < s.stamp <= s.received
    assert asm.lost_packets == 0 and asm.invalid_packets == 0


async def test_iteration_and_idle_summary() -> None:
    payloads, _times = stream(3)
    async with VelodyneReceiver("127.0.0.1", 0, log_interval=0.05) as rx:
        assert rx.local_address is not None
        with _sender("127.0.0.1") as s:
            for p in payloads:
                s.sendto(p, rx.local_address)
            got = []
            with anyio.fail_after(5):
                async for payload, now in rx:
                    got.append((payload, now))
                    if len(got) == 3:
                        break
        assert [p for p, _t in got] == payloads
        assert got[0][1] <= got[1][1] <= got[2][1]
        # No traffic: receive() keeps waiting (logging idle summaries) until cancelled.
        with anyio.move_on_after(0.2) as scope:
            await rx.receive()
        assert scope.cancelled_caught


async def test_receive_batch_drains_the_queue_with_the_same_filters() -> None:
    payloads, _times = stream(30)
    async with VelodyneReceiver("127.0.0.1", 0, sensor_ip="127.0.0.1") as rx:
        assert rx.local_address is not None
        dest = rx.local_address
        with _sender("127.0.0.1") as sensor:
            # Queue a burst (with one wrong-size datagram in it) before reading anything.
            for i, p in enumerate(payloads):
                sensor.sendto(p, dest)
                if i == 10:
                    sensor.sendto(b"\x01" * 50, dest)
            got: list[bytes] = []
            calls = 0
            with anyio.fail_after(10):
                while len(got) < len(payloads):
                    batch = await rx.receive_batch(8)
                    assert 1 <= len(batch) <= 8
                    got += [p for p, _t in batch]
                    calls += 1
    assert got == payloads  # in order, none lost, none doubled
    assert calls < len(payloads)  # the burst came out in batches
    assert rx.dropped_size == 1 and rx.accepted == len(payloads)
