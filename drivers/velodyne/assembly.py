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

A sector is an angular range of the robot frame; its scan is emitted by the ``feed``
call that receives the packet completing it, the packet whose records cross the
sector's far edge, without waiting for the rotation to end. Each sector is tracked
as its own window of rotor azimuth: its outer bin edges mapped through the mount yaw,
widened only by what a point's own azimuth can differ from its firing's rotor
azimuth (the per-laser azimuth offsets of the lasers the scan can keep, e.g. up to
4.2 deg on a VLP-32C, none on a VLP-16; for a tilted mount, the tilt's largest
effect on a point's robot-frame angle) plus float rounding. So a sector that
straddles the rotation cut is still whole. Points are assigned to bins by their
robot-frame angle; a point near the sensor whose robot-frame angle differs from its
sensor azimuth (parallax from the mount's x/y offset, about asin(offset / range))
can be missed by a sector when it lies that close to the sector's edges, never by
the full rotation.

Times: a record's time is estimated as its packet's arrival time minus the firing
time left in the packet after it. ``LaserScan.stamp``/``oldest`` are the newest and
oldest record times in the scan's window (no-returns included, since they also tell
that a bin was empty at that time); ``received`` is the arrival time of the packet
that completed the scan (the first record past its end lies in it), or for a
timed-out scan of the last packet used.

Packet loss and reordering are counted from the per-packet sensor timestamps: a gap
of k nominal packet periods is k-1 lost packets, a packet older than the newest one
seen is counted as reordered and left out (its sector may already be out).

Speed: with an untilted mount (roll = pitch = 0) and without ``keep_points``, packets
given as bytes skip the full decode: the records a 2-D scan keeps are picked from the
raw distances by per-laser count limits (the range and z-band tests, precomputed
exactly for every raw value), and only those are projected, once per batch for every
window. A window checks a batch by its azimuth extremes and only looks at single
records where it starts or ends inside it. Other inputs take the general path, with
the same window logic.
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
    RawPackets,
    VelodyneDecodeError,
    VelodyneDecoder,
    check_packets,
    distance_table,
    offset_azimuth,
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
F32Array = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.intp]
RangeArray = npt.NDArray[np.floating]
ScanMode = Literal["ring", "band"]

