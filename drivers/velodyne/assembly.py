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

Times: a record's time is estimated as its packet's time minus the firing time left
in the packet after it, a packet's time being its sensor timestamp placed on the
process clock (``sensor_clock.py``): its arrival time less the delay it had beyond
the quickest packet, so a backlog read late is stamped as old as it is. Timeouts are
judged on those times too while packets come (a backlog is not a silence).
``LaserScan.stamp``/``oldest`` are the newest and oldest record times in the scan's
window (no-returns included, since they also tell that a bin was empty at that time);
``received`` is the arrival time of the packet that completed the scan (the first
record past its end lies in it), or for a timed-out scan of the last packet used.

Packet loss and reordering are counted from the per-packet sensor timestamps: a gap
of k nominal packet periods is k-1 lost packets, a packet older than the newest one
seen is counted as reordered and left out (its sector may already be out).
Coverage: every scan carries ``covered``, per bin whether an accepted packet's firings
swept it, so the hole a lost, late or out-of-order packet leaves (bins that read
``inf``, unmeasured) is not mistaken for free space; ``uncovered_scans`` counts scans
with such a hole.

Speed: with an untilted mount (roll = pitch = 0) and without ``keep_points``, packets
given as bytes skip the full decode: the records a 2-D scan keeps are picked from the
raw distances by per-laser count limits (the range and z-band tests, precomputed
exactly for every raw value), and only those are projected, once per batch for every
window. A window checks a batch by its azimuth extremes and only looks at single
records where it starts or ends inside it. Other inputs take the general path, with
the same window logic.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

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
from drivers.velodyne.sensor_clock import TIME_JUMP_US, SensorClock, timestamp_step_us
from drivers.velodyne.stream_guard import StreamGuard

__all__ = ["LaserScanProjector", "MountPose", "Rotation", "RotationAssembler", "ScanMode"]

log = structlog.get_logger(__name__)

FloatArray = npt.NDArray[np.float64]
F32Array = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.intp]
RangeArray = npt.NDArray[np.floating]
ScanMode = Literal["ring", "band"]
_A = TypeVar("_A", bound=npt.NDArray[Any])

