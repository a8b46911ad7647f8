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

``return_mode="dual"`` sends dual-return packets, as a VLP-16 in dual mode does (1508
packets/s): each simulated packet's 12 blocks become two packets of six block pairs (last
and strongest return, equal since the model has one return per ray), the second half a
packet period after the first. ``on_send(packet, t)`` (optional) is called after every
datagram sent, with the process time; the benchmark uses it to time the path to the VESC.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable, Iterable

import anyio
import numpy as np
import structlog

from drivers.sim.lidar_model import SimPacket, VLP16Model
from drivers.velodyne.codec import ReturnMode, encode_packet

log = structlog.get_logger(__name__)

_RETURN_MODES: dict[str, ReturnMode] = {"strongest": "strongest", "last": "last", "dual": "dual"}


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
    ) -> None:
        self.model = model
        self.host = host
        self.port = int(port)
        self._clock = clock
        if return_mode not in _RETURN_MODES:
            raise ValueError("return_mode must be 'strongest', 'last' or 'dual'")
        self.return_mode = return_mode
        # Called as on_send(packet, process_time) after each datagram is sent.
        self.on_send: Callable[[SimPacket, float], None] | None = None
        self.log_interval = float(log_interval)
        self.max_backlog = float(max_backlog)
        self.sent = 0
        self.send_errors = 0
        self.late = 0

    def encode(self, pkt: SimPacket) -> bytes:
        """The 1206-byte datagram for one simulated packet."""
        return encode_packet(
            pkt.azimuth_deg,
            pkt.distance_m,
            timestamp_us=pkt.timestamp_us,
            model=self.model.spec,
            return_mode=_RETURN_MODES[self.return_mode],
        )

    def split(self, packets: Iterable[SimPacket]) -> list[SimPacket]:
        """The packets as sent: unchanged, or in dual mode two per simulated packet."""
        if self.return_mode != "dual":
            return list(packets)
        half = 0.5 * self.model.period
        half_us = round(half * 1e6)
        out: list[SimPacket] = []
        for p in packets:
            for k in (0, 1):
                blocks = slice(6 * k, 6 * k + 6)
                out.append(
                    dataclasses.replace(
                        p,
                        # Block pairs: (last, strongest) at one azimuth, the same range.
                        azimuth_deg=np.repeat(p.azimuth_deg[blocks], 2),
                        distance_m=np.repeat(p.distance_m[blocks], 2, axis=0),
                        timestamp_us=p.timestamp_us + k * half_us,
                        t_send=p.t_send + k * half,
                        t=p.t + k * half,
                    )
                )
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
        held: deque[SimPacket] = deque()
        next_log = clock() + self.log_interval
        async with await anyio.create_connected_udp_socket(
            remote_host=self.host, remote_port=self.port
        ) as sock:
            log.info("sim.lidar.start", host=self.host, port=self.port, model=self.model.spec.name)
            while t_stop is None or clock() < t_stop:
                now = clock()
                behind = now - self.model.nominal_send_time(self.model.next_index)
                if behind > self.max_backlog:
                    # Stalled (suspended, debugger): drop the backlog instead of a flood.
                    dropped = self.model.skip_until(now - self.max_backlog)
                    log.warning("sim.lidar.stalled", behind_s=behind, dropped=dropped)
                held.extend(self.split(self.model.packets_until(now)))
                while held and held[0].t_send <= now:
                    pkt = held.popleft()
                    if now - pkt.t_send > 0.005:
                        self.late += 1
                    try:
                        await sock.send(self.encode(pkt))
                        self.sent += 1
                        if self.on_send is not None:
                            self.on_send(pkt, anyio.current_time())
                    except OSError:
                        # ECONNREFUSED from an earlier datagram's ICMP: nobody listens yet.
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
                    wake = min(wake, held[0].t_send)
                await anyio.sleep(max(0.0, wake - clock()))
