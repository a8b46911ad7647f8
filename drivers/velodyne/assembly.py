"""Rotation and sector assembly: decoded packets -> 2-D ``LaserScan`` in the robot frame.

The runtime feeds packets as they arrive, with their arrival time on the process
clock, and collects whatever is complete::

    asm = RotationAssembler(LaserScanProjector(mount=MountPose(yaw=math.radians(60))))
    asm.add_sector("front", -math.radians(45), math.radians(45))
    for scan in asm.feed(payloads, now):     # one payload, several, or a PointBatch
        ...                                   # scan.sector is None for full rotations
    for scan in asm.poll(now):                # when no packet came: timeouts only
        ...

Rotations are cut per record (not per packet) where the rotor azimuth crosses
``cut_angle`` (rad, the sensor's clockwise azimuth; 0 = where it wraps), so no scan
holds more than one turn (ROS velodyne issue #128). A rotation whose closing
crossing never comes (lost packets, sensor stopped) is closed ``timeout`` s after its
first record. The first, partial rotation after start-up is not emitted.

A sector is an angular range of the robot frame; its scan is emitted as soon as the
rotor has moved past the sector's far edge, i.e. with the first packet beyond it,
without waiting for the rotation to end. Each sector is tracked as its own window of
rotor azimuth (the sector's edges mapped through the mount yaw, widened by a margin
that covers per-laser azimuth offsets and bin rounding), so a sector that straddles
the rotation cut is still whole. Points are assigned to bins by their robot-frame
angle; a point near the sensor whose robot-frame angle differs from its sensor
azimuth by more than the margin (parallax from the mount offset) can be missed by a
sector, never by the full rotation.

Times: a record's time is estimated as its packet's arrival time minus the firing
time left in the packet after it. ``LaserScan.stamp``/``oldest`` are the newest and
oldest record times in the scan's window (no-returns included, since they also tell
that a bin was empty at that time); ``received`` is the arrival time of the last
packet used.

Packet loss and reordering are counted from the per-packet sensor timestamps: a gap
of k nominal packet periods is k-1 lost packets, a packet older than the newest one
seen is counted as reordered and left out (its sector may already be out).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import structlog

from control.messages import LaserScan
from drivers.velodyne.codec import (
    BytesLike,
    PointBatch,
    VelodyneDecodeError,
    VelodyneDecoder,
    check_packets,
)
from drivers.velodyne.models import (
    BLOCKS_PER_PACKET,
    DATA_PACKET_SIZE,
    POINTS_PER_PACKET,
    RECORDS_PER_BLOCK,
    ModelSpec,
)

__all__ = ["LaserScanProjector", "MountPose", "Rotation", "RotationAssembler", "ScanMode"]

log = structlog.get_logger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
ScanMode = Literal["ring", "band"]

_TWO_PI = 2.0 * math.pi
_HOUR_US = 3_600_000_000
_TIME_JUMP_US = 1_000_000  # a timestamp step beyond 1 s is a resync, not loss


@dataclass(frozen=True)
class MountPose:
    """The sensor's pose in the robot frame: position (m) and yaw, roll, pitch (rad).

    The rotation is the ROS fixed-axis convention: R = Rz(yaw) @ Ry(pitch) @ Rx(roll).
    """

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    yaw: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0

    def rotation(self) -> FloatArray:
        """The 3x3 rotation from the sensor frame to the robot frame."""
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        result: FloatArray = rz @ ry @ rx
        return result


class LaserScanProjector:
    """Turns decoded records into robot-frame 2-D bins.

    ``mode="ring"`` keeps one ring (``ring``, default the one nearest horizontal);
    ``mode="band"`` keeps every ring's points whose robot-frame z lies in
    [``z_min``, ``z_max``]. Each bin holds the minimum robot-frame range
    (hypot(x, y)) of its points; records nearer than ``range_min`` to the sensor or
    outside [``range_min``, ``range_max``] in the robot frame are dropped. The bins
    cover [-pi, pi): bin i is centred at -pi + i * angle_increment, with
    angle_increment = 2 pi / round(2 pi / bin_width).
    """

    def __init__(
        self,
        *,
        mount: MountPose | None = None,
        mode: ScanMode = "band",
        ring: int | None = None,
        z_min: float = -0.05,
        z_max: float = 0.5,
        bin_width: float = math.radians(0.25),
        range_min: float = 0.4,
        range_max: float = 30.0,
    ) -> None:
        if mode not in ("ring", "band"):
            raise ValueError(f"mode must be 'ring' or 'band', got {mode!r}")
        if not 0.0 < bin_width <= math.pi:
            raise ValueError(f"bin_width must be in (0, pi] rad, got {bin_width}")
        if not 0.0 <= range_min < range_max:
            raise ValueError(f"need 0 <= range_min < range_max, got {range_min}, {range_max}")
        if mode == "band" and not z_min < z_max:
            raise ValueError(f"need z_min < z_max, got {z_min}, {z_max}")
        self.mount = mount if mount is not None else MountPose()
        self.mode: ScanMode = mode
        self.ring = ring
        self.z_min = z_min
        self.z_max = z_max
        self.range_min = range_min
        self.range_max = range_max
        self.n_bins = max(1, round(_TWO_PI / bin_width))
        self.angle_increment = _TWO_PI / self.n_bins
        self.angle_min = -math.pi
        self._rot = self.mount.rotation()
        # Robot-frame yaw of the sensor's azimuth: psi = psi0 + sense * az, where
        # sense is -1 for an upright sensor (its azimuth is clockwise).
        r = self._rot
        self.psi0 = math.atan2(r[1, 0], r[0, 0])
        psi90 = math.atan2(-r[1, 1], -r[0, 1])
        delta = (psi90 - self.psi0 + math.pi) % _TWO_PI - math.pi
        self.sense = -1.0 if delta < 0 else 1.0

    def ring_for(self, spec: ModelSpec) -> int:
        """The ring used in ``ring`` mode for a model."""
        return spec.horizontal_ring if self.ring is None else self.ring

    def project(self, batch: PointBatch) -> tuple[IntArray, IntArray, FloatArray]:
        """The kept records: (record index, bin index, robot-frame range), index-sorted."""
        sel = batch.distance >= self.range_min  # False for nan (no return)
        if self.mode == "ring":
            sel &= batch.ring == self.ring_for(batch.spec)
        idx = np.flatnonzero(sel)
        r = self._rot
        m = self.mount
        x = batch.x[idx].astype(np.float64)
        y = batch.y[idx].astype(np.float64)
        z = batch.z[idx].astype(np.float64)
        if self.mode == "band":
            # The band drops most records: test it first, then do the rest on fewer.
            zr = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + m.z
            inband = np.flatnonzero((zr >= self.z_min) & (zr <= self.z_max))
            idx, x, y, z = idx[inband], x[inband], y[inband], z[inband]
        xr = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + m.x
        yr = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + m.y
        rng = np.hypot(xr, yr)
        keep = (rng >= self.range_min) & (rng <= self.range_max)
        if not keep.all():
            idx, xr, yr, rng = idx[keep], xr[keep], yr[keep], rng[keep]
        ang = np.arctan2(yr, xr)
        bins = np.floor((ang - self.angle_min) / self.angle_increment + 0.5).astype(np.intp)
        bins[bins >= self.n_bins] -= self.n_bins
        return idx, bins, rng

    def sector_bins(self, angle_lo: float, angle_hi: float) -> tuple[int, int]:
        """(first bin, bin count) of the bins whose centres lie in [angle_lo, angle_hi]."""
        eps = 1e-9
        lo = math.ceil((angle_lo - self.angle_min) / self.angle_increment - eps)
        hi = math.floor((angle_hi - self.angle_min) / self.angle_increment + eps)
        hi = min(hi, self.n_bins - 1)
        lo = max(lo, 0)
        if hi < lo:
            raise ValueError(
                f"sector [{angle_lo}, {angle_hi}] rad holds no bin centre "
                f"(bin width {self.angle_increment} rad)"
            )
        return lo, hi - lo + 1

    def scan(
        self,
        batch: PointBatch,
        *,
        stamp: float,
        oldest: float,
        received: float,
        seq: int = 0,
    ) -> LaserScan:
        """A full-circle ``LaserScan`` of every record in ``batch`` (e.g. one rotation)."""
        _idx, bins, rng = self.project(batch)
        ranges = np.full(self.n_bins, np.inf)
        np.minimum.at(ranges, bins, rng)
        return LaserScan(
            angle_min=self.angle_min,
            angle_increment=self.angle_increment,
            ranges=ranges,
            stamp=stamp,
            oldest=oldest,
            received=received,
            range_min=self.range_min,
            range_max=self.range_max,
            seq=seq,
        )


@dataclass(frozen=True, eq=False)
class Rotation:
    """One rotation's returns (sensor frame) with its scan, kept with ``keep_points``.

    Arrays hold the records with a return, in time order; ``time`` is the estimated
    record time on the process clock.
    """

    scan: LaserScan
    x: npt.NDArray[np.float32]
    y: npt.NDArray[np.float32]
    z: npt.NDArray[np.float32]
    distance: npt.NDArray[np.float32]
    azimuth: npt.NDArray[np.float32]
    intensity: npt.NDArray[np.uint8]
    ring: npt.NDArray[np.uint8]
    return_kind: npt.NDArray[np.uint8]
    duplicate: npt.NDArray[np.bool_]
    time: FloatArray
    n_packets: int
    timed_out: bool


class _Window:
    """One accumulation window on the rotor azimuth: the rotation, or a sector."""

    def __init__(self, name: str | None, n_bins: int, first_bin: int = 0) -> None:
        self.name = name
        self.n_bins = n_bins
        self.first_bin = first_bin
        self.start = 0.0  # rotor azimuth (rad) where the window opens
        self.end = _TWO_PI  # phase (rad past start) where it closes
        self.angle_lo = 0.0
        self.angle_hi = 0.0
        self.active = False
        self.done = False
        self.last_phase: float | None = None
        self.seq = 0
        self.ranges: FloatArray = np.full(n_bins, np.inf)
        self.t_lo = math.inf
        self.t_hi = -math.inf
        self.received = math.nan
        self.packets = 0
        self.chunks: list[tuple[PointBatch, npt.NDArray[np.intp], FloatArray]] = []

    @property
    def is_rotation(self) -> bool:
        return self.name is None

    def begin(self) -> None:
        self.active = True
        self.done = False
        self.ranges = np.full(self.n_bins, np.inf)
        self.t_lo = math.inf
        self.t_hi = -math.inf
        self.received = math.nan
        self.packets = 0
        self.chunks = []


class RotationAssembler:
    """Cuts the packet stream into rotations and sectors and emits ``LaserScan``s.

    ``projector`` defines the scan (mount pose, mode, bins, range limits);
    ``model`` overrides the packets' product byte (None trusts it); ``cut_angle`` is
    the sensor azimuth (rad, clockwise, in [0, 2 pi)) where rotations are cut;
    ``timeout`` (s) closes a rotation or sector whose end never arrives;
    ``keep_points`` keeps each rotation's returns for ``pop_rotations`` (export).

    Counters (attributes): ``packets``, ``invalid_packets``, ``lost_packets``,
    ``reordered_packets``, ``time_jumps``, ``rotations``, ``rotations_timed_out``,
    ``sector_scans``, ``sectors_timed_out``; ``decoder`` has the decode counters.
    """

    def __init__(
        self,
        projector: LaserScanProjector | None = None,
        *,
        model: str | ModelSpec | None = None,
        cut_angle: float = 0.0,
        timeout: float = 0.3,
        keep_points: bool = False,
        log_interval: float = 1.0,
    ) -> None:
        if not 0.0 <= cut_angle <= _TWO_PI:
            raise ValueError(f"cut_angle must be in [0, 2 pi] rad, got {cut_angle}")
        if timeout <= 0.0:
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        self.projector = projector if projector is not None else LaserScanProjector()
        self.decoder = VelodyneDecoder(model)
        self.cut_angle = cut_angle % _TWO_PI
        self.timeout = timeout
        self.keep_points = keep_points
        self.log_interval = log_interval

        self.packets = 0
        self.invalid_packets = 0
        self.lost_packets = 0
        self.reordered_packets = 0
        self.time_jumps = 0
        self.rotations = 0
        self.rotations_timed_out = 0
        self.sector_scans = 0
        self.sectors_timed_out = 0

        self._rotation = _Window(None, self.projector.n_bins)
        self._rotation.start = self.cut_angle
        self._sectors: dict[str, _Window] = {}
        self._spec: ModelSpec | None = None
        self._last_ts: int | None = None
        self._done_rotations: list[Rotation] = []
        self._invalid_logged = False
        self._next_log: float | None = None
        self._logged_counts: tuple[int, ...] = ()

    # ------------------------------------------------------------------ public API

    def add_sector(self, name: str, angle_lo: float, angle_hi: float) -> None:
        """Register a robot-frame sector [angle_lo, angle_hi] (rad, -pi <= lo < hi <= pi).

        Its scans carry ``sector=name`` and cover the bins whose centres lie in it.
        """
        if name in self._sectors:
            raise ValueError(f"sector {name!r} is already registered")
        if not -math.pi <= angle_lo < angle_hi <= math.pi:
            raise ValueError(
                f"sector {name!r}: need -pi <= angle_lo < angle_hi <= pi, got "
                f"[{angle_lo}, {angle_hi}]"
            )
        first, count = self.projector.sector_bins(angle_lo, angle_hi)
        w = _Window(name, count, first)
        w.angle_lo, w.angle_hi = angle_lo, angle_hi
        self._sectors[name] = w
        if self._spec is not None:
            self._place_sector(w, self._spec)

    def remove_sector(self, name: str) -> None:
        """Stop producing scans for sector ``name``."""
        del self._sectors[name]

    @property
    def sectors(self) -> tuple[str, ...]:
        """Names of the registered sectors."""
        return tuple(self._sectors)

    def feed(
        self,
        data: BytesLike | Sequence[BytesLike] | PointBatch,
        now: float | Sequence[float] | FloatArray,
    ) -> list[LaserScan]:
        """Add packets and return every scan completed by them, in completion order.

        ``data`` is one payload, several concatenated payloads, a sequence of
        payloads or a decoded ``PointBatch``; ``now`` is the arrival time (process
        clock) of the last packet, or one time per packet. Invalid packets are
        dropped and counted (``invalid_packets``); nothing is raised for bad input.
        """
        got = self._normalise(data, now)
        if got is None:
            return self.poll(float(np.max(np.asarray(now, dtype=np.float64))))
        batch, arrival = got
        out: list[tuple[int, int, LaserScan]] = []
        for scan in self._timeouts(float(arrival[0])):
            out.append((-1, len(out), scan))
        self._process(batch, arrival, out)
        out.sort(key=lambda e: (e[0], e[1]))
        self._maybe_log(float(arrival[-1]))
        return [scan for _i, _k, scan in out]

    def poll(self, now: float) -> list[LaserScan]:
        """Close windows that timed out by ``now`` (call it when no packet arrives)."""
        scans = self._timeouts(now)
        self._maybe_log(now)
        return scans

    def pop_rotations(self) -> list[Rotation]:
        """The rotations closed since the last call (only with ``keep_points``)."""
        done, self._done_rotations = self._done_rotations, []
        return done

    # ------------------------------------------------------------------ input

    def _normalise(
        self,
        data: BytesLike | Sequence[BytesLike] | PointBatch,
        now: float | Sequence[float] | FloatArray,
    ) -> tuple[PointBatch, FloatArray] | None:
        times = np.atleast_1d(np.asarray(now, dtype=np.float64))
        if isinstance(data, PointBatch):
            batch = data
        else:
            if isinstance(data, (bytes, bytearray, memoryview)):
                buf: BytesLike = data
                size = len(data)
                if size == 0 or size % DATA_PACKET_SIZE:
                    self._invalid(1, f"payload of {size} bytes is not n x {DATA_PACKET_SIZE}")
                    return None
                n = size // DATA_PACKET_SIZE
            else:
                sizes = [len(p) for p in data]
                good = [s == DATA_PACKET_SIZE for s in sizes]
                if not all(good):
                    self._invalid(good.count(False), f"payload size {sizes[good.index(False)]}")
                    if times.size == len(sizes):
                        times = times[np.array(good)]
                buf = b"".join(p for p, g in zip(data, good, strict=True) if g)
                n = good.count(True)
                if n == 0:
                    return None
            try:
                batch = self.decoder.decode_many(buf, n)
            except VelodyneDecodeError:
                # Rare: find the bad packets and decode the others.
                try:
                    ok = check_packets(buf, n)
                    self._invalid(int(np.count_nonzero(~ok)), "bad block flag or azimuth")
                    if not ok.any():
                        return None
                    arr = np.frombuffer(buf, dtype=np.uint8, count=n * DATA_PACKET_SIZE)
                    buf = arr.reshape(n, DATA_PACKET_SIZE)[ok].tobytes()
                    if times.size == n:
                        times = times[ok]
                    n = int(np.count_nonzero(ok))
                    batch = self.decoder.decode_many(buf, n)
                except VelodyneDecodeError as exc:
                    self._invalid(n, str(exc))
                    return None
        n = batch.n_packets
        spec = batch.spec
        if self._spec is None or self._spec is not spec:
            self._spec = spec
            for w in self._sectors.values():
                self._place_sector(w, spec)
        periods = self._periods(batch, spec)
        if times.size == n:
            arrival = times
        else:
            # One time for the batch: the last packet's; earlier ones a period apart.
            after = np.concatenate([np.cumsum(periods[:0:-1])[::-1], [0.0]])
            arrival = float(times[-1]) - after
        return batch, arrival

    def _periods(self, batch: PointBatch, spec: ModelSpec) -> FloatArray:
        dual = batch.packet_return_mode == 0x39
        return np.where(dual, spec.packet_duration_s(True), spec.packet_duration_s(False))

    def _invalid(self, count: int, why: str) -> None:
        self.invalid_packets += count
        if not self._invalid_logged:
            self._invalid_logged = True
            log.warning("velodyne_invalid_packet", reason=why, note="dropped; logged once")

    # ------------------------------------------------------------------ assembly

    def _order(self, batch: PointBatch) -> npt.NDArray[np.bool_]:
        """Count loss and reordering from the sensor timestamps; mask of packets to use."""
        ts_all = batch.packet_timestamp_us.tolist()
        periods_us = (self._periods(batch, batch.spec) * 1e6).tolist()
        accept = np.ones(len(ts_all), dtype=np.bool_)
        last = self._last_ts
        for i, ts in enumerate(ts_all):
            if last is not None:
                dt = ts - last
                if dt < -_HOUR_US // 2:
                    dt += _HOUR_US
                elif dt > _HOUR_US // 2:
                    dt -= _HOUR_US
                if -_TIME_JUMP_US < dt <= 0:
                    # Late (or repeated): counted, left out. A late packet had been
                    # counted as lost when the gap it leaves was seen; take that back.
                    self.reordered_packets += 1
                    if dt < 0 and self.lost_packets > 0:
                        self.lost_packets -= 1
                    accept[i] = False
                    continue
                if abs(dt) >= _TIME_JUMP_US:
                    self.time_jumps += 1
                else:
                    gap = round(dt / periods_us[i]) - 1
                    if gap > 0:
                        self.lost_packets += gap
            last = ts
        self._last_ts = last
        return accept

    def _process(
        self, batch: PointBatch, arrival: FloatArray, out: list[tuple[int, int, LaserScan]]
    ) -> None:
        accept = self._order(batch)
        if not accept.all():
            if not accept.any():
                return
            batch = _subset(batch, accept)
            arrival = arrival[accept]
        n = batch.n_packets
        self.packets += n
        spec = batch.spec
        dual = batch.packet_return_mode == 0x39
        last_firing = np.where(dual, spec.slot_time_s[1].max(), spec.slot_time_s[0].max())
        times = np.repeat(arrival - last_firing, POINTS_PER_PACKET) + batch.time_offset.astype(
            np.float64
        )
        faz = batch.firing_azimuth.astype(np.float64)
        idx, bins, rng = self.projector.project(batch)
        order: IntArray | None = None
        if dual.any():
            # Dual return: both blocks of a pair hold the same firings, so the packet's
            # record order runs through each firing twice. Walk the records in time
            # order instead (last, strongest, next firing ...): then the rotor azimuth
            # never steps back and a cut cannot split a pair.
            order = _time_order(dual)
            faz = faz[order]
            times = times[order]
            pos = np.empty_like(order)
            pos[order] = np.arange(order.size)
            p = pos[idx]
            srt = np.argsort(p, kind="stable")
            idx, bins, rng = p[srt], bins[srt], rng[srt]
        ctx = _Batch(batch, times, arrival, (idx, bins, rng), order)
        self._run(self._rotation, faz, ctx, out)
        for w in self._sectors.values():
            self._run(w, faz, ctx, out)

    def _run(
        self,
        w: _Window,
        faz: FloatArray,
        ctx: _Batch,
        out: list[tuple[int, int, LaserScan]],
    ) -> None:
        ph = faz - w.start
        ph += _TWO_PI * (ph < 0.0)
        # A drop of more than half a turn is the rotor crossing the window's start.
        wraps = (np.flatnonzero(ph[1:] < ph[:-1] - math.pi) + 1).tolist()
        if w.last_phase is not None and ph[0] < w.last_phase - math.pi:
            wraps.insert(0, 0)
        starts = [0, *wraps]
        ends = [*wraps, ph.size]
        for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
            if k > 0:
                if w.active and not w.done:
                    out.append((a - 1, len(out), self._emit(w, timed_out=False)))
                w.begin()
            if not w.active or w.done or b <= a:
                continue
            e = b
            if not w.is_rotation:
                over = np.flatnonzero(ph[a:b] > w.end)
                if over.size:
                    e = a + int(over[0])
            if e > a:
                self._accumulate(w, a, e, ctx)
            if e < b:
                out.append((e, len(out), self._emit(w, timed_out=False)))
        w.last_phase = float(ph[-1])

    def _accumulate(self, w: _Window, a: int, e: int, ctx: _Batch) -> None:
        t = ctx.times
        w.t_lo = min(w.t_lo, float(t[a]))
        w.t_hi = max(w.t_hi, float(t[e - 1]))
        first_pkt, last_pkt = a // POINTS_PER_PACKET, (e - 1) // POINTS_PER_PACKET
        w.received = float(ctx.arrival[last_pkt])
        # A window instance takes at most one run of records from each batch, and a
        # packet lies wholly in one batch, so no packet is counted twice.
        w.packets += last_pkt - first_pkt + 1
        idx, bins, rng = ctx.proj
        k0, k1 = np.searchsorted(idx, (a, e))
        if k1 > k0:
            seg_bins = bins[k0:k1]
            seg_rng = rng[k0:k1]
            if w.is_rotation:
                np.minimum.at(w.ranges, seg_bins, seg_rng)
            else:
                local = seg_bins - w.first_bin
                m = (local >= 0) & (local < w.n_bins)
                np.minimum.at(w.ranges, local[m], seg_rng[m])
        if w.is_rotation and self.keep_points:
            rec = np.arange(a, e) if ctx.order is None else ctx.order[a:e]
            keep = ctx.batch.valid[rec]
            w.chunks.append((ctx.batch, rec[keep], t[a:e][keep]))

    def _emit(self, w: _Window, *, timed_out: bool) -> LaserScan:
        w.active = True
        w.done = True
        first = self.projector.angle_min + w.first_bin * self.projector.angle_increment
        scan = LaserScan(
            angle_min=first,
            angle_increment=self.projector.angle_increment,
            ranges=w.ranges,
            stamp=w.t_hi,
            oldest=w.t_lo,
            received=w.received,
            range_min=self.projector.range_min,
            range_max=self.projector.range_max,
            seq=w.seq,
            sector=w.name,
            complete=not timed_out,
        )
        w.seq += 1
        if w.is_rotation:
            self.rotations += 1
            self.rotations_timed_out += timed_out
            if self.keep_points:
                self._done_rotations.append(_rotation_of(scan, w, timed_out))
        else:
            self.sector_scans += 1
            self.sectors_timed_out += timed_out
        return scan

    def _timeouts(self, now: float) -> list[LaserScan]:
        scans: list[LaserScan] = []
        for w in (self._rotation, *self._sectors.values()):
            if w.active and not w.done and w.t_lo < math.inf and now - w.t_lo > self.timeout:
                scans.append(self._emit(w, timed_out=True))
                # Wait for the next crossing of the window's start before collecting.
                w.active = False
        return scans

    def _place_sector(self, w: _Window, spec: ModelSpec) -> None:
        p = self.projector
        # The rotor sweeps robot-frame angles downwards for an upright sensor, so the
        # window opens at the sector's upper edge.
        psi_start = w.angle_hi if p.sense < 0 else w.angle_lo
        az_start = p.sense * (psi_start - p.psi0)
        margin = spec.max_azimuth_offset + math.radians(1.0) + p.angle_increment / 2.0
        w.start = (az_start - margin) % _TWO_PI
        w.end = min(w.angle_hi - w.angle_lo + 2.0 * margin, _TWO_PI - 1e-6)

    def _maybe_log(self, now: float) -> None:
        if self._next_log is None:
            self._next_log = now + self.log_interval
            return
        if now < self._next_log:
            return
        self._next_log = now + self.log_interval
        counts = (
            self.invalid_packets,
            self.lost_packets,
            self.reordered_packets,
            self.time_jumps,
            self.rotations_timed_out,
            self.sectors_timed_out,
        )
        # A model mismatch is logged once by the decoder; it is not news every second.
        trouble = counts != self._logged_counts and any(counts)
        self._logged_counts = counts
        (log.warning if trouble else log.debug)(
            "velodyne_assembly",
            packets=self.packets,
            rotations=self.rotations,
            sector_scans=self.sector_scans,
            invalid_packets=self.invalid_packets,
            lost_packets=self.lost_packets,
            reordered_packets=self.reordered_packets,
            time_jumps=self.time_jumps,
            rotations_timed_out=self.rotations_timed_out,
            sectors_timed_out=self.sectors_timed_out,
            model_mismatches=self.decoder.model_mismatches,
        )


@dataclass(frozen=True, eq=False)
class _Batch:
    batch: PointBatch
    times: FloatArray
    arrival: FloatArray
    proj: tuple[IntArray, IntArray, FloatArray]
    order: IntArray | None  # processing position -> record index (dual return), or None


_DUAL_ORDER = (
    (np.arange(BLOCKS_PER_PACKET // 2)[:, None, None] * 2 + np.arange(2)[None, None, :])
    * RECORDS_PER_BLOCK
    + np.arange(RECORDS_PER_BLOCK)[None, :, None]
).reshape(-1)


def _time_order(dual: npt.NDArray[np.bool_]) -> IntArray:
    """Record indices in firing-time order: dual packets interleave their block pairs."""
    n = dual.size
    per = np.where(dual[:, None], _DUAL_ORDER[None, :], np.arange(POINTS_PER_PACKET)[None, :])
    order: IntArray = (per + (np.arange(n) * POINTS_PER_PACKET)[:, None]).reshape(-1)
    return order


def _subset(batch: PointBatch, keep: npt.NDArray[np.bool_]) -> PointBatch:
    """The packets of ``batch`` where ``keep`` is True."""
    rec = np.repeat(keep, POINTS_PER_PACKET)
    return PointBatch(
        distance=batch.distance[rec],
        valid=batch.valid[rec],
        azimuth=batch.azimuth[rec],
        firing_azimuth=batch.firing_azimuth[rec],
        elevation=batch.elevation[rec],
        ring=batch.ring[rec],
        laser_id=batch.laser_id[rec],
        intensity=batch.intensity[rec],
        time_offset=batch.time_offset[rec],
        x=batch.x[rec],
        y=batch.y[rec],
        z=batch.z[rec],
        return_kind=batch.return_kind[rec],
        duplicate=batch.duplicate[rec],
        packet_timestamp_us=batch.packet_timestamp_us[keep],
        packet_return_mode=batch.packet_return_mode[keep],
        packet_product_id=batch.packet_product_id[keep],
        model=batch.model,
    )


def _rotation_of(scan: LaserScan, w: _Window, timed_out: bool) -> Rotation:
    def cat(name: str) -> npt.NDArray[np.generic]:
        parts = [getattr(b, name)[sel] for b, sel, _t in w.chunks]
        return np.concatenate(parts) if parts else np.empty(0, dtype=np.float32)

    times = [t for _b, _s, t in w.chunks]
    return Rotation(
        scan=scan,
        x=cat("x").astype(np.float32),
        y=cat("y").astype(np.float32),
        z=cat("z").astype(np.float32),
        distance=cat("distance").astype(np.float32),
        azimuth=cat("azimuth").astype(np.float32),
        intensity=cat("intensity").astype(np.uint8),
        ring=cat("ring").astype(np.uint8),
        return_kind=cat("return_kind").astype(np.uint8),
        duplicate=cat("duplicate").astype(np.bool_),
        time=np.concatenate(times) if times else np.empty(0),
        n_packets=w.packets,
        timed_out=timed_out,
    )
