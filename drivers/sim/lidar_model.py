"""The simulated Velodyne (VLP-16 by default) as a sensor model, independent of sockets.

For each data packet it produces what the real sensor would have measured: the 12 block
azimuths (deg, sensor frame, clockwise from the sensor's front, taken at each block's
first firing) and the (12, 32) distances (m, 0 = no return), each record cast at its own
firing time from the model table in :mod:`drivers.velodyne.models` (VLP-16: 2.304 µs
between lasers, 55.296 µs per sequence of 16, two sequences per block, so 1.327 ms and
753.5 packets/s; the rotor turns 360°·rpm/60 per second, 4.78° per packet at 600 RPM).
Encoding into a 1206-byte datagram is ``drivers.velodyne.codec.encode_packet``.

Casting. The lasers of one firing sequence are cast as one vertical fan
(:meth:`~drivers.sim.raycast.RayCaster.cast_fans`: one 2-D ray per fan for the walls,
which is what makes the 16-ring sensor cheap) at the rotor azimuth of the sequence's
mean firing time (:attr:`VLP16Model.sequence_time_s`), not each record at its own
firing time. The VLP-16's lasers fire 2.304 µs (0.0083° at 600 RPM) apart, so a
sequence spans 15 × 2.304 µs = 0.124° and a record's direction is off by at most
±0.062° (1.1 cm across at 10 m, 1 mm at 1 m; the 32-laser models: about the same),
a third of the real beam's width (3 mrad = 0.17° horizontal divergence). The ranges
are exact for the fan's direction (the caster's fan path equals its general path).

Geometry. The car's pose (robot origin = rear axle centre on the floor, see
``drivers.sim.vehicle``) comes from a ``pose(t)`` callable or is passed per call; it is
taken at the packet's mid time, as are the obstacles' positions (the car moves 1.3 mm per
packet at 1 m/s). The sensor sits at ``MountPose`` (x, y ahead/left of the robot origin,
z above the floor) and is yawed by ``yaw_deg`` (counter-clockwise, REP 103: the lab
report's car has its sensor turned by 60°). A record with sensor azimuth ``az`` (deg,
clockwise) points at ``car_yaw + radians(yaw_deg - az)`` in the world, at its laser's
elevation.

Flaws (:class:`LidarFlaws`), each configurable and drawn from one seeded
``numpy.random.Generator`` so a run is reproducible:

- no return below ``min_range`` (0.4 m) or beyond ``max_range`` (100 m);
- random dropouts: each record is zeroed with probability ``dropout`` (0.2; the real
  captures show 10–35 % zeros overall, rays into the sky included);
- Gaussian range noise (σ ``noise_sigma`` = 0.01 m);
- irregular send timing: every packet leaves a half-normal delay (σ ``jitter``) after
  it is complete, and with probability ``burst_probability`` a burst starts, holding
  that packet and the next few (``burst_packets``) until the last of them is complete,
  so they leave back to back;
- lost packets: with probability ``loss_probability`` a packet is never sent (the rotor
  and the timestamps move on, as on a real network).

Send times never go backwards (UDP on loopback keeps order).

Batches. :meth:`VLP16Model.next_packets` makes ``count`` packets in one cast, at one
pose and one obstacle time (the batch's mid time by default), as arrays
(:class:`PacketBatch`); the flaws are the same as :meth:`~VLP16Model.next_packet`'s,
drawn a batch at a time (same distributions, a different random stream). The real-time
sender (``drivers.sim.lidar``) and the lockstep scenario runner
(``firmware_host.scenarios.lockstep``) use it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.sim.raycast import RayCaster
from drivers.sim.world import World
from drivers.velodyne.models import BLOCKS_PER_PACKET, RECORDS_PER_BLOCK, ModelSpec, get_model

FloatArray = npt.NDArray[np.float64]
PoseFn = Callable[[float], Sequence[float]]

HOUR_US = 3_600_000_000


@dataclass(frozen=True)
class MountPose:
    """The sensor's pose on the car: position (m) relative to the robot origin (the rear
    axle centre on the floor; ``z`` is the height above the floor) and yaw (deg, CCW)."""

    x: float = 0.10
    y: float = 0.0
    z: float = 0.15
    yaw_deg: float = 60.0


@dataclass(frozen=True)
class LidarFlaws:
    """The sensor's flaws (see the module docstring); :meth:`ideal` turns them all off."""

    min_range: float = 0.4
    max_range: float = 100.0
    dropout: float = 0.2
    noise_sigma: float = 0.01
    jitter: float = 0.0003
    burst_probability: float = 0.002
    burst_packets: tuple[int, int] = (3, 15)
    loss_probability: float = 0.001

    def __post_init__(self) -> None:
        for name in ("dropout", "burst_probability", "loss_probability"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"LidarFlaws.{name} must be in [0, 1], got {value}")
        for name in ("min_range", "noise_sigma", "jitter"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"LidarFlaws.{name} must be >= 0")
        if not self.max_range > self.min_range:
            raise ValueError("LidarFlaws.max_range must exceed min_range")
        lo, hi = self.burst_packets
        if not 1 <= lo <= hi:
            raise ValueError("LidarFlaws.burst_packets must be (min, max) with 1 <= min <= max")

    @classmethod
    def ideal(cls, max_range: float = 100.0) -> LidarFlaws:
        """A perfect sensor: every return, exact ranges, on-time packets, none lost."""
        return cls(
            min_range=0.0,
            max_range=max_range,
            dropout=0.0,
            noise_sigma=0.0,
            jitter=0.0,
            burst_probability=0.0,
            loss_probability=0.0,
        )


