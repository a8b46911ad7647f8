"""The sensor's packet clock, mapped onto the process clock.

A packet's arrival time on the host is when the process read it, which includes
whatever held it up: the socket queue while the event loop was busy, or a batch read
that takes many packets at once. Stamping records with it would make a backlog look
fresh (a scan read 80 ms late would pass for new data) and bunch the stamps of scans
read together, which is noise in every rate computed from them (the follower's
derivative). The sensor's own timestamps (microseconds past the hour, from its
crystal or GPS) are evenly spaced whatever the host does.

:class:`SensorClock` places each packet at ``sensor time + offset`` on the process
clock. The offset is the lowest ``arrival - sensor time`` seen, the least-delayed
packet, so a packet's placed time is its arrival time less the delay it had beyond
the quickest one. The offset may rise by at most :data:`DRIFT` seconds per second of
sensor time, so it follows the two clocks' drift (a free-running sensor crystal is
off by tens of ppm) but not a backlog; a time jump (GPS sync, a sensor restart) or a
lag beyond :data:`MAX_LAG` starts it afresh. A placed time is never later than the
arrival: data cannot be newer than its receipt.
"""

from __future__ import annotations

HOUR_US = 3_600_000_000
#: A timestamp step beyond this (1 s) is a resync or a restart, not loss or delay.
TIME_JUMP_US = 1_000_000
#: s/s: how fast the offset may rise; 1000 ppm, well above a crystal's drift.
DRIFT = 1e-3
#: s: a packet this much later than the offset predicts restarts the mapping.
MAX_LAG = 1.0


def timestamp_step_us(ts: int, last: int) -> int:
    """The step from ``last`` to ``ts`` (both µs past the hour), across the hour's wrap."""
    dt = ts - last
    if dt < -HOUR_US // 2:
        dt += HOUR_US
    elif dt > HOUR_US // 2:
        dt -= HOUR_US
    return dt


class SensorClock:
    """Process-clock times for packets, from their sensor timestamps (module doc)."""

    __slots__ = ("_offset", "_sensor", "resets")

    def __init__(self) -> None:
        self._sensor = 0.0  # s: the sensor's time, unwrapped, since the first packet
        self._offset: float | None = None
        self.resets = 0  # how often the mapping started afresh (after the first packet)

    def place(self, step_us: int | None, arrival: float) -> float:
        """The process-clock time of the packet that arrived at ``arrival``.

        ``step_us`` is its timestamp's step from the previous packet placed
        (:func:`timestamp_step_us`), or None for the first packet or after a time
        jump: then the mapping starts afresh at this packet. Steps must move forward
        (late and repeated packets are not placed).
        """
        if step_us is None or self._offset is None:
            self._start(arrival)
            return arrival
        step = step_us * 1e-6
        self._sensor += step
        lag = arrival - self._sensor - self._offset
        if lag > MAX_LAG:
            self._start(arrival)
            return arrival
        if lag < 0.0:
            self._offset += lag  # the quickest packet yet
        else:
            self._offset += min(lag, DRIFT * step)
        return min(arrival, self._sensor + self._offset)

    def _start(self, arrival: float) -> None:
        if self._offset is not None:
            self.resets += 1
        self._sensor = 0.0
        self._offset = arrival


__all__ = ["DRIFT", "HOUR_US", "MAX_LAG", "TIME_JUMP_US", "SensorClock", "timestamp_step_us"]
