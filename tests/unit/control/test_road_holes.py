"""``road.close_holes`` (every bridged run's bins in one pass) against the run-by-run
reference it replaced: the same ranges, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.road import close_holes

FloatArray = np.ndarray


def reference_close_holes(
    angles: FloatArray, ranges: FloatArray, bridge_length: float
) -> FloatArray:
    """The former implementation: one run of missing bins at a time."""
    miss = ~np.isfinite(ranges)
    if not miss.any() or miss.all():
        return ranges
    out: FloatArray = ranges.copy()
    edges = np.diff(miss.astype(np.int8))
    starts = np.flatnonzero(edges == 1) + 1
    ends = np.flatnonzero(edges == -1) + 1
    for a in starts:
        later = ends[ends > a]
        if later.size == 0:
            break
        e = int(later[0])
        i, j = int(a) - 1, e
        xi, yi = ranges[i] * math.cos(angles[i]), ranges[i] * math.sin(angles[i])
        xj, yj = ranges[j] * math.cos(angles[j]), ranges[j] * math.sin(angles[j])
        if math.hypot(xj - xi, yj - yi) > bridge_length:
            continue
        th = angles[i + 1 : j]
        ex, ey = xj - xi, yj - yi
        den = np.cos(th) * ey - np.sin(th) * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (xi * ey - yi * ex) / den
        out[i + 1 : j] = np.where(np.isfinite(t) & (t > 0.0), t, np.minimum(ranges[i], ranges[j]))
    return out


@pytest.mark.parametrize("seed", range(8))
def test_same_ranges_as_run_by_run(seed: int) -> None:
    rng = np.random.default_rng(seed)
    bridged = 0
    for trial in range(300):
        wide = trial % 4 == 1  # few bins far apart, near: rays that miss the chord
        n = int(rng.integers(2, 12)) if wide else int(rng.integers(1, 1500))
        lo = rng.uniform(-3.1, 0.0)
        angles = np.linspace(lo, lo + rng.uniform(0.1, 4.5), n)
        ranges = rng.uniform(0.05, 1.5 if wide else 30.0, n)
        ranges[rng.random(n) < rng.uniform(0.0, 0.7)] = np.inf
        if trial % 3 == 0:
            ranges[rng.random(n) < 0.05] = np.nan
        bridge = float(rng.uniform(0.05, 3.0))
        want = reference_close_holes(angles, ranges, bridge)
        got = close_holes(angles, ranges, bridge)
        np.testing.assert_array_equal(got, want)
        bridged += int(np.count_nonzero(np.isfinite(got) & ~np.isfinite(ranges)))
    assert bridged > 0  # holes were filled, not only left as they were


def test_a_ray_that_misses_the_chord_takes_the_nearer_return() -> None:
    # The bins at 0 and 4 rad are returns; the ray at 2 rad points away from their chord.
    angles = np.array([0.0, 2.0, 4.0])
    ranges = np.array([0.5, np.inf, 0.8])
    want = reference_close_holes(angles, ranges, 3.0)
    assert want[1] == 0.5
    np.testing.assert_array_equal(close_holes(angles, ranges, 3.0), want)