_TWO_PI = 2.0 * math.pi
_P = POINTS_PER_PACKET
_DUAL = 0x39
# rad: a point's bin angle vs its rotor azimuth, float32 rounding (a few 1e-7) with room
_ANGLE_EPS = 1e-5
_F_CDEG_TO_RAD = np.float32(math.pi / 18000.0)  # the codec's factor, the same float32
_CDEG_TO_RAD = math.pi / 18000.0
#: rpm: the rotor speeds ``quiet_until`` trusts (the Velodyne models spin at 300-1200).
PACE_RPM = (200.0, 1500.0)
# A window's plan: (_ACC, first, end) positions taken, (_EMIT, sort key, received time),
# (_BEGIN, 0, 0.0) a new instance.
_ACC, _EMIT, _BEGIN = 0, 1, 2
#: Packets up to which a window's coverage arcs are added in a Python loop (_cover).
_COVER_LOOP_PACKETS = 6
_MAX_HELD = 64  # packets held at most (85 ms at 754 packets/s)
_Action = tuple[int, int, float]
_Over = Callable[[int, int], int]  # first position in [a, b) past the end, else b
_Minima = tuple[dict[int, int], npt.NDArray[np.floating]]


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
            # Shared by projectors with the same selection (a few ms to build).
            key: tuple[object, ...] = (spec.name, self.mode, self.ring_for(spec), self.range_min)
            key += (self.z_min, self.z_max, self.mount.z) if self.mode == "band" else ()
            tab = _SCAN_TABLES.get(key)
            if tab is None or tab.spec is not spec:
                tab = _SCAN_TABLES[key] = _ScanTables(self, spec)
            self._tables[spec.name] = tab
        return tab

    def project(self, batch: PointBatch) -> tuple[IntArray, IntArray, FloatArray]:
        """The kept records: (record index, bin index, robot-frame range), index-sorted."""
        idx, bins, rng = self._project(batch)
        if self.yaw_only:
            keep = np.isfinite(rng)  # out of range is marked inf by _project
            return idx[keep], bins[keep], rng[keep].astype(np.float64)
        return idx, bins, rng.astype(np.float64)

    def _project(
        self, batch: PointBatch, *, wrap: bool = True
    ) -> tuple[IntArray, IntArray, RangeArray]:
        """(record index, bin, range) of the selected records; with ``yaw_only`` the
        records outside the robot-frame range limits are kept with range inf (and
        without ``wrap`` a bin may be ``n_bins``, see ``project_yaw``)."""
        if self.yaw_only:
            tab = self.tables(batch.spec)
            n = batch.n_packets
            d = batch.distance
            idx = np.flatnonzero((d >= tab.tile("lo", n)) & (d <= tab.tile("hi", n)))
            bins, rng = self.project_yaw(
                d[idx], batch.azimuth[idx], tab.tile("cos_el", n)[idx], wrap=wrap
            )
            return idx, bins, rng
        return self._project_tilted(batch)

    def project_yaw(
        self, distance: F32Array, azimuth: F32Array, cos_el: F32Array, *, wrap: bool = True
    ) -> tuple[IntArray, F32Array]:
        """Bins and robot-frame ranges of records (yaw-only mounts), float32.

        ``distance`` (m), ``azimuth`` (rad, the record's own) and ``cos_el`` (its
        laser's) per record; a range outside [range_min, range_max] comes back inf.
        Elementwise, so a record gets the same bin and range in any batch. Without
        ``wrap`` a bin may be ``n_bins`` (the angle pi, which is bin 0).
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
        ang = np.arctan2(yr, xr)
        # sqrt(x^2 + y^2): a seventh of np.hypot's cost here, and nothing to fear from
        # overflow at these magnitudes (the sensor's ranges end at 131 m).
        rng: F32Array = xr * xr
        yr *= yr
        rng += yr
        np.sqrt(rng, out=rng)
        ang *= self._inv_inc32
        ang += self._bin0_32  # >= 0.5 - rounding: truncation is floor
        bins: IntArray = ang.astype(np.intp)
        if wrap:
            np.subtract(bins, self.n_bins, out=bins, where=bins >= self.n_bins)
        if rng.size and (rng.min() < self._rmin32 or rng.max() > self._rmax32):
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
        self._base16 = {"lo": self.lo16.reshape(-1), "size": self.size16.reshape(-1)}
        self._tiled: dict[str, npt.NDArray[np.float32]] = {}
        self._tiled16: dict[str, npt.NDArray[np.uint16]] = {}
        self._capacity = 0

    def tile(self, name: str, n: int) -> npt.NDArray[np.float32]:
        """The per-slot table ``name`` repeated for ``n`` packets (read-only)."""
        if n > self._capacity:
            cap = max(n, 2 * self._capacity, 8)
            self._tiled = {k: _frozen(np.tile(v, cap)) for k, v in self._base.items()}
            self._tiled16 = {k: _frozen(np.tile(v, cap)) for k, v in self._base16.items()}
            self._capacity = cap
        return self._tiled[name][: n * _P]

    def tile16(self, name: str, n: int) -> npt.NDArray[np.uint16]:
        """The raw-count limits ``lo``/``size`` per slot, repeated for ``n`` packets."""
        if n > self._capacity:
            self.tile("lo", n)
        return self._tiled16[name][: n * _P]


_SCAN_TABLES: dict[tuple[object, ...], _ScanTables] = {}


def _frozen(arr: _A) -> _A:
    arr.setflags(write=False)
    return arr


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
        self.held_last: float | None = None  # upper bound of last_phase with held packets
        self.seq = 0
        self.ranges: RangeArray = np.full(n_bins, np.inf, dtype=dtype)
        self.t_lo = math.inf
        self.t_hi = -math.inf
        self.received = math.nan
        self.packets = 0
        self.chunks: list[tuple[PointBatch, npt.NDArray[np.intp], FloatArray]] = []
        # Rotor phase arcs (rad past start, [lo, hi]) the accepted packets' firings swept.
        self.cover: list[list[float]] = []
        # Each bin centre's rotor phase, for the start it was computed for (_coverage).
        self.bin_phase: FloatArray | None = None
        self.bin_phase_start = math.nan

    def clear(self) -> None:
        """A new instance's data (the flags are the planner's)."""
        self.ranges = np.full(self.n_bins, np.inf, dtype=self.dtype)
        self.t_lo = math.inf
        self.t_hi = -math.inf
        self.received = math.nan
        self.packets = 0
        self.chunks = []
        self.cover = []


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
        "_faz_time",
        "_may_wrap",
        "_order",
        "_packet_bounds",
        "_per_packet",
        "_per_packet_arrays",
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
        "n_bins",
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
        placed: list[float],
        idx: IntArray,
        bins: IntArray,
        rng: RangeArray,
        n_bins: int,
        batch: PointBatch | None,
        bounds: tuple[float, float] | None = None,
        packet_bounds: list[tuple[float, float] | None] | None = None,
    ) -> None:
        self.timing = timing
        self.frad = frad
        self.dual = dual
        self.any_dual = any(dual)
        self.arrival = arrival
        ls, ld = timing.last_single, timing.last_dual
        # Record times come from the packets' placed times (the sensor clock); the
        # arrival times are when the process got them (``received``).
        self.base = [a - (ld if d else ls) for a, d in zip(placed, dual, strict=True)]
        self.idx = idx
        self.n_bins = n_bins
        self.bins = bins  # may hold n_bins (= bin 0)
        self.rng = rng
        self.batch = batch
        self.size = len(arrival) * _P
        # Bounds of the azimuths: exact, or (from the decoder's integers) a little wide;
        # either way every record's azimuth lies in [fmin, fmax].
        if bounds is None:
            self.fmin = float(frad.min())
            self.fmax = float(frad.max())
        else:
            self.fmin, self.fmax = bounds
        self._faz_time: FloatArray | None = None
        self._order: IntArray | None = None
        self._scratch: RangeArray | None = None
        self._packet_bounds = packet_bounds
        self._may_wrap: bool | None = None
        self._per_packet: tuple[list[float], list[float], list[float], list[float]] | None = None
        self._per_packet_arrays: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None

    def per_packet(self) -> tuple[list[float], list[float], list[float], list[float]]:
        """Per packet: bounds of its azimuths (low, high; exact or a little wide) and the
        exact azimuths at its first and last positions (records 0 and 383)."""
        if self._per_packet is None:
            n = len(self.arrival)
            pb = self._packet_bounds if self._packet_bounds is not None else [None] * n
            lows = [b[0] if b is not None else math.nan for b in pb]
            highs = [b[1] if b is not None else math.nan for b in pb]
            missing = [p for p, b in enumerate(pb) if b is None]
            if missing:
                per = self.frad.reshape(-1, _P)[missing]
                mins, maxs = per.min(axis=1).tolist(), per.max(axis=1).tolist()
                for p, lo, hi in zip(missing, mins, maxs, strict=True):
                    lows[p], highs[p] = lo, hi
            f = self.frad
            self._per_packet = (lows, highs, f[0::_P].tolist(), f[_P - 1 :: _P].tolist())
        return self._per_packet

    def per_packet_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """:meth:`per_packet` as float64 arrays."""
        if self._per_packet_arrays is None:
            lows, highs, firsts, lasts = self.per_packet()
            f64 = np.float64
            self._per_packet_arrays = (
                np.array(lows, dtype=f64),
                np.array(highs, dtype=f64),
                np.array(firsts, dtype=f64),
                np.array(lasts, dtype=f64),
            )
        return self._per_packet_arrays

    def packet_phases(self, p: int, start: float) -> FloatArray:
        """Rotor phase past ``start`` of packet ``p``'s positions (as ``phases``)."""
        if self.dual[p]:
            ph = self.faz_time()[p * _P : (p + 1) * _P] - start
        else:  # positions are records: no need to widen the whole batch
            ph = self.frad[p * _P : (p + 1) * _P].astype(np.float64) - start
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
        """Whether some position's azimuth may drop by more than half a turn (then a
        window's start may be crossed inside the batch whatever the extremes say)."""
        limit = math.pi - 1e-6
        if self.fmax - self.fmin <= limit:
            return False
        if self._may_wrap is None:
            # Inside a packet (by its bounds), or between two packets (exactly).
            lows, highs, firsts, lasts = self.per_packet()
            self._may_wrap = any(h - lo > limit for lo, h in zip(lows, highs, strict=True)) or any(
                f < p - limit for p, f in zip(lasts, firsts[1:], strict=False)
            )
        return self._may_wrap

    def positions(self) -> IntArray:
        """The selected records' positions (in ``idx`` order, not sorted)."""
        order = self.order()
        if order is None:
            return self.idx
        pos = np.empty_like(order)
        pos[order] = np.arange(order.size)
        return pos[self.idx]

    def group_minima(self, cuts: list[int]) -> _Minima:
        """Per interval between consecutive ``cuts`` (positions), the selected records'
        minimum range per bin: rows of n_bins + 1 (the last one folded into bin 0)."""
        nb1 = self.n_bins + 1
        rows = np.full((len(cuts) - 1) * nb1, np.inf, dtype=self.rng.dtype)
        if self.any_dual:
            ids = np.searchsorted(np.asarray(cuts), self.positions(), side="right") - 1
        else:  # positions are idx, sorted: split it at the cuts (few searches)
            edges = np.searchsorted(self.idx, cuts)
            ids = np.repeat(np.arange(len(cuts) - 1), np.diff(edges))
        np.minimum.at(rows, ids * nb1 + self.bins, self.rng)
        grid = rows.reshape(-1, nb1)
        np.minimum(grid[:, 0], grid[:, self.n_bins], out=grid[:, 0])
        return {c: i for i, c in enumerate(cuts)}, grid

    def times(self) -> FloatArray:
        """Every record's estimated time by position (for ``keep_points``)."""
        assert self.batch is not None
        base = np.repeat(np.asarray(self.base, dtype=np.float64), _P)
        t: FloatArray = base + self.batch.time_offset.astype(np.float64)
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
    ``sector_scans``, ``sectors_timed_out``, ``uncovered_scans`` (scans with a bin no
    accepted packet covered), ``second_stream_packets`` (left out while a second stream
    was interleaved, ``stream_guard``); ``decoder`` has the decode counters.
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
        self.uncovered_scans = 0
        self.second_stream_packets = 0
        self.stream_guard = StreamGuard()

        # Ranges accumulate in the projection's dtype (float32 for untilted mounts).
        self._dtype: type[np.floating] = np.float32 if self.projector.yaw_only else np.float64
        self._rotation = _Window(None, self.projector.n_bins, dtype=self._dtype)
        self._rotation.start = self.cut_angle
        self._sectors: dict[str, _Window] = {}
        self._windows: tuple[_Window, ...] = (self._rotation,)
        self._spec: ModelSpec | None = None
        self._last_ts: int | None = None
        self._clock = SensorClock()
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
        # Packets held for the next batch (see _may_hold); tests can turn it off.
        self._defer = True
        self._held: list[tuple[RawPackets, list[float], list[float]]] = []
        self._held_n = 0
        # The stream's pace, for quiet_until: the last accepted packet's first rotor
        # azimuth (rad), placed time and packet period, and the rotor's speed (rad/s).
        self._pace: tuple[float, float, float] | None = None
        self._omega: float | None = None

    # ------------------------------------------------------------------ public API

    def add_sector(self, name: str, angle_lo: float, angle_hi: float) -> None:
        """Register a robot-frame sector [angle_lo, angle_hi] (rad, -pi <= lo < hi <= pi).

        Its scans carry ``sector=name`` and cover the bins whose centres lie in it.
        """
        if name in self._sectors:
            raise ValueError(f"sector {name!r} is already registered")
        self._release()
        if not -math.pi <= angle_lo < angle_hi <= math.pi:
            raise ValueError(
                f"sector {name!r}: need -pi <= angle_lo < angle_hi <= pi, got "
                f"[{angle_lo}, {angle_hi}]"
            )
        first, count = self.projector.sector_bins(angle_lo, angle_hi)
        w = _Window(name, count, first, self._dtype)
        w.angle_lo, w.angle_hi = angle_lo, angle_hi
        self._sectors[name] = w
        self._windows = (self._rotation, *self._sectors.values())
        if self._spec is not None:
            self._place_sector(w, self._spec)

    def remove_sector(self, name: str) -> None:
        """Stop producing scans for sector ``name``."""
        self._release()
        del self._sectors[name]
        self._windows = (self._rotation, *self._sectors.values())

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
        self._process(decoded, arrival, out)
        if len(out) > 1:
            out.sort(key=lambda e: (e[0], e[1]))
        self._maybe_log(arrival[-1])
        return [scan for _i, _k, scan in out]

    def quiet_until(self) -> float | None:
        """The process-clock time before which no packet of the stream can complete a scan.

        From the last packet accepted and the rotor's speed measured between the last
        two: the first packet that may cross the edge where a window closes (the
        rotation's cut, a sector's end) cannot have been placed earlier, and no packet
        arrives before its placed time (``sensor_clock.py``). A reader may leave the socket
        alone until then and read the backlog in one batch: the scans, and the feed
        call that returns each, are the same. None when no stream is known (no packet
        yet, a rotor speed outside ``PACE_RPM``, or a gap between the last two
        packets).
        """
        pace, omega = self._pace, self._omega
        if pace is None or omega is None:
            return None
        az, placed, period = pace
        width = omega * period  # the rotor azimuth one packet sweeps
        gap = _TWO_PI
        for w in self._windows:
            g = (w.start + (0.0 if w.is_rotation else w.end) - az) % _TWO_PI
            if g < 0.5 * width:  # inside the last packet's first half: crossed by it
                g += _TWO_PI
            gap = min(gap, g)
        return placed + gap / omega - period

    def flush(self) -> None:
        """Process the packets held for the next batch now (see ``_may_hold``).

        They complete no scan, so nothing is returned and no scan changes; the next
        ``feed`` has that much less to do. A reader that has just read a backlog and
        waits for the packet that completes a scan calls it, so that packet's feed
        does not carry the backlog's work.
        """
        self._release()

    def _track_pace(
        self,
        azimuth: list[float],
        accept: list[bool],
        placed: list[float],
        tm: _Timing,
        dual: list[bool],
    ) -> None:
        """Remember the last accepted packet and the rotor's speed since the one before."""
        n = len(placed)
        if n == 0:
            return
        last = len(accept) - 1
        while not accept[last]:
            last -= 1
        period = tm.period_dual if dual[last] else tm.period_single
        az, t = azimuth[last], placed[-1]
        prev: tuple[float, float] | None = None
        if n >= 2:
            before = last - 1
            while not accept[before]:
                before -= 1
            prev = (azimuth[before], placed[-2])
        elif self._pace is not None:
            prev = self._pace[0], self._pace[1]
        self._omega = None
        if prev is not None:
            dt = t - prev[1]
            # Neighbours only (at most a few packet periods apart): their azimuth step
            # is a small fraction of a turn, so the wrap is never ambiguous.
            if 0.0 < dt <= 4.0 * tm.period_single:
                omega = ((az - prev[0]) % _TWO_PI) / dt
                if PACE_RPM[0] * _TWO_PI / 60.0 <= omega <= PACE_RPM[1] * _TWO_PI / 60.0:
                    self._omega = omega
        self._pace = (az, t, period)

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
            self._release()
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

    def _second_stream_began(self) -> None:
        g = self.stream_guard
        log.error(
            "velodyne_second_stream",
            reason=g.reason,
            clock_events=g.clock_events,
            azimuth_events=g.azimuth_events,
            action=(
                "no packet is used until one stream remains for about 1 s: no scans, so "
                "safety stops the car (stale_scan)"
            ),
            hint=(
                "another sensor or a replayed capture sends to this port from the sensor's "
                "address; give each car's sensor its own address and port (docs/install.md)"
            ),
        )

    def _invalid(self, count: int, why: str) -> None:
        self.invalid_packets += count
        if not self._invalid_logged:
            self._invalid_logged = True
            log.warning("velodyne_invalid_packet", reason=why, note="dropped; logged once")

    # ------------------------------------------------------------------ assembly

    def _order(
        self,
        ts_all: list[int],
        dual: list[bool],
        tm: _Timing,
        arrival: list[float],
        azimuth: list[float],
    ) -> tuple[list[bool], list[float]]:
        """Count loss and reordering from the sensor timestamps: which packets to use,
        and the times of those (placed by the sensor clock, ``sensor_clock.py``).
        While a second stream is interleaved (``stream_guard.py``) no packet is used."""
        accept = [True] * len(ts_all)
        times: list[float] = []
        last = self._last_ts
        us_single, us_dual = tm.period_single * 1e6, tm.period_dual * 1e6
        clock = self._clock
        guard = self.stream_guard
        for i, ts in enumerate(ts_all):
            was_tripped = guard.tripped
            if guard.observe(ts, azimuth[i], us_dual if dual[i] else us_single):
                if not was_tripped:
                    self._second_stream_began()
                self.second_stream_packets += 1
                accept[i] = False
                last = None  # once one stream remains, its clock is placed afresh
                continue
            if was_tripped:
                log.warning(
                    "velodyne_second_stream_gone",
                    dropped_packets=self.second_stream_packets,
                    note="one stream again: packets are used",
                )
            step: int | None = None
            if last is not None:
                dt = timestamp_step_us(ts, last)
                if -TIME_JUMP_US < dt <= 0:
                    # Late (or repeated): counted, left out. A late packet had been
                    # counted as lost when the gap it leaves was seen; take that back.
                    self.reordered_packets += 1
                    if dt < 0 and self.lost_packets > 0:
                        self.lost_packets -= 1
                    accept[i] = False
                    continue
                if abs(dt) >= TIME_JUMP_US:
                    self.time_jumps += 1
                else:
                    step = dt
                    gap = round(dt / (us_dual if dual[i] else us_single)) - 1
                    if gap > 0:
                        self.lost_packets += gap
            times.append(clock.place(step, arrival[i]))
            last = ts
        self._last_ts = last
        return accept, times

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
        if raw is not None:
            azimuth = [a * _CDEG_TO_RAD for a in raw.first_azimuth_cdeg()]
        else:
            assert batch is not None
            azimuth = batch.firing_azimuth[0::_P].astype(np.float64).tolist()
        accept, placed = self._order(ts, dual, tm, arrival, azimuth)
        self._track_pace(azimuth, accept, placed, tm, dual)
        # Timeouts are judged on the sensor's timeline: a backlog read late is data
        # that came, not a silence (after a real gap the first packet is placed late).
        for scan in self._timeouts(placed[0] if placed else arrival[-1]):
            out.append((-1, len(out), scan))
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
        if raw is not None:
            if self._defer and self._may_hold(raw):
                self._hold(raw, arrival, placed)
                return
            if self._held:
                raw, arrival, placed = self._take_held(raw, arrival, placed)
                dual = raw.dual
        elif self._held:
            self._release(out)
        self._project_and_run(raw, batch, arrival, placed, dual, out)

    def _project_and_run(
        self,
        raw: RawPackets | None,
        batch: PointBatch | None,
        arrival: list[float],
        placed: list[float],
        dual: list[bool],
        out: list[tuple[int, int, LaserScan]],
    ) -> None:
        proj = self.projector
        if raw is not None:
            spec = raw.spec
            tm = _timing(spec)
            tab = proj.tables(spec)
            n = raw.n
            dist = raw.distance_raw()
            if n <= 8:  # fewer calls
                sel = (dist - tab.lo16) < tab.size16
                idx: IntArray = np.flatnonzero(sel)
                d = tab.lut.take(dist[sel])
            else:  # a contiguous copy is cheaper to index
                flat = dist.reshape(-1)
                idx = np.flatnonzero((flat - tab.tile16("lo", n)) < tab.tile16("size", n))
                d = tab.lut.take(flat.take(idx))
            if tab.has_offsets:
                faz = raw.firing_azimuth_cdeg()
                frad: F32Array = faz * _F_CDEG_TO_RAD
                az = offset_azimuth(faz[idx], tab.tile("az_offset", n)[idx])
            else:
                frad = raw.firing_azimuth()
                az = frad[idx]
            bins, rng = proj.project_yaw(d, az, tab.tile("cos_el", n)[idx], wrap=False)
            ctx = _Ctx(
                tm,
                frad,
                dual,
                arrival,
                placed,
                idx,
                bins,
                rng,
                proj.n_bins,
                None,
                raw.bounds,
                raw.packet_bounds,
            )
        else:
            assert batch is not None
            tm = _timing(batch.spec)
            idx, bins, rng_any = proj._project(batch, wrap=False)
            ctx = _Ctx(
                tm,
                batch.firing_azimuth,
                dual,
                arrival,
                placed,
                idx,
                bins,
                rng_any,
                proj.n_bins,
                batch,
            )
        self._run_windows(ctx, out)
        if ctx._scratch is not None:
            ctx._scratch[ctx.bins] = np.inf  # back to all inf for the next batch
            ctx._scratch[0] = np.inf  # (bin n_bins was folded into it)

    # Held packets. A packet that, by the bounds of its azimuths, neither crosses a
    # window's start nor (for an open sector) its end cannot complete or begin any
    # scan, and leaves every window's flags and first time as they are: it is held
    # (its header already counted) and processed with the next packet that may, in
    # one vectorised batch, so that 1-2 packets per feed cost about what a batch of
    # a dozen does. The scans, their values and the feed call that returns each are
    # the same as without holding; a timeout, a poll, a new or removed sector and a
    # model change first process what is held.

    def _may_hold(self, raw: RawPackets) -> bool:
        bounds = raw.bounds
        if bounds is None or self._held_n + raw.n > _MAX_HELD:
            return False
        lo, hi = bounds
        if hi - lo >= math.pi - 1e-6 or (self._held and self._held[0][0].spec is not raw.spec):
            return False
        tol = 1e-9  # phases are computed from these in float64: a few ulp
        tops: list[float] = []
        held = bool(self._held)
        for w in self._windows:
            s = w.start
            if lo >= s:
                lift = 0.0
            elif hi < s:
                lift = _TWO_PI
            else:
                return False  # the start may be crossed inside
            last = w.held_last if held else w.last_phase
            if last is not None and lo - s + lift - tol < last - math.pi:
                return False  # may wrap against the previous packet
            top = hi - s + lift + tol
            if not w.is_rotation and w.active and not w.done and top > w.end:
                return False  # may end inside
            tops.append(top)
        for w, top in zip(self._windows, tops, strict=True):
            w.held_last = top  # an upper bound of its last phase, for the next check
        return True

    def _hold(self, raw: RawPackets, arrival: list[float], placed: list[float]) -> None:
        if not isinstance(raw.buffer, bytes):  # the caller may reuse its buffer
            raw = raw.copy()
        self._held.append((raw, arrival, placed))
        self._held_n += raw.n

    def _take_held(
        self, raw: RawPackets | None, arrival: list[float], placed: list[float]
    ) -> tuple[RawPackets, list[float], list[float]]:
        parts = [r for r, _a, _p in self._held]
        got = [t for _r, a, _p in self._held for t in a]
        at = [t for _r, _a, p in self._held for t in p]
        if raw is not None:
            parts.append(raw)
            got.extend(arrival)
            at.extend(placed)
        self._held = []
        self._held_n = 0
        return RawPackets.concat(parts), got, at

    def _release(self, out: list[tuple[int, int, LaserScan]] | None = None) -> None:
        """Process the held packets now (they complete nothing by themselves)."""
        if self._held:
            raw, arrival, placed = self._take_held(None, [], [])
            sink: list[tuple[int, int, LaserScan]] = [] if out is None else out
            self._project_and_run(raw, None, arrival, placed, raw.dual, sink)

    # The windows in two passes. Planning decides, per window and from the azimuths
    # alone, where it wraps and ends and which positions it takes (the window's flags
    # change here); then one grouped bin minimum over the batch's intervals serves
    # every window's taken positions, and the plans are applied in order.

    def _run_windows(self, ctx: _Ctx, out: list[tuple[int, int, LaserScan]]) -> None:
        plans: list[tuple[_Window, list[_Action]]] = []
        cuts = {0, ctx.size}
        for w in self._windows:
            plan: list[_Action] = []
            self._plan(w, ctx, plan)
            plans.append((w, plan))
            for act in plan:
                if act[0] == _ACC:
                    cuts.add(act[1])
                    cuts.add(int(act[2]))
        minima = ctx.group_minima(sorted(cuts)) if len(cuts) > 2 else None
        for w, plan in plans:
            for act in plan:
                if act[0] == _ACC:
                    self._accumulate(w, act[1], int(act[2]), ctx, minima)
                elif act[0] == _EMIT:
                    out.append((act[1], len(out), self._emit(w, timed_out=False, received=act[2])))
                else:
                    w.clear()

    def _plan(self, w: _Window, ctx: _Ctx, plan: list[_Action]) -> None:
        if self._per_record_windows:
            self._plan_records(w, ctx, plan)
            return
        s = w.start
        if (ctx.fmin >= s or ctx.fmax < s) and not ctx.may_wrap_inside():
            self._plan_whole(w, ctx, plan, 0.0 if ctx.fmin >= s else _TWO_PI)
        elif ctx.size > _P:
            self._plan_packets(w, ctx, plan)
        else:
            self._plan_records(w, ctx, plan)

    @staticmethod
    def _segment(
        w: _Window, ctx: _Ctx, plan: list[_Action], k: int, a: int, b: int, first_over: _Over
    ) -> None:
        """The state machine over one run of positions [a, b) between crossings of the
        window's start (k > 0: [a, b) starts with one)."""
        if k > 0:
            if w.active and not w.done:
                plan.append((_EMIT, a - 1, ctx.arrival[a // _P]))
            plan.append((_BEGIN, 0, 0.0))
            w.active, w.done = True, False
        if not w.active or w.done or b <= a:
            return
        e = b if w.is_rotation else first_over(a, b)
        if e > a:
            plan.append((_ACC, a, e))
        if e < b:
            # Complete: the packet holding the first position past the end finished it.
            plan.append((_EMIT, e, ctx.arrival[e // _P]))
            w.done = True

    def _plan_whole(self, w: _Window, ctx: _Ctx, plan: list[_Action], lift: float) -> None:
        """The window's start is not crossed inside the batch: every phase is
        azimuth - start + lift (one constant), so the batch's extremes decide, and
        single records matter only where the window ends inside it."""
        s = w.start
        size = ctx.size
        ph_first = float(ctx.frad[0]) - s  # positions 0 and size-1 are those records
        ph_last = float(ctx.frad[size - 1]) - s
        if lift:
            ph_first += lift
            ph_last += lift

        def first_over(a: int, b: int) -> int:
            top = ctx.fmax - s
            if lift:
                top += lift
            if top > w.end:
                over = np.flatnonzero(ctx.phases(s) > w.end)
                if over.size:  # (the bound may be a little wide)
                    return int(over[0])
            return b

        if w.last_phase is not None and ph_first < w.last_phase - math.pi:
            self._segment(w, ctx, plan, 1, 0, size, first_over)
        else:
            self._segment(w, ctx, plan, 0, 0, size, first_over)
        w.last_phase = ph_last

    def _plan_packets(self, w: _Window, ctx: _Ctx, plan: list[_Action]) -> None:
        """The per-record logic's result, packet by packet: only the packets where the
        window's start may be crossed (or the azimuth may jump) and the first packet
        past its end are looked at record by record; the others by their bounds, all
        packets at once."""
        s = w.start
        end = w.end
        sector = not w.is_rotation
        lows, highs, firsts, lasts = ctx.per_packet_arrays()
        # The float64 arithmetic of ``phases``, per packet's first and last position.
        ph0 = firsts - s
        ph0 += _TWO_PI * (ph0 < 0.0)
        ph1 = lasts - s
        ph1 += _TWO_PI * (ph1 < 0.0)
        before = np.empty_like(ph1)  # the phase of the position before each packet
        before[0] = math.nan if w.last_phase is None else w.last_phase
        before[1:] = ph1[:-1]
        # Between packets: exact, from the records at the ends (nan compares False).
        between = np.flatnonzero(ph0 < before - math.pi) * _P
        # Phases not all (azimuth - start + one constant): record by record.
        crossing = np.flatnonzero(((lows < s) & (s <= highs)) | (highs - lows > math.pi - 1e-6))
        top = highs - s
        top += _TWO_PI * (highs < s)
        wraps: list[int] = between.tolist()
        cache: dict[int, FloatArray] = {}
        for p in crossing.tolist():
            pp = cache[p] = ctx.packet_phases(p, s)
            inside = np.flatnonzero(pp[1:] < pp[:-1] - math.pi)
            if inside.size:
                wraps.extend((inside + (p * _P + 1)).tolist())
            top[p] = float(pp.max()) if sector else 0.0
        over_pkts: list[int] = np.flatnonzero(top > end).tolist() if sector else []
        last = float(ph1[-1])
        wraps.sort()

        def first_over(a: int, b: int) -> int:
            for p in over_pkts[bisect.bisect_left(over_pkts, a // _P) :]:
                lo, hi = max(a, p * _P), min(b, (p + 1) * _P)
                if hi <= lo:
                    if p * _P >= b:
                        break
                    continue
                if p not in cache:
                    cache[p] = ctx.packet_phases(p, s)
                hit = np.flatnonzero(cache[p][lo - p * _P : hi - p * _P] > end)
                if hit.size:
                    return lo + int(hit[0])
            return b

        starts = [0, *wraps]
        ends = [*wraps, ctx.size]
        for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
            self._segment(w, ctx, plan, k, a, b, first_over)
        w.last_phase = last

    def _plan_records(self, w: _Window, ctx: _Ctx, plan: list[_Action]) -> None:
        """The per-record window logic (the reference the others reproduce)."""
        ph = ctx.phases(w.start)
        # A drop of more than half a turn is the rotor crossing the window's start.
        wraps = (np.flatnonzero(ph[1:] < ph[:-1] - math.pi) + 1).tolist()
        if w.last_phase is not None and ph[0] < w.last_phase - math.pi:
            wraps.insert(0, 0)

        def first_over(a: int, b: int) -> int:
            over = np.flatnonzero(ph[a:b] > w.end)
            return a + int(over[0]) if over.size else b

        starts = [0, *wraps]
        ends = [*wraps, ph.size]
        for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
            self._segment(w, ctx, plan, k, a, b, first_over)
        w.last_phase = float(ph[-1])

    def _accumulate(self, w: _Window, a: int, e: int, ctx: _Ctx, minima: _Minima | None) -> None:
        w.t_lo = min(w.t_lo, ctx.time_at(a))
        w.t_hi = max(w.t_hi, ctx.time_at(e - 1))
        first_pkt, last_pkt = a // _P, (e - 1) // _P
        w.received = ctx.arrival[last_pkt]  # the last packet used, for a timeout
        # A window instance takes at most one run of records from each batch, and a
        # packet lies wholly in one batch, so no packet is counted twice.
        w.packets += last_pkt - first_pkt + 1
        f = w.first_bin
        if minima is None:
            # The whole batch (a == 0, e == size): its per-bin minimum, once for all.
            sc = ctx._scratch
            if sc is None:
                sc = ctx._scratch = self._shared_scratch(ctx.rng.dtype)
                np.minimum.at(sc, ctx.bins, ctx.rng)
                n_bins = self.projector.n_bins
                if sc[n_bins] < sc[0]:  # the angle pi is bin 0
                    sc[0] = sc[n_bins]
            np.minimum(w.ranges, sc[f : f + w.n_bins], out=w.ranges)
        else:
            index, rows = minima
            r0, r1 = index[a], index[e]
            block = rows[r0:r1, f : f + w.n_bins]
            np.minimum(w.ranges, block[0] if r1 - r0 == 1 else block.min(axis=0), out=w.ranges)
        if w.is_rotation and self.keep_points and ctx.batch is not None:
            order = ctx.order()
            rec = np.arange(a, e) if order is None else order[a:e]
            keep = ctx.batch.valid[rec]
            w.chunks.append((ctx.batch, rec[keep], ctx.times()[a:e][keep]))
        self._cover(w, a, e, ctx)

    @staticmethod
    def _cover(w: _Window, a: int, e: int, ctx: _Ctx) -> None:
        """Add the rotor arcs that positions [a, e) swept to the window's coverage.

        Each packet's firings sweep one arc. It is widened on both sides by a twelfth
        of the packet's own span (a block's step, whatever the rotation rate), so the
        arcs of consecutive packets overlap, and a lost or rejected packet leaves a
        gap of about its span.
        """
        faz = ctx.frad if ctx.order() is None else ctx.faz_time()  # by position
        p0, p1 = a // _P, (e - 1) // _P
        if p1 - p0 < _COVER_LOOP_PACKETS:
            # A few packets: the arc loop in Python floats, cheaper than numpy's calls on
            # tiny arrays; the same operations in float64, so the same arcs.
            start, cover = w.start, w.cover
            for b0 in range(p0 * _P, p1 * _P + 1, _P):
                span_1 = (float(faz[b0 + _P - 1]) - float(faz[b0])) % _TWO_PI
                tol_1 = span_1 / BLOCKS_PER_PACKET + _ANGLE_EPS
                arc_lo = (float(faz[max(b0, a)]) - start) % _TWO_PI - tol_1
                arc_hi = (float(faz[min(b0 + _P, e) - 1]) - start) % _TWO_PI + tol_1
                if cover and cover[-1][0] <= arc_lo <= cover[-1][1]:
                    cover[-1][1] = max(cover[-1][1], arc_hi)
                else:
                    cover.append([arc_lo, arc_hi])
            return
        pk = np.arange(p0, p1 + 1)
        base = pk * _P
        first = np.maximum(base, a)
        last = np.minimum(base + _P, e) - 1
        span = np.mod(faz[base + _P - 1].astype(np.float64) - faz[base], _TWO_PI)
        tol = span / BLOCKS_PER_PACKET + _ANGLE_EPS
        lo = np.mod(faz[first].astype(np.float64) - w.start, _TWO_PI) - tol
        hi = np.mod(faz[last].astype(np.float64) - w.start, _TWO_PI) + tol
        cover = w.cover
        # Usually every arc overlaps the one before (one sweep): merged at once, the same
        # arc the loop below makes. Otherwise (a gap, a wrap) the loop, arc by arc.
        if cover and cover[-1][0] <= float(lo[0]) <= cover[-1][1]:
            cur_lo, cur_hi, rest = cover[-1][0], cover[-1][1], 0
        else:
            cur_lo, cur_hi, rest = float(lo[0]), float(hi[0]), 1
        lo_r, hi_r = lo[rest:], hi[rest:]
        reach = np.maximum.accumulate(np.concatenate(([cur_hi], hi_r)))[:-1]
        if np.all(lo_r >= cur_lo) and np.all(lo_r <= reach):
            merged = max(cur_hi, float(hi_r.max())) if hi_r.size else cur_hi
            if rest == 0:
                cover[-1][1] = merged
            else:
                cover.append([cur_lo, merged])
            return
        for arc_lo, arc_hi in zip(lo.tolist(), hi.tolist(), strict=True):
            if cover and cover[-1][0] <= arc_lo <= cover[-1][1]:
                cover[-1][1] = max(cover[-1][1], arc_hi)
            else:
                cover.append([arc_lo, arc_hi])

    def _coverage(self, w: _Window) -> npt.NDArray[np.bool_]:
        """Which of the window's bins the arcs swept: a bin counts when the rotor phase
        of its centre lies in one (through the mount yaw; a tilt or per-laser azimuth
        offsets move a point by at most the window margins)."""
        phase = w.bin_phase
        if phase is None or w.bin_phase_start != w.start:
            p = self.projector
            psi = p.angle_min + (w.first_bin + np.arange(w.n_bins)) * p.angle_increment
            phase = w.bin_phase = np.mod(p.sense * (psi - p.psi0) - w.start, _TWO_PI)
            w.bin_phase_start = w.start
        covered = np.zeros(w.n_bins, dtype=np.bool_)
        for arc_lo, arc_hi in w.cover:
            covered |= (phase >= arc_lo) & (phase <= arc_hi)
        return covered

    def _shared_scratch(self, dtype: np.dtype[np.floating]) -> RangeArray:
        """An all-inf bin array (one more bin: an unwrapped bin n_bins lands there),
        filled with a batch's per-bin minimum and reset after the batch."""
        sc = self._scratch.get(dtype)
        if sc is None:
            sc = self._scratch[dtype] = np.full(self.projector.n_bins + 1, np.inf, dtype=dtype)
        return sc

    def _emit(self, w: _Window, *, timed_out: bool, received: float | None = None) -> LaserScan:
        """The window's scan (its flags are the caller's: planned, or a timeout)."""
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
            covered=self._coverage(w),
        )
        w.seq += 1
        self.uncovered_scans += scan.uncovered > 0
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
        limit = now - self.timeout + 1e-9  # a pre-filter; _times_out decides exactly
        due = [w for w in self._windows if w.active and not w.done and w.t_lo < limit]
        if not due:
            return scans
        if self._held:
            self._release()  # the timed-out scan holds them (holding changes no flag)
        for w in due:
            if self._times_out(w, now):
                scans.append(self._emit(w, timed_out=True))
                # Wait for the next crossing of the window's start before collecting.
                w.active, w.done = False, True
        return scans

    def _times_out(self, w: _Window, now: float) -> bool:
        return w.active and not w.done and w.t_lo < math.inf and now - w.t_lo > self.timeout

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
            self.uncovered_scans,
            self.second_stream_packets,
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
            uncovered_scans=self.uncovered_scans,
            second_stream_packets=self.second_stream_packets,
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