_TWO_PI = 2.0 * math.pi
_HOUR_US = 3_600_000_000
_TIME_JUMP_US = 1_000_000  # a timestamp step beyond 1 s is a resync, not loss
_P = POINTS_PER_PACKET
_DUAL = 0x39
# rad: a point's bin angle vs its rotor azimuth, float32 rounding (a few 1e-7) with room
_ANGLE_EPS = 1e-5
_F_CDEG_TO_RAD = np.float32(math.pi / 18000.0)  # the codec's factor, the same float32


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

    With roll = pitch = 0 (``yaw_only``) the projection is float32 and needs only a
    record's distance, azimuth and laser: the ring and z-band tests are exact limits
    on the raw distance per laser (``tables``). A tilted mount takes the float64
    3-D rotation of every record's x, y, z.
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
        self.yaw_only = self.mount.roll == 0.0 and self.mount.pitch == 0.0
        self._yaw32 = np.float32(self.mount.yaw)
        self._mx32 = np.float32(self.mount.x)
        self._my32 = np.float32(self.mount.y)
        self._rmin32 = np.float32(range_min)
        self._rmax32 = np.float32(range_max)
        self._inv_inc32 = np.float32(1.0 / self.angle_increment)
        self._bin0_32 = np.float32(0.5 - self.angle_min / self.angle_increment)
        self._tables: dict[str, _ScanTables] = {}

    def ring_for(self, spec: ModelSpec) -> int:
        """The ring used in ``ring`` mode for a model."""
        return spec.horizontal_ring if self.ring is None else self.ring

    def tables(self, spec: ModelSpec) -> _ScanTables:
        """The per-laser selection and geometry tables of this projector for ``spec``."""
        tab = self._tables.get(spec.name)
        if tab is None or tab.spec is not spec:
            tab = self._tables[spec.name] = _ScanTables(self, spec)
        return tab

    def project(self, batch: PointBatch) -> tuple[IntArray, IntArray, FloatArray]:
        """The kept records: (record index, bin index, robot-frame range), index-sorted."""
        idx, bins, rng = self._project(batch)
        if self.yaw_only:
            keep = np.isfinite(rng)  # out of range is marked inf by _project
            return idx[keep], bins[keep], rng[keep].astype(np.float64)
        return idx, bins, rng.astype(np.float64)

    def _project(self, batch: PointBatch) -> tuple[IntArray, IntArray, RangeArray]:
        """(record index, bin, range) of the selected records; with ``yaw_only`` the
        records outside the robot-frame range limits are kept with range inf."""
        if self.yaw_only:
            tab = self.tables(batch.spec)
            n = batch.n_packets
            d = batch.distance
            idx = np.flatnonzero((d >= tab.tile("lo", n)) & (d <= tab.tile("hi", n)))
            bins, rng = self.project_yaw(d[idx], batch.azimuth[idx], tab.tile("cos_el", n)[idx])
            return idx, bins, rng
        return self._project_tilted(batch)

    def project_yaw(
        self, distance: F32Array, azimuth: F32Array, cos_el: F32Array
    ) -> tuple[IntArray, F32Array]:
        """Bins and robot-frame ranges of records (yaw-only mounts), float32.

        ``distance`` (m), ``azimuth`` (rad, the record's own) and ``cos_el`` (its
        laser's) per record; a range outside [range_min, range_max] comes back inf.
        Elementwise, so a record gets the same bin and range in any batch.
        """
        # Robot frame: x = mx + xy cos(yaw - az), y = my + xy sin(yaw - az)
        # (the sensor's azimuth is clockwise, its y = -xy sin(az)).
        xy = distance * cos_el
        th = self._yaw32 - azimuth
        xr = xy * np.cos(th)
        yr = xy * np.sin(th)
        if self._mx32:
            xr += self._mx32
        if self._my32:
            yr += self._my32
        rng: F32Array = np.hypot(xr, yr)
        ang = np.arctan2(yr, xr)
        ang *= self._inv_inc32
        ang += self._bin0_32  # >= 0.5 - rounding: truncation is floor
        bins: IntArray = ang.astype(np.intp)
        np.subtract(bins, self.n_bins, out=bins, where=bins >= self.n_bins)
        np.copyto(rng, np.float32(np.inf), where=(rng < self._rmin32) | (rng > self._rmax32))
        return bins, rng

    def _project_tilted(self, batch: PointBatch) -> tuple[IntArray, IntArray, FloatArray]:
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

    def window_margins(self, spec: ModelSpec) -> tuple[float, float]:
        """(lead, lag) rad: how far before its sensor-azimuth interval a sector's window
        must open on the rotor azimuth, and how far past it close, so that it holds
        every record whose own azimuth maps into the sector (parallax aside).

        A record's own azimuth is its firing's rotor azimuth plus its laser's offset,
        so only the offsets of lasers this scan can keep count; a tilted mount adds
        its largest deviation of a point's robot-frame angle from psi0 + sense * az.
        """
        if self.yaw_only:
            lasers = self.tables(spec).kept_lasers
            dev = 0.0
        else:
            lasers = list(range(spec.n_lasers))
            if self.mode == "ring":
                ring = self.ring_for(spec)
                lasers = [int(spec.laser_of_ring[ring])] if 0 <= ring < spec.n_lasers else []
            dev = self._tilt_deviation(spec, lasers)
        offsets = [math.radians(spec.azimuth_offset_deg[k]) for k in lasers] or [0.0]
        return max(offsets) + dev + _ANGLE_EPS, -min(offsets) + dev + _ANGLE_EPS

    def _tilt_deviation(self, spec: ModelSpec, lasers: list[int]) -> float:
        if not lasers:
            return 0.0
        # Sampled every 0.05 deg of azimuth; the deviation is smooth, 1e-3 rad covers
        # what lies between samples for any tilt a car would have.
        az = np.linspace(0.0, _TWO_PI, 7200, endpoint=False)
        el = np.radians(np.asarray([spec.elevation_deg[k] for k in lasers]))[:, None]
        u = np.stack(
            [np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), np.sin(el) + 0.0 * az], axis=-1
        )
        v = u @ self._rot.T
        psi = np.arctan2(v[..., 1], v[..., 0])
        diff = (psi - (self.psi0 + self.sense * az) + math.pi) % _TWO_PI - math.pi
        return float(np.abs(diff).max()) + 1e-3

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
        _idx, bins, rng = self._project(batch)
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


