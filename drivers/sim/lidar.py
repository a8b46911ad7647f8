"""The simulated Velodyne's transport: real UDP datagrams, paced in real time.

:class:`SimLidarSender` takes packets from a :class:`~drivers.sim.lidar_model.VLP16Model`
as the rotor completes them and sends each, encoded by
``drivers.velodyne.codec.encode_packet``, to ``host:port`` (the runtime's LIDAR address
on loopback) at the packet's ``t_send``, so the jitter, bursts and losses of the model
reach the wire. Sim time is ``clock()``, which must advance at the real rate (the
default is ``anyio.current_time()`` minus the time at start; the simulated car passes its
own sim clock so the LIDAR, the vehicle and the truth file share one time base).

A refused send (nothing listening yet on loopback) is counted and ignored: like the real
sensor, the simulated one keeps streaming whether anyone listens or not.

Packets are made ``packets_per_cast`` at a time (one ray cast and one encode,
``VLP16Model.next_packets``) when the first of them is due, at the pose the model's
``pose(t)`` gives for the group's mid time (the simulated car predicts it a few ms
ahead), and each datagram still leaves at its own send time. Per packet, the Python and
numpy overhead of a cast is most of its cost, so the group is what keeps the simulated
car cheap beside the runtime it drives on a small machine.

``return_mode="dual"`` sends dual-return packets, as a VLP-16 in dual mode does (1508
packets/s): each simulated packet's 12 blocks become two packets of six block pairs (last
and strongest return, equal since the model has one return per ray), the second half a
packet period after the first. ``on_send(timestamp_us, t)`` (optional) is called after
every datagram sent, with the packet's timestamp field and the process time; the
benchmark uses it to time the path to the VESC.
"""

from __future__ import annotations

import socket
from collections import deque
from collections.abc import Callable

import anyio
import numpy as np
import structlog

from drivers.sim.lidar_model import HOUR_US, PacketBatch, VLP16Model
from drivers.velodyne.codec import ReturnMode, encode_packets
from drivers.velodyne.models import DATA_PACKET_SIZE

log = structlog.get_logger(__name__)

_RETURN_MODES: dict[str, ReturnMode] = {"strongest": "strongest", "last": "last", "dual": "dual"}

PACKETS_PER_CAST = 8  # 10.6 ms of packets per cast: the predicted pose is at most ~5 ms ahead

Datagram = tuple[float, int, bytes]  # (send time in sim time, timestamp field in us, bytes)