@dataclass(frozen=True, eq=False)
class SimPacket:
    """One simulated data packet.

    ``timestamp_us``: µs past the top of the hour of the first firing (the packet's
    timestamp field); ``t_send``: sim time (s) at which it should leave;
    ``azimuth_deg`` (12,): block azimuths; ``distance_m`` (12, 32): ranges, 0 = no
    return; ``t``: sim time of the first firing; ``index``: packet number since start.
    """

    timestamp_us: int
    t_send: float
    azimuth_deg: FloatArray
    distance_m: FloatArray
    t: float = 0.0
    index: int = 0


@dataclass
class PacketBatch:
    """Packets as arrays: send times (n,) (monotonic), block azimuths (n, 12) (deg),
    ranges (n, 12, 32) (m, 0 = no return), timestamps (n,) (µs past the hour)."""

    t_send: FloatArray
    azimuth_deg: FloatArray
    distance_m: FloatArray
    timestamp_us: npt.NDArray[np.int64]

    @classmethod
    def empty(cls) -> PacketBatch:
        """No packets."""
        return cls(
            np.zeros(0),
            np.zeros((0, BLOCKS_PER_PACKET)),
            np.zeros((0, BLOCKS_PER_PACKET, RECORDS_PER_BLOCK)),
            np.zeros(0, dtype=np.int64),
        )

    def __len__(self) -> int:
        return int(self.t_send.size)

    def concat(self, other: PacketBatch) -> PacketBatch:
        """Both batches, in order."""
        return PacketBatch(
            np.concatenate([self.t_send, other.t_send]),
            np.concatenate([self.azimuth_deg, other.azimuth_deg]),
            np.concatenate([self.distance_m, other.distance_m]),
            np.concatenate([self.timestamp_us, other.timestamp_us]),
        )

    def split(self, t: float) -> tuple[PacketBatch, PacketBatch]:
        """(the packets sent by ``t``, the rest); send times are monotonic."""
        k = int(np.searchsorted(self.t_send, t, side="right"))
        return (
            PacketBatch(
                self.t_send[:k], self.azimuth_deg[:k], self.distance_m[:k], self.timestamp_us[:k]
            ),
            PacketBatch(
                self.t_send[k:], self.azimuth_deg[k:], self.distance_m[k:], self.timestamp_us[k:]
            ),
        )