class _ScanTables:
    """One projector's tables for one model (yaw-only mounts).

    Which records a 2-D scan keeps depends, per laser, only on the raw distance: the
    sensor-range test, the ring, and (roll = pitch = 0) the z band, since z = d sin(el)
    + mount z. Each test is monotonic in the distance, so the kept raw counts of a
    laser form one interval, found here by evaluating the general path's own float
    expressions on all 65,536 raw values: the fast path's integer test keeps exactly
    the records the float tests would.
    """

    def __init__(self, proj: LaserScanProjector, spec: ModelSpec) -> None:
        self.spec = spec
        lut = distance_table(spec)
        self.lut = lut
        base = lut >= proj.range_min  # the same comparison as the general path's
        sin_el = spec.slot_sin_el.astype(np.float32)
        n_lasers = spec.n_lasers
        lo = np.zeros(n_lasers, dtype=np.int64)
        size = np.zeros(n_lasers, dtype=np.int64)
        ring = proj.ring_for(spec)
        for laser in range(n_lasers):  # slot k holds laser k for k < n_lasers
            if proj.mode == "ring":
                ok = base if int(spec.ring_of_laser[laser]) == ring else np.zeros_like(base)
            else:
                zr = (lut * sin_el[laser]).astype(np.float64) + proj.mount.z
                ok = base & (zr >= proj.z_min) & (zr <= proj.z_max)
            hits = np.flatnonzero(ok)
            if hits.size:
                first, last = int(hits[0]), int(hits[-1])
                if last - first + 1 != hits.size:  # cannot happen: the tests are monotonic
                    raise RuntimeError(f"{spec.name} laser {laser}: kept distances not contiguous")
                lo[laser], size[laser] = first, last - first + 1
        self.kept_lasers = [k for k in range(n_lasers) if size[k]]
        slot_laser = spec.slot_laser
        shape = (BLOCKS_PER_PACKET, RECORDS_PER_BLOCK)
        # (raw - lo) mod 2^16 < size  <=>  lo <= raw < lo + size; size 0 keeps nothing.
        self.lo16 = lo[slot_laser].astype(np.uint16).reshape(shape)
        self.size16 = size[slot_laser].astype(np.uint16).reshape(shape)
        lo_m = np.where(size > 0, lut[np.minimum(lo, 65535)], np.inf).astype(np.float32)
        hi_m = np.where(size > 0, lut[np.minimum(lo + size - 1, 65535)], -np.inf)
        self.has_offsets = spec.max_azimuth_offset > 0.0
        self._base: dict[str, npt.NDArray[np.float32]] = {
            "lo": lo_m[slot_laser],
            "hi": hi_m.astype(np.float32)[slot_laser],
            "cos_el": spec.slot_cos_el.astype(np.float32),
            "az_offset": spec.slot_az_offset_cdeg.astype(np.float32),
        }
        self._tiled: dict[str, npt.NDArray[np.float32]] = {}
        self._capacity = 0

    def tile(self, name: str, n: int) -> npt.NDArray[np.float32]:
        """The per-slot table ``name`` repeated for ``n`` packets (read-only)."""
        if n > self._capacity:
            cap = max(n, 2 * self._capacity, 8)
            self._tiled = {}
            for key, base in self._base.items():
                arr = np.tile(base, cap)
                arr.setflags(write=False)
                self._tiled[key] = arr
            self._capacity = cap
        return self._tiled[name][: n * _P]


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

    def __init__(
        self,
        name: str | None,
        n_bins: int,
        first_bin: int = 0,
        dtype: type[np.floating] = np.float64,
    ) -> None:
        self.name = name
        # The projection's dtype: np.minimum.at with a cast is ~30x slower.
        self.dtype = dtype
        self.n_bins = n_bins
        self.first_bin = first_bin
        self.is_rotation = name is None
        self.start = 0.0  # rotor azimuth (rad) where the window opens
        self.end = _TWO_PI  # phase (rad past start) where it closes
        self.angle_lo = 0.0
        self.angle_hi = 0.0
        self.active = False
        self.done = False
        self.last_phase: float | None = None
        self.seq = 0
        self.ranges: RangeArray = np.full(n_bins, np.inf, dtype=dtype)
        self.t_lo = math.inf
        self.t_hi = -math.inf
        self.received = math.nan
        self.packets = 0
        self.chunks: list[tuple[PointBatch, npt.NDArray[np.intp], FloatArray]] = []

    def begin(self) -> None:
        self.active = True
        self.done = False
        self.ranges = np.full(self.n_bins, np.inf, dtype=self.dtype)
        self.t_lo = math.inf
        self.t_hi = -math.inf
        self.received = math.nan
        self.packets = 0
        self.chunks = []


