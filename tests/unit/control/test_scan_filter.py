"""Sector slicing and clean-up of robot-frame scans."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.scan_filter import (
    FilterParams,
    ScanFilter,
    extract_points,
    front_cone_angles,
    mad_inliers,
    median,
    running_median,
    side_sector_angles,
    slice_sector,
)

from .synth import make_scan, scan_from_ranges, wall


def test_side_sectors_match_the_report() -> None:
    lo, hi = side_sector_angles("left")
    assert math.degrees(lo) == pytest.approx(-30.0)
    assert math.degrees(hi) == pytest.approx(90.0)
    lo, hi = side_sector_angles("right")
    assert math.degrees(lo) == pytest.approx(-90.0)
    assert math.degrees(hi) == pytest.approx(30.0)
    lo, hi = side_sector_angles("left", 90.0)
    assert math.degrees(lo) == pytest.approx(0.0)
    with pytest.raises(ValueError):
        side_sector_angles("up")  # type: ignore[arg-type]


def test_front_cone_is_centred() -> None:
    lo, hi = front_cone_angles(40.0)
    assert math.degrees(lo) == pytest.approx(-20.0)
    assert math.degrees(hi) == pytest.approx(20.0)


def test_slice_is_independent_of_the_angle_convention() -> None:
    n = 360
    inc = 2 * math.pi / n
    r = np.arange(n, dtype=np.float64) + 1.0
    a = scan_from_ranges(r, angle_min=-math.pi, angle_increment=inc)
    # The same bins, but the scan starts at 0 and runs to 2*pi.
    b = scan_from_ranges(np.roll(r, -180), angle_min=0.0, angle_increment=inc)
    lo, hi = side_sector_angles("right")
    ra, _ = slice_sector(a, lo, hi)
    rb, ab = slice_sector(b, lo, hi)
    assert ra.size == 121  # both edges included at 1 deg bins
    assert sorted(ra) == sorted(rb)
    wrapped = (ab + math.pi) % (2 * math.pi) - math.pi
    assert np.all(wrapped >= lo - 1e-9)
    assert np.all(wrapped <= hi + 1e-9)


def test_invalid_bins_are_dropped_and_counted() -> None:
    scan = make_scan([wall(1.0)], range_min=0.4, range_max=10.0)
    lo, hi = side_sector_angles("left")
    ranges = scan.ranges.copy()
    ang = scan.angles
    idx = np.flatnonzero((ang > math.radians(40)) & (ang < math.radians(80)))[:6]
    ranges[idx] = [np.inf, np.nan, 0.0, -1.0, 0.2, 50.0]
    bad = scan_from_ranges(
        ranges,
        angle_min=scan.angle_min,
        angle_increment=scan.angle_increment,
        range_min=0.4,
        range_max=10.0,
    )
    clean = extract_points(scan, lo, hi, FilterParams(outlier_k=0.0))
    dirty = extract_points(bad, lo, hi, FilterParams(outlier_k=0.0))
    assert dirty.n == clean.n - 6
    assert dirty.n_invalid == clean.n_invalid + 6
    assert np.all(np.isfinite(dirty.x))
    np.testing.assert_allclose(dirty.y, 1.0, atol=1e-9)  # every kept point is on the wall


def test_outlier_spikes_are_removed() -> None:
    scan = make_scan([wall(1.0)], noise=0.005, range_max=30.0)
    lo, hi = side_sector_angles("left")
    ranges = scan.ranges.copy()
    ang = scan.angles
    spikes = np.flatnonzero((ang > math.radians(50)) & (ang < math.radians(85)))[::10]
    ranges[spikes] = 25.0  # a return from far beyond the wall: a hole or garbage
    spiky = scan_from_ranges(
        ranges, angle_min=scan.angle_min, angle_increment=scan.angle_increment, range_max=30.0
    )
    pts = extract_points(spiky, lo, hi, FilterParams(outlier_k=3.0))
    assert pts.n_outliers >= spikes.size
    assert not np.any(pts.ranges > 20.0)
    # The wall itself survives: points near the perpendicular are kept.
    assert np.count_nonzero(np.abs(pts.y - 1.0) < 0.05) > 150
    off = extract_points(spiky, lo, hi, FilterParams(outlier_k=0.0))
    assert np.any(off.ranges > 20.0)
    assert off.n_outliers == 0


def test_mad_floor_keeps_equal_ranges() -> None:
    r = np.full(100, 2.0)
    r[::7] += 1e-4  # below any sensor's noise
    assert np.all(mad_inliers(r, 3.0, 0.02))
    r[3] = 2.5
    keep = mad_inliers(r, 3.0, 0.02)
    assert not keep[3]
    assert np.count_nonzero(keep) == 99


def test_no_estimate_is_counted() -> None:
    f = ScanFilter.for_side("right", FilterParams(min_points=8))
    empty = scan_from_ranges(
        np.full(720, np.inf), angle_min=-math.pi, angle_increment=math.pi / 360
    )
    assert f(empty) is None
    few = empty.ranges.copy()
    few[200:205] = 1.0  # 5 points at -80 deg: fewer than min_points
    assert f(scan_from_ranges(few, angle_min=-math.pi, angle_increment=math.pi / 360)) is None
    good = make_scan([wall(-1.0)])
    pts = f(good)
    assert pts is not None and pts.n >= 8
    assert f.scans == 3
    assert f.no_estimate == 2
    assert f.sector == side_sector_angles("right")


def test_cartesian_conversion() -> None:
    scan = scan_from_ranges([2.0, 2.0, 2.0], angle_min=-math.pi / 2, angle_increment=math.pi / 2)
    pts = extract_points(scan, -math.pi, math.pi, FilterParams(outlier_k=0.0))
    np.testing.assert_allclose(pts.x, [0.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pts.y, [-2.0, 0.0, 2.0], atol=1e-12)


def test_side_filter_drops_the_opposite_wall() -> None:
    # A 2.2 m corridor: the right sector's front wedge (0..+30 deg) sees the left wall.
    scan = make_scan([wall(-1.0), wall(1.2)])
    pts = ScanFilter.for_side("right")(scan)
    assert pts is not None
    assert float(pts.y.max()) <= 0.5
    assert pts.n_outliers > 0
    kept = ScanFilter.for_side("right", FilterParams(opposite_margin=math.inf))(scan)
    assert kept is not None and float(kept.y.max()) > 1.1
    left = ScanFilter.for_side("left")(scan)
    assert left is not None and float(left.y.min()) >= -0.5


def test_a_far_wall_with_more_bins_does_not_make_the_near_wall_outliers() -> None:
    # sharp_left_v0.5_d0.5: the followed wall 0.5 m away ends 1.2 m ahead and the far
    # wall 3.7 m ahead takes most of the sector's bins. Against the sector's median
    # range (the old rule) the near wall was "outliers" and the fit jumped onto the far
    # wall; the running median keeps both walls and drops only spikes.
    segs = [((-1.0, 0.5), (1.2, 0.5)), ((3.7, -0.5), (3.7, 3.0))]
    scan = make_scan(segs, noise=0.005, range_min=0.05)
    lo, hi = side_sector_angles("left")
    ranges = scan.ranges.copy()
    spikes = np.flatnonzero(np.isfinite(ranges) & (scan.angles > lo) & (scan.angles < hi))[::25]
    ranges[spikes] = 25.0
    spiky = scan_from_ranges(
        ranges, angle_min=scan.angle_min, angle_increment=scan.angle_increment, range_max=30.0
    )
    pts = extract_points(spiky, lo, hi, FilterParams(outlier_k=3.0))
    near = np.abs(pts.y - 0.5) < 0.05
    n_near = int(
        np.count_nonzero(
            np.isfinite(scan.ranges)
            & (np.abs(scan.ranges * np.sin(scan.angles) - 0.5) < 0.05)
            & (scan.angles >= lo)
            & (scan.angles <= hi)
        )
    )
    assert np.count_nonzero(near) >= 0.9 * n_near
    assert np.count_nonzero(np.abs(pts.x - 3.7) < 0.05) > 50
    assert not np.any(pts.ranges > 20.0)


@pytest.mark.parametrize("window", [2, 3, 5, 11, 12])
@pytest.mark.parametrize("n", [2, 3, 6, 40, 1000])
def test_running_median_is_numpys_median_of_each_window(window: int, n: int) -> None:
    """The order-statistic running median equals np.median of the same windows, bit for bit."""
    rng = np.random.default_rng(n * 100 + window)
    h = window // 2
    for trial in range(20):
        v = rng.uniform(0.05, 30.0, n)
        v[rng.random(n) < 0.2] = np.inf
        v[rng.random(n) < 0.1] = np.round(v[0], 1)  # ties
        if trial % 5 == 4:
            v[rng.integers(n)] = np.nan
        if trial % 7 == 6:
            v = v.astype(np.float32)
        padded = np.pad(v, h, mode="reflect" if v.size > h else "edge")
        ref = np.median(np.lib.stride_tricks.sliding_window_view(padded, 2 * h + 1), axis=1)
        got = running_median(v, window)
        assert got.dtype == ref.dtype
        np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 100, 101])
def test_median_is_numpys(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(50):
        v = rng.choice(rng.uniform(0.0, 1e-2, 7), n)  # ties
        assert median(v) == float(np.median(v))
    assert math.isnan(median(np.array([1.0, np.nan, 2.0])))