class VLP16Model:
    """The simulated spinning LIDAR (VLP-16 by default; any single-return model in the
    table works). Packets come out in order from :meth:`next_packet` or
    :meth:`packets_until`.

    ``world`` may be a :class:`World` or a prepared :class:`RayCaster` (share one between
    sensors). ``t0`` is the sim time of packet 0's first firing, when the rotor is at
    ``start_azimuth_deg``; ``timestamp_offset_us`` is the sensor clock (µs past the
    hour) at ``t0``. ``seed`` seeds the flaws' generator (or pass a Generator).
    """

    def __init__(
        self,
        world: World | RayCaster,
        *,
        pose: PoseFn | None = None,
        mount: MountPose | None = None,
        rpm: float = 600.0,
        flaws: LidarFlaws | None = None,
        seed: int | np.random.Generator | None = 0,
        model: str | ModelSpec = "VLP-16",
        t0: float = 0.0,
        start_azimuth_deg: float = 0.0,
        timestamp_offset_us: int = 0,
    ) -> None:
        if not 60.0 <= rpm <= 1500.0:
            raise ValueError(f"rpm must be within 60..1500, got {rpm}")
        self.flaws = flaws if flaws is not None else LidarFlaws()
        self.caster = (
            world
            if isinstance(world, RayCaster)
            else RayCaster(world, max_range=self.flaws.max_range)
        )
        self.world = self.caster.world
        self.mount = mount if mount is not None else MountPose()
        self.spec = get_model(model)
        self.rpm = float(rpm)
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.t0 = float(t0)
        self.start_azimuth_deg = float(start_azimuth_deg)
        self.timestamp_offset_us = int(timestamp_offset_us)
        self._pose = pose
        self.period = self.spec.packet_duration_s()
        self._deg_per_s = 360.0 * self.rpm / 60.0
        self._slot_t = np.asarray(self.spec.slot_time_s[0], dtype=np.float64)  # (384,)
        self._block_t = self._slot_t[::RECORDS_PER_BLOCK].copy()  # (12,)
        # Firing sequences: each block's records are sequences of n_lasers records, one
        # per laser in laser-id order; a sequence is cast as one fan (module docstring).
        n_lasers = self.spec.n_lasers
        if RECORDS_PER_BLOCK % n_lasers:
            raise ValueError(f"{self.spec.name}: {n_lasers} lasers do not tile a block")
        self._n_seq = BLOCKS_PER_PACKET * RECORDS_PER_BLOCK // n_lasers
        self._seq_t = self._slot_t.reshape(self._n_seq, n_lasers).mean(axis=1)  # (24,)
        self._fan_elev = np.radians(np.asarray(self.spec.elevation_deg, dtype=np.float64))
        self._index = 0
        self._last_send = -math.inf
        self._burst_left = 0
        self._burst_release = 0.0
        self.sent = 0
        self.lost = 0

    # ------------------------------------------------------------------ timing

    @property
    def packets_per_second(self) -> float:
        """Nominal packet rate (753.5/s for the VLP-16 in single-return mode)."""
        return 1.0 / self.period

    @property
    def azimuth_per_packet_deg(self) -> float:
        """How far the rotor turns during one packet (4.78° at 600 RPM)."""
        return self._deg_per_s * self.period

    @property
    def sequence_time_s(self) -> FloatArray:
        """When each firing sequence's fan is cast, after its packet's first firing (s):
        the mean of its lasers' firing times. Shape (sequences per packet,), a copy."""
        out: FloatArray = self._seq_t.copy()
        return out

    @property
    def next_index(self) -> int:
        """The index of the next packet to be produced."""
        return self._index

    def packet_time(self, index: int) -> float:
        """Sim time of packet ``index``'s first firing."""
        return self.t0 + index * self.period

    def nominal_send_time(self, index: int) -> float:
        """When packet ``index`` is complete (its last firing's sequence ends)."""
        return self.packet_time(index) + self.period

    def rotor_azimuth_deg(self, t: FloatArray | float) -> FloatArray:
        """The rotor's azimuth (deg, clockwise, in [0, 360)) at sim time ``t``."""
        return np.mod(
            self.start_azimuth_deg + self._deg_per_s * (np.asarray(t, dtype=np.float64) - self.t0),
            360.0,
        )

    # ------------------------------------------------------------------ packets

    def measure(
        self, index: int, pose: Sequence[float], t_obstacles: float | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """The ideal measurement of packet ``index`` at car ``pose`` (x, y, yaw).

        Returns the block azimuths (12,) (the rotor's at each block's first firing) and
        the exact 3-D ranges (12, 32), ``inf`` where nothing is within range, each
        firing sequence cast at the rotor azimuth of :attr:`sequence_time_s`. The
        obstacles are taken at ``t_obstacles`` (default: the packet's mid time). No
        flaws, no generator draws.
        """
        t_pkt = self.packet_time(index)
        t_obs = t_pkt + 0.5 * self.period if t_obstacles is None else t_obstacles
        ranges = self._cast(np.array([t_pkt]), pose, t_obs)
        block_az = self.rotor_azimuth_deg(t_pkt + self._block_t)
        return block_az, ranges.reshape(BLOCKS_PER_PACKET, RECORDS_PER_BLOCK)

    def _cast(self, t_pkt: FloatArray, pose: Sequence[float], t_obs: float) -> FloatArray:
        """Ranges (n, 384) of the packets first fired at ``t_pkt`` (n,), all at ``pose``."""
        az = self.rotor_azimuth_deg(t_pkt[:, None] + self._seq_t[None, :])  # (n, seq)
        cx, cy, cyaw = (float(v) for v in pose)
        m = self.mount
        c, s = math.cos(cyaw), math.sin(cyaw)
        origin = (cx + c * m.x - s * m.y, cy + s * m.x + c * m.y, m.z)
        yaw = (cyaw + math.radians(m.yaw_deg)) - np.radians(az)
        # (n * seq, lasers): row-major, that is the packets' record order.
        ranges = self.caster.cast_fans(origin, yaw.ravel(), self._fan_elev, t_obs)
        return ranges.reshape(t_pkt.size, BLOCKS_PER_PACKET * RECORDS_PER_BLOCK)

    def _flawed(self, r: FloatArray) -> FloatArray:
        """The dropouts, range noise and range limits applied to exact ranges ``r``.

        Draws are taken only for the records that can return (finite ranges, often
        half of them: the upward rings pass over the walls), dropouts first and noise
        for the survivors: each record's distribution is the same as drawing for all.
        """
        f = self.flaws
        rng = self.rng
        flat = r.reshape(-1)
        idx = np.flatnonzero(np.isfinite(flat))
        # float32 draws: half the generator's cost; the ranges stay float64.
        if f.dropout > 0.0:
            idx = idx[rng.random(idx.size, dtype=np.float32) >= f.dropout]
        v = flat[idx]
        if f.noise_sigma > 0.0:
            v = v + f.noise_sigma * rng.standard_normal(v.size, dtype=np.float32)
        ok = (v >= f.min_range) & (v <= f.max_range)
        out: FloatArray = np.zeros(r.shape)
        out.reshape(-1)[idx[ok]] = v[ok]
        return out

    def next_packet(self, pose: Sequence[float] | None = None) -> SimPacket | None:
        """Produce the next packet, with the flaws; ``None`` when it is lost.

        ``pose`` (x, y, yaw of the robot origin) overrides the ``pose(t)`` callable,
        which is evaluated at the packet's mid time.
        """
        index = self._index
        t_pkt = self.packet_time(index)
        t_mid = t_pkt + 0.5 * self.period
        if pose is None:
            if self._pose is None:
                raise ValueError("no pose: pass one, or give the model a pose(t) callable")
            pose = self._pose(t_mid)
        self._index += 1
        f = self.flaws
        rng = self.rng
        t_send = self._send_time(index)
        if f.loss_probability > 0.0 and rng.random() < f.loss_probability:
            self.lost += 1
            return None
        block_az, ranges = self.measure(index, pose, t_mid)
        dist = self._flawed(ranges.ravel()).reshape(BLOCKS_PER_PACKET, RECORDS_PER_BLOCK)
        stamp = (self.timestamp_offset_us + round((t_pkt - self.t0) * 1e6)) % HOUR_US
        self.sent += 1
        return SimPacket(
            timestamp_us=int(stamp),
            t_send=t_send,
            azimuth_deg=block_az,
            distance_m=dist,
            t=t_pkt,
            index=index,
        )

    def next_packets(
        self,
        count: int,
        pose: Sequence[float] | None = None,
        t_obstacles: float | None = None,
    ) -> PacketBatch:
        """The next ``count`` packets as arrays, lost ones left out, in one ray cast.

        Every packet is cast with the car at one ``pose`` (x, y, yaw; default: the
        ``pose(t)`` callable at the batch's mid time, halfway between the first
        packet's first firing and the last one's completion) and the obstacles at
        ``t_obstacles`` (default: that mid time); each record keeps its own azimuth
        and timestamp. Per packet, in order, the send time (jitter, bursts) and the
        loss draw, as :meth:`next_packet`, but the draws are taken for the whole batch
        at once. Counters (``sent``, ``lost``) as :meth:`next_packet`'s.
        """
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        first = self._index
        t_mid = 0.5 * (self.packet_time(first) + self.nominal_send_time(first + count - 1))
        if pose is None:
            if self._pose is None:
                raise ValueError("no pose: pass one, or give the model a pose(t) callable")
            pose = self._pose(t_mid)
        if count == 0:
            return PacketBatch.empty()
        t_send, lost = self._send_times(first, count)
        self._index = first + count
        keep = ~lost
        self.lost += int(lost.sum())
        t_pkt = self.t0 + np.arange(first, first + count, dtype=np.float64)[keep] * self.period
        n = t_pkt.size
        t_obs = t_mid if t_obstacles is None else t_obstacles
        dist = self._flawed(self._cast(t_pkt, pose, t_obs))
        block_az = self.rotor_azimuth_deg(t_pkt[:, None] + self._block_t[None, :])
        stamps = (
            self.timestamp_offset_us + np.round((t_pkt - self.t0) * 1e6).astype(np.int64)
        ) % HOUR_US
        self.sent += n
        return PacketBatch(
            t_send[keep],
            block_az,
            dist.reshape(n, BLOCKS_PER_PACKET, RECORDS_PER_BLOCK),
            stamps,
        )

    def packets_until(self, t: float, pose: Sequence[float] | None = None) -> list[SimPacket]:
        """Every packet complete by sim time ``t`` (nominal send time <= t) not yet made.

        Lost packets are skipped. A packet's ``t_send`` may be later than ``t`` (jitter,
        bursts): the sender holds it until then.
        """
        out: list[SimPacket] = []
        while self.nominal_send_time(self._index) <= t + 1e-12:
            pkt = self.next_packet(pose)
            if pkt is not None:
                out.append(pkt)
        return out

    def skip_until(self, t: float) -> int:
        """Drop every packet complete by ``t`` without casting it (a stalled simulation
        catching up); they count as lost. Returns how many were dropped."""
        n = 0
        while self.nominal_send_time(self._index) <= t + 1e-12:
            self._index += 1
            n += 1
        self.lost += n
        return n

    def _send_time(self, index: int) -> float:
        """The (monotonic) send time of packet ``index``, with jitter and bursts."""
        f = self.flaws
        rng = self.rng
        nominal = self.nominal_send_time(index)
        starts_burst = (
            self._burst_left == 0
            and f.burst_probability > 0.0
            and rng.random() < f.burst_probability
        )
        if starts_burst:
            lo, hi = f.burst_packets
            n = int(rng.integers(lo, hi + 1))
            self._burst_left = n
            self._burst_release = self.nominal_send_time(index + n - 1)
        delay = abs(float(rng.normal(0.0, f.jitter))) if f.jitter > 0.0 else 0.0
        t_send = nominal + delay
        if self._burst_left > 0:
            self._burst_left -= 1
            t_send = max(t_send, self._burst_release)
        t_send = max(t_send, self._last_send)
        self._last_send = t_send
        return t_send

    def _send_times(self, first: int, count: int) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """:meth:`_send_time` and the loss draw for packets ``first .. first+count-1``,
        with the uniform and normal draws taken for the whole batch at once."""
        f = self.flaws
        rng = self.rng
        u_burst = rng.random(count) if f.burst_probability > 0.0 else np.ones(count)
        delay = np.abs(rng.normal(0.0, f.jitter, count)) if f.jitter > 0.0 else np.zeros(count)
        lost = (
            rng.random(count) < f.loss_probability
            if f.loss_probability > 0.0
            else np.zeros(count, dtype=np.bool_)
        )
        nominal = self.t0 + (np.arange(first, first + count) + 1) * self.period
        if self._burst_left == 0 and not bool(np.any(u_burst < f.burst_probability)):
            # No burst under way or starting (most batches): a running maximum.
            out = np.maximum.accumulate(np.maximum(nominal + delay, self._last_send))
            self._last_send = float(out[-1])
            return out, lost
        out = np.empty(count)
        last = self._last_send
        for k in range(count):
            if self._burst_left == 0 and u_burst[k] < f.burst_probability:
                lo, hi = f.burst_packets
                n = int(rng.integers(lo, hi + 1))
                self._burst_left = n
                self._burst_release = self.nominal_send_time(first + k + n - 1)
            t_send = float(nominal[k] + delay[k])
            if self._burst_left > 0:
                self._burst_left -= 1
                t_send = max(t_send, self._burst_release)
            last = max(t_send, last)
            out[k] = last
        self._last_send = last
        return out, lost