class SimLidarSender:
    """Streams a :class:`VLP16Model`'s packets over UDP in real time.

    ``clock`` returns the current sim time (s). Counters: ``sent`` datagrams,
    ``send_errors`` (refused or failed sends), ``late`` (packets sent more than 5 ms
    after their ``t_send`` because the loop was busy). When the loop falls more than
    ``max_backlog`` seconds behind, the backlog is dropped (counted as lost).
    """

    def __init__(
        self,
        model: VLP16Model,
        host: str = "127.0.0.1",
        port: int = 2368,
        *,
        clock: Callable[[], float] | None = None,
        return_mode: str = "strongest",
        log_interval: float = 1.0,
        max_backlog: float = 0.5,
        packets_per_cast: int = PACKETS_PER_CAST,
    ) -> None:
        self.model = model
        self.host = host
        self.port = int(port)
        self._clock = clock
        if return_mode not in _RETURN_MODES:
            raise ValueError("return_mode must be 'strongest', 'last' or 'dual'")
        if packets_per_cast < 1:
            raise ValueError(f"packets_per_cast must be >= 1, got {packets_per_cast}")
        self.return_mode = return_mode
        self.packets_per_cast = int(packets_per_cast)
        # Called as on_send(timestamp_us, process_time) after each datagram is sent.
        self.on_send: Callable[[int, float], None] | None = None
        self.log_interval = float(log_interval)
        self.max_backlog = float(max_backlog)
        self.sent = 0
        self.send_errors = 0
        self.late = 0

    def datagrams(self, batch: PacketBatch) -> list[Datagram]:
        """The datagrams of ``batch`` as sent, in order: one per packet, or in dual mode
        two (six block pairs each, the second half a packet period later)."""
        n = len(batch)
        if n == 0:
            return []
        t_send, stamps = batch.t_send, batch.timestamp_us
        az, dist = batch.azimuth_deg, batch.distance_m
        if self.return_mode == "dual":
            half = 0.5 * self.model.period
            k = np.arange(2)
            # Block pairs: (last, strongest) at one azimuth, the same range.
            az = np.repeat(az.reshape(n, 2, 6), 2, axis=2).reshape(2 * n, 12)
            dist = np.repeat(dist.reshape(n, 2, 6, -1), 2, axis=2).reshape(2 * n, 12, -1)
            t_send = np.maximum.accumulate((t_send[:, None] + k * half).ravel())
            stamps = (stamps[:, None] + k * round(half * 1e6)).ravel() % HOUR_US
        payload = encode_packets(
            az,
            dist,
            timestamp_us=stamps,
            model=self.model.spec,
            return_mode=_RETURN_MODES[self.return_mode],
        )
        return [
            (float(t), int(ts), payload[i * DATA_PACKET_SIZE : (i + 1) * DATA_PACKET_SIZE])
            for i, (t, ts) in enumerate(zip(t_send, stamps, strict=True))
        ]

    def due(self, now: float) -> list[Datagram]:
        """The datagrams of every packet complete by ``now`` not yet made, a group at a time."""
        out: list[Datagram] = []
        while self.model.nominal_send_time(self.model.next_index) <= now + 1e-12:
            out.extend(self.datagrams(self.model.next_packets(self.packets_per_cast)))
        return out

    async def run(self, duration: float | None = None) -> None:
        """Send packets until cancelled (or for ``duration`` seconds of sim time)."""
        if self._clock is None:
            start = anyio.current_time()

            def clock() -> float:
                return anyio.current_time() - start + self.model.t0

        else:
            clock = self._clock
        t_stop = None if duration is None else clock() + duration
        held: deque[Datagram] = deque()
        next_log = clock() + self.log_interval
        # A plain non-blocking socket: a datagram on loopback is one send() call, with no
        # event-loop round trip per packet (a full buffer counts as a failed send).
        family, kind, proto, _, address = socket.getaddrinfo(
            self.host, self.port, type=socket.SOCK_DGRAM
        )[0]
        sock = socket.socket(family, kind, proto)
        try:
            sock.setblocking(False)
            sock.connect(address)
            log.info("sim.lidar.start", host=self.host, port=self.port, model=self.model.spec.name)
            while t_stop is None or clock() < t_stop:
                now = clock()
                behind = now - self.model.nominal_send_time(self.model.next_index)
                if behind > self.max_backlog:
                    # Stalled (suspended, debugger): drop the backlog instead of a flood.
                    dropped = self.model.skip_until(now - self.max_backlog)
                    log.warning("sim.lidar.stalled", behind_s=behind, dropped=dropped)
                held.extend(self.due(now))
                while held and held[0][0] <= now:
                    t_send, stamp, datagram = held.popleft()
                    if now - t_send > 0.005:
                        self.late += 1
                    try:
                        sock.send(datagram)
                        self.sent += 1
                        if self.on_send is not None:
                            self.on_send(stamp, anyio.current_time())
                    except OSError:
                        # ECONNREFUSED from an earlier datagram's ICMP (nobody listens
                        # yet), or a full socket buffer.
                        self.send_errors += 1
                if now >= next_log:
                    log.info(
                        "sim.lidar.stats",
                        sent=self.sent,
                        lost=self.model.lost,
                        send_errors=self.send_errors,
                        late=self.late,
                    )
                    next_log = now + self.log_interval
                wake = self.model.nominal_send_time(self.model.next_index)
                if held:
                    wake = min(wake, held[0][0])
                await anyio.sleep(max(0.0, wake - clock()))
        finally:
            sock.close()
