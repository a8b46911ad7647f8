"""The simulated LIDAR over a real UDP socket on loopback, decoded by the real codec."""

from __future__ import annotations

import socket

import anyio
import numpy as np

from drivers.sim.lidar import SimLidarSender
from drivers.sim.lidar_model import LidarFlaws, VLP16Model
from drivers.sim.world import load_world
from drivers.velodyne.codec import decode_packet


async def test_sender_streams_decodable_vlp16_packets() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    port = rx.getsockname()[1]
    world = load_world("long_corridor")
    model = VLP16Model(world, pose=lambda t: (0.0, 0.0, 0.0), flaws=LidarFlaws.ideal())
    sender = SimLidarSender(model, "127.0.0.1", port)
    got: list[bytes] = []
    try:
        # Twenty packets however long the machine takes to send them (a run of a fixed
        # duration sends none if the loop is starved past its end before it starts).
        with anyio.move_on_after(10.0):
            async with anyio.create_task_group() as tg:
                tg.start_soon(sender.run)
                while len(got) < 20:
                    await anyio.wait_readable(rx)
                    got.append(rx.recv(2048))
                tg.cancel_scope.cancel()
    finally:
        rx.close()
    assert len(got) >= 20
    assert all(len(p) == 1206 for p in got)
    batches = [decode_packet(p, model="VLP-16") for p in got]
    stamps = np.array([b.packet_timestamp_us[0] for b in batches])
    assert np.all(np.diff(stamps) > 0)
    assert batches[0].product_id == 0x22
    # The corridor's side walls come back at the right range on the level rings.
    b = batches[5]
    level = np.isin(b.ring, [7, 8]) & b.valid
    assert level.any()
    assert np.all(b.distance[level] < 60.0)
    assert sender.sent >= 20


async def test_sender_ignores_nobody_listening() -> None:
    # A port with nothing bound: the datagrams go nowhere (asyncio may report ICMP
    # refusals, which the sender counts) and the sender keeps streaming.
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    model = VLP16Model(
        load_world("open_room"), pose=lambda t: (1.5, 5.0, 0.0), flaws=LidarFlaws.ideal()
    )
    sender = SimLidarSender(model, "127.0.0.1", port)
    # Ten datagrams however long the machine takes (not a duration: see the test above).
    with anyio.fail_after(10.0):
        async with anyio.create_task_group() as tg:
            tg.start_soon(sender.run)
            while sender.sent + sender.send_errors < 10:  # noqa: ASYNC110 - a counter
                await anyio.sleep(0.005)
            tg.cancel_scope.cancel()
    assert sender.sent + sender.send_errors >= 10
