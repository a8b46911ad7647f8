"""Sector slicing and clean-up of a robot-frame ``LaserScan``.

The wall follower looks at a sector on the side it follows: ``sector_deg`` (120 by
default) starting at the side's perpendicular and sweeping toward the front, so the
left sector is [-30 deg, +90 deg] and the right one [-90 deg, +30 deg]. The front part
is there on purpose: near a corner the fitted line turns gradually from the side wall
to the front wall, which is how the car takes sharp corners (the lab report, 2.1.1.1).
The safety controller looks at a cone straight ahead (``front_cone_angles``).

Clean-up, in order:

1. Drop bins that are not finite, zero or negative, below ``scan.range_min`` or above
   ``min(scan.range_max, FilterParams.range_cap)``. The cap keeps every later sum of
   squares finite even for a scan whose ``range_max`` is ``inf``; no LIDAR on a car
   returns kilometres.
2. Drop spikes: ranges farther than ``outlier_k * MAD`` from the median of their
   ``mad_window`` neighbouring bins (a running median along the scan), with MAD the
   (unscaled) median of those deviations over the sector, floored at ``mad_floor`` so a
   sector of nearly equal ranges does not reject millimetre noise. ``outlier_k <= 0``
   disables this step (the safety controller's default, because a small near object
   *is* an outlier against the far background it stands in front of).

   Why a running median and not the sector's median range: a wall seen obliquely spans
   a wide band of ranges on its own, and at a corner the sector holds two walls at very
   different ranges. Against the sector's median, whichever wall had fewer bins was
   "outliers": following the inner wall at 0.5 m toward a corner where it ends, the
   far front wall (3.7 m) took the majority 1.5 m before the corner, the global filter
   then dropped 214 of the 294 side-wall points, the fit jumped onto the front wall and
   the car turned into the wall's end (the seed suite's ``sharp_left_v0.5_d0.5``). The
   running median removes what the step is for, isolated returns far from their
   neighbours (holes, garbage, multipath spikes), and keeps every wall.
3. Convert to robot-frame ``x = r cos(theta)``, ``y = r sin(theta)``.
4. A side filter (``ScanFilter.for_side``) also drops points more than
   ``opposite_margin`` across the car's centreline on the side *opposite* the followed
   wall. The report ignores "the data points ... on the opposite side of the car"; its
   120-degree sweep still reaches 30 degrees past straight ahead, and in a corridor that
   wedge sees the opposite wall, a second line parallel to the followed one that drags
   the fit toward the corridor's centre (in the simulated 2.2 m hallway it read the
   distance 0.3 m long whenever the car was parallel, and the car zig-zagged into the
   inner wall of the S bend). A front wall keeps its points up to ``opposite_margin``
   across, so the line still turns into corners.

Fewer than ``min_points`` kept points is "no estimate"; ``ScanFilter`` counts those.
Everything here is O(n) numpy on the bins of one scan.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from control.messages import FloatArray, LaserScan

Side = Literal["left", "right"]
BoolArray = npt.NDArray[np.bool_]

_EMPTY = np.zeros(0, dtype=np.float64)


@dataclass(frozen=True)
class FilterParams:
    """Clean-up settings (``[follower]`` keys ``sector_deg``, ``outlier_k``, ``min_points``)."""

    sector_deg: float = 120.0
    outlier_k: float = 3.0
    min_points: int = 8
    mad_floor: float = 0.02  # m; below this the spread is sensor noise, not structure
    mad_window: int = 11  # bins in the running median (odd); spikes up to half of it go
    range_cap: float = 1000.0  # m; hard upper bound whatever the scan's range_max says
    opposite_margin: float = 0.5  # m; side filters only, see step 4 (inf disables)


def side_sector_angles(side: Side, sector_deg: float = 120.0) -> tuple[float, float]:
    """The follower's sector ``(lo, hi)`` in rad, robot frame, for ``side``.

    The sector starts at the side's perpendicular (+90 deg left, -90 deg right) and is
    ``sector_deg`` wide toward the front: left [90 - w, 90], right [-90, -90 + w].
    """
    w = math.radians(sector_deg)
    if side == "left":
        return (math.pi / 2 - w, math.pi / 2)
    if side == "right":
        return (-math.pi / 2, -math.pi / 2 + w)
    raise ValueError(f"side must be 'left' or 'right', got {side!r}")


def front_cone_angles(cone_deg: float = 40.0) -> tuple[float, float]:
    """The safety cone ``(lo, hi)`` in rad: ``cone_deg`` full width centred straight ahead."""
    half = math.radians(cone_deg) / 2.0
    return (-half, half)


def _wrap(a: FloatArray) -> FloatArray:
    """Angles wrapped to [-pi, pi)."""
    wrapped: FloatArray = (a + np.pi) % (2.0 * np.pi) - np.pi
    return wrapped


@dataclass(frozen=True, eq=False)
class SectorPoints:
    """The kept points of one sector of one scan, robot frame.

    ``n_bins`` bins fell in the sector, ``n_invalid`` of them were dropped as invalid
    (non-finite, zero, out of range) and ``n_outliers`` as outliers; ``ranges``,
    ``angles``, ``x`` and ``y`` hold the rest, in bin order.
    """

    ranges: FloatArray
    angles: FloatArray
    x: FloatArray
    y: FloatArray
    n_bins: int
    n_invalid: int
    n_outliers: int
    stamp: float

    @property
    def n(self) -> int:
        """The number of kept points."""
        return int(self.ranges.size)


def slice_sector(scan: LaserScan, lo: float, hi: float) -> tuple[FloatArray, FloatArray]:
    """The raw ``(ranges, angles)`` of the bins whose centre lies in [lo, hi] (rad).

    The test is on the wrapped angular offset from the sector's centre, so a scan in any
    angular convention (and a sector crossing +-pi) is handled.
    """
    if scan.ranges.size == 0 or hi < lo:
        return _EMPTY, _EMPTY
    mask, angles = _sector_mask(scan, lo, hi)
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    return ranges[mask], angles[mask]


def _sector_mask(scan: LaserScan, lo: float, hi: float) -> tuple[BoolArray, FloatArray]:
    """Which bins' centres lie in [lo, hi] (rad, any convention), and every bin's angle
    (read-only: shared between the scans of one bin layout)."""
    return _bin_layout_mask(
        float(scan.angle_min), float(scan.angle_increment), int(scan.ranges.size), lo, hi
    )


@functools.lru_cache(maxsize=16)
def _bin_layout_mask(
    angle_min: float, angle_increment: float, n: int, lo: float, hi: float
) -> tuple[BoolArray, FloatArray]:
    # Every scan of a sector has the same bins: the mask is computed once per layout.
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) + 1e-9  # inclusive edges despite float round-off
    angles = angle_min + angle_increment * np.arange(n, dtype=np.float64)
    mask: BoolArray = np.abs(_wrap(angles - centre)) <= half
    mask.flags.writeable = False
    angles.flags.writeable = False
    return mask, angles


def uncovered_in(scan: LaserScan, lo: float, hi: float) -> int:
    """How many bins whose centre lies in [lo, hi] (rad) no accepted packet covered.

    Such a bin reads ``inf`` without having been looked at (``LaserScan.covered``); a scan
    without a mask (``covered`` None) is covered everywhere.
    """
    if scan.covered is None or scan.ranges.size == 0 or hi < lo:
        return 0
    mask, _angles = _sector_mask(scan, lo, hi)
    return int(np.count_nonzero(mask & ~scan.covered))


def valid_mask(ranges: FloatArray, range_min: float, range_max: float) -> BoolArray:
    """Bins with a usable return: finite, > 0 and within [range_min, range_max]."""
    with np.errstate(invalid="ignore"):
        m: BoolArray = np.isfinite(ranges) & (ranges > 0.0) & (ranges >= range_min)
        m &= ranges <= range_max
    return m


def running_median(values: FloatArray, window: int) -> FloatArray:
    """The median of each value's ``window`` neighbours (itself in the middle; the ends
    are mirrored)."""
    h = max(int(window) // 2, 0)
    if h == 0 or values.size < 2:
        same: FloatArray = values.copy()
        return same
    if values.size > h:
        # np.pad's "reflect" (the ends mirrored about the first and last value), without
        # its general-purpose overhead: this runs on every sector of every scan.
        padded = np.concatenate((values[h:0:-1], values, values[-2 : -h - 2 : -1]))
    else:
        padded = np.pad(values, h, mode="edge")
    step = padded.strides[0]
    windows = np.lib.stride_tricks.as_strided(
        padded, (values.size, 2 * h + 1), (step, step), writeable=False
    )
    if padded.dtype.kind != "f" or np.isnan(padded).any():
        # np.median's own rules: a NaN in a window gives NaN, integers give floats.
        with_nan: FloatArray = np.median(windows, axis=1)
        return with_nan
    # An odd window's median is its middle order statistic: what np.median computes
    # (the mean of that one value), without its general-purpose overhead.
    med: FloatArray = np.partition(windows, h, axis=1)[:, h]
    return med


def median(values: FloatArray) -> float:
    """``float(np.median(values))`` without its general-purpose overhead (the same value:
    the middle order statistic, or the mean of the two middle ones)."""
    n = values.size
    if n == 0 or np.isnan(values).any():
        return float(np.median(values))  # its own rules: nan, and a warning when empty
    k = n // 2
    if n % 2:
        return float(np.partition(values, k)[k])
    part = np.partition(values, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2.0)


def mad_inliers(ranges: FloatArray, k: float, floor: float, window: int = 11) -> BoolArray:
    """Ranges within ``k * max(MAD, floor)`` of the running median of their ``window``
    neighbours (bin order), MAD the median of those deviations; all True when
    ``k <= 0`` (see the module doc, step 2)."""
    if k <= 0.0 or ranges.size == 0:
        return np.ones(ranges.size, dtype=bool)
    if window <= 1:  # the sector's median range (the original rule)
        dev = np.abs(ranges - median(ranges))
    else:
        dev = np.abs(ranges - running_median(ranges, window))
    mad = max(median(dev), floor)
    keep: BoolArray = dev <= k * mad
    return keep


def extract_points(scan: LaserScan, lo: float, hi: float, params: FilterParams) -> SectorPoints:
    """Slice ``scan`` to [lo, hi], clean it up and convert the kept bins to x, y.

    Pure; never raises on bad data (an all-garbage sector gives zero points).
    """
    ranges, angles = slice_sector(scan, lo, hi)
    n_bins = int(ranges.size)
    rmax = min(float(scan.range_max), params.range_cap)
    rmin = float(scan.range_min) if math.isfinite(scan.range_min) else 0.0
    ok = valid_mask(ranges, rmin, rmax)
    ranges, angles = ranges[ok], angles[ok]
    n_valid = int(ranges.size)
    keep = mad_inliers(ranges, params.outlier_k, params.mad_floor, params.mad_window)
    ranges, angles = ranges[keep], angles[keep]
    return SectorPoints(
        ranges=ranges,
        angles=angles,
        x=ranges * np.cos(angles),
        y=ranges * np.sin(angles),
        n_bins=n_bins,
        n_invalid=n_bins - n_valid,
        n_outliers=n_valid - int(ranges.size),
        stamp=float(scan.stamp),
    )


def drop_opposite(pts: SectorPoints, side: Side, margin: float) -> SectorPoints:
    """``pts`` without the points more than ``margin`` (m) across the centreline from
    ``side`` (counted as outliers)."""
    sign = 1.0 if side == "left" else -1.0
    keep = sign * pts.y >= -margin
    if keep.all():
        return pts
    return SectorPoints(
        ranges=pts.ranges[keep],
        angles=pts.angles[keep],
        x=pts.x[keep],
        y=pts.y[keep],
        n_bins=pts.n_bins,
        n_invalid=pts.n_invalid,
        n_outliers=pts.n_outliers + int(keep.size - np.count_nonzero(keep)),
        stamp=pts.stamp,
    )


class ScanFilter:
    """A configured sector filter that counts what it drops.

    ``__call__`` returns the kept points, or ``None`` ("no estimate") when fewer than
    ``params.min_points`` are left; ``no_estimate`` counts those scans.
    """

    def __init__(
        self, lo: float, hi: float, params: FilterParams | None = None, side: Side | None = None
    ) -> None:
        self.lo = lo
        self.hi = hi
        self.params = params or FilterParams()
        self.side = side  # set: drop points across the centreline (step 4)
        self.scans = 0
        self.no_estimate = 0
        self.invalid_points = 0
        self.outlier_points = 0

    @classmethod
    def for_side(cls, side: Side, params: FilterParams | None = None) -> ScanFilter:
        """The follower's filter for ``side``, sector width from ``params.sector_deg``."""
        p = params or FilterParams()
        lo, hi = side_sector_angles(side, p.sector_deg)
        return cls(lo, hi, p, side)

    @property
    def sector(self) -> tuple[float, float]:
        """``(lo, hi)`` in rad, for registering the sector with the scan assembler."""
        return (self.lo, self.hi)

    def points(self, scan: LaserScan) -> SectorPoints:
        """The kept points however few (counted like ``__call__``)."""
        pts = extract_points(scan, self.lo, self.hi, self.params)
        if self.side is not None and pts.n:
            pts = drop_opposite(pts, self.side, self.params.opposite_margin)
        self.scans += 1
        self.invalid_points += pts.n_invalid
        self.outlier_points += pts.n_outliers
        return pts

    def __call__(self, scan: LaserScan) -> SectorPoints | None:
        pts = self.points(scan)
        if pts.n < max(self.params.min_points, 2):
            self.no_estimate += 1
            return None
        return pts