class _Timing:
    """Per model: the firing-time tables as Python floats (the float32 values the
    decoder gives, widened), indexed by a record's time-order position in its packet."""

    def __init__(self, spec: ModelSpec) -> None:
        self.spec = spec
        single = spec.slot_time_s[0].astype(np.float32).astype(np.float64)
        dual = spec.slot_time_s[1].astype(np.float32).astype(np.float64)
        self.single: list[float] = single.tolist()
        self.dual_by_pos: list[float] = dual[_DUAL_ORDER].tolist()
        self.last_single = float(spec.slot_time_s[0].max())
        self.last_dual = float(spec.slot_time_s[1].max())
        self.period_single = spec.packet_duration_s(False)
        self.period_dual = spec.packet_duration_s(True)


_TIMING: dict[str, _Timing] = {}


def _timing(spec: ModelSpec) -> _Timing:
    t = _TIMING.get(spec.name)
    if t is None or t.spec is not spec:
        t = _TIMING[spec.name] = _Timing(spec)
    return t


class _Ctx:
    """One batch as every window sees it: computed once, shared by all windows.

    Positions are record indices in firing-time order (packet-major; dual-return
    packets interleave their block pairs). ``idx``/``bins``/``rng`` are the selected
    records (record order; a range outside the limits may be inf).
    """

    __slots__ = (
        "_ends",
        "_extremes",
        "_faz_time",
        "_kept",
        "_order",
        "_scratch",
        "any_dual",
        "arrival",
        "base",
        "batch",
        "bins",
        "dual",
        "fmax",
        "fmin",
        "frad",
        "idx",
        "rng",
        "size",
        "timing",
    )

    def __init__(
        self,
        timing: _Timing,
        frad: F32Array,
        dual: list[bool],
        arrival: list[float],
        idx: IntArray,
        bins: IntArray,
        rng: RangeArray,
        batch: PointBatch | None,
    ) -> None:
        self.timing = timing
        self.frad = frad
        self.dual = dual
        self.any_dual = any(dual)
        self.arrival = arrival
        ls, ld = timing.last_single, timing.last_dual
        self.base = [a - (ld if d else ls) for a, d in zip(arrival, dual, strict=True)]
        self.idx = idx
        self.bins = bins
        self.rng = rng
        self.batch = batch
        self.size = len(arrival) * _P
        self.fmin = float(frad.min())
        self.fmax = float(frad.max())
        self._faz_time: FloatArray | None = None
        self._order: IntArray | None = None
        self._kept: tuple[IntArray, IntArray, RangeArray] | None = None
        self._scratch: RangeArray | None = None
        self._extremes: tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]] | None = None
        self._ends: tuple[FloatArray, FloatArray] | None = None

    def extremes(self) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        """Per packet: azimuth min, max, and whether it may drop by half a turn inside."""
        if self._extremes is None:
            per = self.frad.reshape(-1, _P)
            lo = per.min(axis=1).astype(np.float64)
            hi = per.max(axis=1).astype(np.float64)
            self._extremes = (lo, hi, hi - lo > math.pi - 1e-6)
        return self._extremes

    def ends(self) -> tuple[FloatArray, FloatArray]:
        """Per packet: the azimuth at its first and last position (records 0 and 383)."""
        if self._ends is None:
            f = self.frad
            self._ends = (f[0::_P].astype(np.float64), f[_P - 1 :: _P].astype(np.float64))
        return self._ends

    def packet_phases(self, p: int, start: float) -> FloatArray:
        """Rotor phase past ``start`` of packet ``p``'s positions (as ``phases``)."""
        ph = self.faz_time()[p * _P : (p + 1) * _P] - start
        ph += _TWO_PI * (ph < 0.0)
        return ph

    def time_at(self, pos: int) -> float:
        """The estimated time of the record at ``pos`` (as the general formula gives)."""
        p, q = divmod(pos, _P)
        if self.dual[p]:
            return self.base[p] + self.timing.dual_by_pos[q]
        return self.base[p] + self.timing.single[q]

    def order(self) -> IntArray | None:
        """Position -> record index, or None when they are the same (no dual packet)."""
        if self._order is None and self.any_dual:
            self._order = _time_order(np.array(self.dual))
        return self._order

    def faz_time(self) -> FloatArray:
        """The firing azimuth (rad, float64) by position."""
        if self._faz_time is None:
            f = self.frad.astype(np.float64)
            order = self.order()
            self._faz_time = f if order is None else f[order]
        return self._faz_time

    def phases(self, start: float) -> FloatArray:
        """Rotor phase past ``start`` (rad, [0, 2 pi)) by position."""
        ph = self.faz_time() - start
        ph += _TWO_PI * (ph < 0.0)
        return ph

    def may_wrap_inside(self) -> bool:
        """Whether some position's azimuth drops by more than half a turn (a window's
        start can only be crossed inside the batch where the azimuth range allows)."""
        if self.fmax - self.fmin <= math.pi - 1e-6:
            return False
        f = self.faz_time()
        return bool((f[1:] < f[:-1] - (math.pi - 1e-6)).any())

    def kept(self) -> tuple[IntArray, IntArray, RangeArray]:
        """(position, bin, range) of the selected records, sorted by position."""
        if self._kept is None:
            order = self.order()
            if order is None:
                self._kept = (self.idx, self.bins, self.rng)
            else:
                pos = np.empty_like(order)
                pos[order] = np.arange(order.size)
                p = pos[self.idx]
                srt = np.argsort(p, kind="stable")
                self._kept = (p[srt], self.bins[srt], self.rng[srt])
        return self._kept

    def times(self) -> FloatArray:
        """Every record's estimated time by position (for ``keep_points``)."""
        assert self.batch is not None
        t = np.repeat(np.asarray(self.base), _P) + self.batch.time_offset.astype(np.float64)
        order = self.order()
        return t if order is None else t[order]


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

        # Ranges accumulate in the projection's dtype (float32 for untilted mounts).
        self._dtype: type[np.floating] = np.float32 if self.projector.yaw_only else np.float64
        self._rotation = _Window(None, self.projector.n_bins, dtype=self._dtype)
        self._rotation.start = self.cut_angle
        self._sectors: dict[str, _Window] = {}
        self._spec: ModelSpec | None = None
        self._last_ts: int | None = None
        self._done_rotations: list[Rotation] = []
        self._invalid_logged = False
        self._next_log: float | None = None
        self._logged_counts: tuple[int, ...] = ()
        # Packets as bytes skip the full decode unless the points must be kept or
        # the mount is tilted (see the module docstring).
        self._raw_path = not keep_points and self.projector.yaw_only
        # One bin-minimum scratch per range dtype, all inf between batches.
        self._scratch: dict[np.dtype[np.floating], RangeArray] = {}
        # Tests: always use the per-record window logic (the reference).
        self._per_record_windows = False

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
        w = _Window(name, count, first, self._dtype)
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

    def sector_window(self, name: str) -> tuple[float, float]:
        """Sector ``name``'s window on the rotor azimuth: (start, width) in rad, the
        sensor azimuth where it opens and how far the rotor turns until it closes
        (known once the first packet told the model)."""
        w = self._sectors[name]
        return w.start, w.end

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
        decoded, arrival = got
        out: list[tuple[int, int, LaserScan]] = []
        for scan in self._timeouts(arrival[0]):
            out.append((-1, len(out), scan))
        self._process(decoded, arrival, out)
        if len(out) > 1:
            out.sort(key=lambda e: (e[0], e[1]))
        self._maybe_log(arrival[-1])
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
    ) -> tuple[RawPackets | PointBatch, list[float]] | None:
        if isinstance(now, (float, int)):
            times = [float(now)]
        elif isinstance(now, (list, tuple)):
            times = [float(t) for t in now]
        else:
            times = np.atleast_1d(np.asarray(now, dtype=np.float64)).tolist()
        decoded: RawPackets | PointBatch | None
        if isinstance(data, PointBatch):
            decoded = data
            spec = data.spec
            n = data.n_packets
            dual = (data.packet_return_mode == _DUAL).tolist()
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
                parts: Sequence[BytesLike] = data
                if not all(good):
                    self._invalid(good.count(False), f"payload size {sizes[good.index(False)]}")
                    if len(times) == len(sizes):
                        times = [t for t, g in zip(times, good, strict=True) if g]
                    parts = [p for p, g in zip(data, good, strict=True) if g]
                n = len(parts)
                if n == 0:
                    return None
                buf = parts[0] if n == 1 else b"".join(parts)
            got = self._decode(buf, n, times)
            if got is None:
                return None
            decoded, times = got
            if isinstance(decoded, RawPackets):
                spec, n, dual = decoded.spec, decoded.n, decoded.dual
            else:
                spec, n = decoded.spec, decoded.n_packets
                dual = (decoded.packet_return_mode == _DUAL).tolist()
        if self._spec is None or self._spec is not spec:
            self._spec = spec
            for w in self._sectors.values():
                self._place_sector(w, spec)
        if len(times) == n:
            return decoded, times
        # One time for the batch: the last packet's; earlier ones a period apart.
        tm = _timing(spec)
        last = times[-1]
        arrival = [last] * n
        acc = 0.0
        for i in range(n - 2, -1, -1):
            acc += tm.period_dual if dual[i + 1] else tm.period_single
            arrival[i] = last - acc
        return decoded, arrival

    def _decode(
        self, buf: BytesLike, n: int, times: list[float]
    ) -> tuple[RawPackets | PointBatch, list[float]] | None:
        decode = self.decoder.decode_raw if self._raw_path else self.decoder.decode_many
        try:
            return decode(buf, n), times
        except VelodyneDecodeError:
            # Rare: find the bad packets and decode the others.
            try:
                ok = check_packets(buf, n)
                self._invalid(int(np.count_nonzero(~ok)), "bad block flag or azimuth")
                if not ok.any():
                    return None
                arr = np.frombuffer(buf, dtype=np.uint8, count=n * DATA_PACKET_SIZE)
                buf = arr.reshape(n, DATA_PACKET_SIZE)[ok].tobytes()
                if len(times) == n:
                    times = [t for t, k in zip(times, ok.tolist(), strict=True) if k]
                n = int(np.count_nonzero(ok))
                return decode(buf, n), times
            except VelodyneDecodeError as exc:
                self._invalid(n, str(exc))
                return None

    def _invalid(self, count: int, why: str) -> None:
        self.invalid_packets += count
        if not self._invalid_logged:
            self._invalid_logged = True
            log.warning("velodyne_invalid_packet", reason=why, note="dropped; logged once")

    # ------------------------------------------------------------------ assembly

    def _order(self, ts_all: list[int], dual: list[bool], tm: _Timing) -> list[bool]:
        """Count loss and reordering from the sensor timestamps; which packets to use."""
        accept = [True] * len(ts_all)
        last = self._last_ts
        us_single, us_dual = tm.period_single * 1e6, tm.period_dual * 1e6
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
                    gap = round(dt / (us_dual if dual[i] else us_single)) - 1
                    if gap > 0:
                        self.lost_packets += gap
            last = ts
        self._last_ts = last
        return accept

    def _process(
        self,
        decoded: RawPackets | PointBatch,
        arrival: list[float],
        out: list[tuple[int, int, LaserScan]],
    ) -> None:
        raw = decoded if isinstance(decoded, RawPackets) else None
        batch = decoded if isinstance(decoded, PointBatch) else None
        if raw is not None:
            spec, ts, dual = raw.spec, raw.timestamp_us, raw.dual
        else:
            assert batch is not None
            spec = batch.spec
            ts = batch.packet_timestamp_us.tolist()
            dual = (batch.packet_return_mode == _DUAL).tolist()
        tm = _timing(spec)
        accept = self._order(ts, dual, tm)
        if not all(accept):
            if not any(accept):
                return
            if raw is not None:
                raw = raw.subset(accept)
            else:
                assert batch is not None
                batch = _subset(batch, np.array(accept))
            arrival = [a for a, k in zip(arrival, accept, strict=True) if k]
            dual = [d for d, k in zip(dual, accept, strict=True) if k]
        self.packets += len(arrival)
        proj = self.projector
        if raw is not None:
            tab = proj.tables(spec)
            n = raw.n
            dist = raw.distance_raw()
            sel = (dist - tab.lo16) < tab.size16
            idx: IntArray = np.flatnonzero(sel)
            d = tab.lut[dist[sel]]
            if tab.has_offsets:
                faz = raw.firing_azimuth_cdeg()
                frad: F32Array = faz * _F_CDEG_TO_RAD
                az = offset_azimuth(faz[idx], tab.tile("az_offset", n)[idx])
            else:
                frad = raw.firing_azimuth()
                az = frad[idx]
            bins, rng = proj.project_yaw(d, az, tab.tile("cos_el", n)[idx])
            ctx = _Ctx(tm, frad, dual, arrival, idx, bins, rng, None)
        else:
            assert batch is not None
            idx, bins, rng_any = proj._project(batch)
            ctx = _Ctx(tm, batch.firing_azimuth, dual, arrival, idx, bins, rng_any, batch)
        self._run(self._rotation, ctx, out)
        for w in self._sectors.values():
            self._run(w, ctx, out)
        if ctx._scratch is not None:
            ctx._scratch[ctx.bins] = np.inf  # back to all inf for the next batch

    def _run(self, w: _Window, ctx: _Ctx, out: list[tuple[int, int, LaserScan]]) -> None:
        if self._per_record_windows:
            self._run_records(w, ctx, out)
            return
        s = w.start
        if (ctx.fmin >= s or ctx.fmax < s) and not ctx.may_wrap_inside():
            self._run_whole(w, ctx, out, 0.0 if ctx.fmin >= s else _TWO_PI)
        elif ctx.size > _P:
            self._run_packets(w, ctx, out)
        else:
            self._run_records(w, ctx, out)

    def _run_whole(
        self, w: _Window, ctx: _Ctx, out: list[tuple[int, int, LaserScan]], lift: float
    ) -> None:
        """The window's start is not crossed inside the batch: every phase is
        azimuth - start + lift (one constant), so the batch's extremes decide, and
        single records matter only where the window ends inside it."""
        s = w.start
        size = ctx.size
        ph_first = float(ctx.frad[0]) - s  # position 0 and size-1 are those records
        ph_last = float(ctx.frad[size - 1]) - s
        if lift:
            ph_first += lift
            ph_last += lift
        if w.last_phase is not None and ph_first < w.last_phase - math.pi:
            if w.active and not w.done:
                out.append((-1, len(out), self._emit(w, timed_out=False, received=ctx.arrival[0])))
            w.begin()
        if w.active and not w.done:
            e = size
            if not w.is_rotation:
                ph_max = ctx.fmax - s
                if lift:
                    ph_max += lift
                if ph_max > w.end:
                    e = int(np.argmax(ctx.phases(s) > w.end))
            if e > 0:
                self._accumulate(w, 0, e, ctx)
            if e < size:
                done = self._emit(w, timed_out=False, received=ctx.arrival[e // _P])
                out.append((e, len(out), done))
        w.last_phase = ph_last

    def _run_packets(self, w: _Window, ctx: _Ctx, out: list[tuple[int, int, LaserScan]]) -> None:
        """The per-record logic's result from per-packet extremes: only the packets where
        the window's start is crossed (or the azimuth jumps) and the first packet past
        its end are looked at record by record."""
        s = w.start
        pmin, pmax, jumpy = ctx.extremes()
        f0, f1 = ctx.ends()
        ph0 = f0 - s
        ph0 += _TWO_PI * (ph0 < 0.0)
        ph1 = f1 - s
        ph1 += _TWO_PI * (ph1 < 0.0)
        # Packets whose records' phases are not all (azimuth - start + one constant).
        mixed = ((pmin < s) & (pmax >= s)) | jumpy
        wraps: list[int] = []
        if w.last_phase is not None and ph0[0] < w.last_phase - math.pi:
            wraps.append(0)
        # Between packets: exact, from the records at their ends.
        wraps.extend(((np.flatnonzero(ph0[1:] < ph1[:-1] - math.pi) + 1) * _P).tolist())
        cache: dict[int, FloatArray] = {}
        for p in np.flatnonzero(mixed).tolist():
            pp = cache[p] = ctx.packet_phases(p, s)
            wraps.extend((np.flatnonzero(pp[1:] < pp[:-1] - math.pi) + (p * _P + 1)).tolist())
        wraps.sort()
        over_pkts: list[int] = []
        if not w.is_rotation:
            lift = np.where(pmax < s, _TWO_PI, 0.0)
            top = pmax - s + lift
            for p in cache:
                top[p] = cache[p].max()
            over_pkts = np.flatnonzero(top > w.end).tolist()
        size = ctx.size
        starts = [0, *wraps]
        ends = [*wraps, size]
        for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
            if k > 0:
                if w.active and not w.done:
                    done = self._emit(w, timed_out=False, received=ctx.arrival[a // _P])
                    out.append((a - 1, len(out), done))
                w.begin()
            if not w.active or w.done or b <= a:
                continue
            e = b
            for p in over_pkts:
                lo, hi = max(a, p * _P), min(b, (p + 1) * _P)
                if hi <= lo:
                    if p * _P >= b:
                        break
                    continue
                if p not in cache:
                    cache[p] = ctx.packet_phases(p, s)
                hit = np.flatnonzero(cache[p][lo - p * _P : hi - p * _P] > w.end)
                if hit.size:
                    e = lo + int(hit[0])
                    break
            if e > a:
                self._accumulate(w, a, e, ctx)
            if e < b:
                done = self._emit(w, timed_out=False, received=ctx.arrival[e // _P])
                out.append((e, len(out), done))
        w.last_phase = float(ph1[-1])

    def _run_records(self, w: _Window, ctx: _Ctx, out: list[tuple[int, int, LaserScan]]) -> None:
        """The per-record window logic (the window's start lies inside the batch)."""
        ph = ctx.phases(w.start)
        # A drop of more than half a turn is the rotor crossing the window's start.
        wraps = (np.flatnonzero(ph[1:] < ph[:-1] - math.pi) + 1).tolist()
        if w.last_phase is not None and ph[0] < w.last_phase - math.pi:
            wraps.insert(0, 0)
        starts = [0, *wraps]
        ends = [*wraps, ph.size]
        for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
            if k > 0:
                if w.active and not w.done:
                    done = self._emit(w, timed_out=False, received=ctx.arrival[a // _P])
                    out.append((a - 1, len(out), done))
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
                done = self._emit(w, timed_out=False, received=ctx.arrival[e // _P])
                out.append((e, len(out), done))
        w.last_phase = float(ph[-1])

    def _accumulate(self, w: _Window, a: int, e: int, ctx: _Ctx) -> None:
        w.t_lo = min(w.t_lo, ctx.time_at(a))
        w.t_hi = max(w.t_hi, ctx.time_at(e - 1))
        first_pkt, last_pkt = a // _P, (e - 1) // _P
        w.received = ctx.arrival[last_pkt]  # the last packet used, for a timeout
        # A window instance takes at most one run of records from each batch, and a
        # packet lies wholly in one batch, so no packet is counted twice.
        w.packets += last_pkt - first_pkt + 1
        if a == 0 and e == ctx.size:
            # The whole batch: its per-bin minimum is computed once for all windows.
            sc = ctx._scratch
            if sc is None:
                sc = self._scratch.get(ctx.rng.dtype)
                if sc is None:
                    sc = self._scratch[ctx.rng.dtype] = np.full(
                        self.projector.n_bins, np.inf, dtype=ctx.rng.dtype
                    )
                np.minimum.at(sc, ctx.bins, ctx.rng)
                ctx._scratch = sc
            if w.is_rotation:
                np.minimum(w.ranges, sc, out=w.ranges)
            else:
                f = w.first_bin
                np.minimum(w.ranges, sc[f : f + w.n_bins], out=w.ranges)
        else:
            pos, bins, rng = ctx.kept()
            k0, k1 = np.searchsorted(pos, (a, e))
            if k1 > k0:
                seg_bins = bins[k0:k1]
                seg_rng = rng[k0:k1]
                if w.is_rotation:
                    np.minimum.at(w.ranges, seg_bins, seg_rng)
                else:
                    local = seg_bins - w.first_bin
                    m = (local >= 0) & (local < w.n_bins)
                    np.minimum.at(w.ranges, local[m], seg_rng[m])
        if w.is_rotation and self.keep_points and ctx.batch is not None:
            order = ctx.order()
            rec = np.arange(a, e) if order is None else order[a:e]
            keep = ctx.batch.valid[rec]
            w.chunks.append((ctx.batch, rec[keep], ctx.times()[a:e][keep]))

    def _emit(self, w: _Window, *, timed_out: bool, received: float | None = None) -> LaserScan:
        w.active = True
        w.done = True
        first = self.projector.angle_min + w.first_bin * self.projector.angle_increment
        scan = LaserScan(
            angle_min=first,
            angle_increment=self.projector.angle_increment,
            ranges=w.ranges.astype(np.float64),
            stamp=w.t_hi,
            oldest=w.t_lo,
            received=w.received if received is None else received,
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
        inc = p.angle_increment
        # The robot-frame angles the sector's bins collect: its outer bin edges.
        edge_lo = p.angle_min + (w.first_bin - 0.5) * inc
        edge_hi = p.angle_min + (w.first_bin + w.n_bins - 0.5) * inc
        # The rotor sweeps robot-frame angles downwards for an upright sensor, so the
        # window opens at the sector's upper edge.
        psi_start = edge_hi if p.sense < 0 else edge_lo
        az_start = p.sense * (psi_start - p.psi0)
        lead, lag = p.window_margins(spec)
        w.start = (az_start - lead) % _TWO_PI
        w.end = min(edge_hi - edge_lo + lead + lag, _TWO_PI - 1e-6)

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
