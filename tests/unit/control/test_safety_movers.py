"""The movers' culled distance search gives exactly the full distance matrix's answers."""

from __future__ import annotations

import numpy as np
import pytest

from control import safety
from control.messages import FloatArray
from control.safety import (
    STANDING,
    SafetyController,
    SafetyParams,
    _carry,
    _nearest_within,
    _Seen,
    _stamped,
    appeared,
    bumper_x,
)

BoolArray = safety.BoolArray


def _full(
    x: FloatArray, y: FloatArray, movers: FloatArray, radius: float
) -> tuple[BoolArray, np.ndarray]:
    d = np.hypot(x[:, None] - movers[None, :, 0], y[:, None] - movers[None, :, 1])
    k = d.argmin(axis=1)
    return d[np.arange(x.size), k] <= radius, k


def _scene(rng: np.random.Generator, n: int, m: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    # Points and movers in a few blobs (people) over a field, with exact duplicates and
    # points placed exactly ``radius`` from a mover along an axis (the boundary cases).
    centres = rng.uniform(-6.0, 6.0, size=(4, 2))
    pts = centres[rng.integers(0, 4, n)] + rng.normal(0.0, 0.4, size=(n, 2))
    mv = centres[rng.integers(0, 4, m)] + rng.normal(0.0, 0.4, size=(m, 2))
    if m > 1:
        mv[1] = mv[0]
    if n > 2 and m:
        pts[0] = mv[0] + (0.25, 0.0)
        pts[1] = mv[-1] - (0.0, 0.5)
    movers = np.column_stack((mv, rng.uniform(0.0, 2.0, m)))
    return pts[:, 0].copy(), pts[:, 1].copy(), movers


@pytest.mark.parametrize("seed", range(40))
def test_nearest_within_matches_full_matrix(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(0, 300)), int(rng.integers(0, 200))
    x, y, movers = _scene(rng, n, m)
    for radius in (0.25, 0.5):
        hit, nearest = _nearest_within(x, y, movers, radius)
        if n == 0 or m == 0:
            assert not hit.any()
            continue
        want_hit, want_k = _full(x, y, movers, radius)
        np.testing.assert_array_equal(hit, want_hit)
        np.testing.assert_array_equal(nearest[hit], want_k[want_hit])


class _Reference(SafetyController):
    """``_track_motion`` as it was, with the full (points x movers) distance matrices."""

    def _track_motion(  # type: ignore[override]
        self,
        x: FloatArray,
        y: FloatArray,
        compact: BoolArray,
        v: float,
        steering: float,
        stamp: float,
        resolution: float,
    ) -> BoolArray:
        p = self.params
        movers = self._movers
        if movers.size and self._last_motion is not None:
            movers = _carry(movers, v, steering, stamp - self._last_motion, p.wheelbase)
        self._last_motion = stamp
        if movers.size and x.size:
            d = np.hypot(x[:, None] - movers[None, :, 0], y[:, None] - movers[None, :, 1])
            nearest = d.argmin(axis=1)
            near = compact & (d[np.arange(x.size), nearest] <= 0.5 * p.moving_margin)
            follow = np.column_stack((x[near], y[near], movers[nearest[near], 2]))
            movers = np.vstack((movers, follow))
        if v > STANDING:
            self._history.clear()
        else:
            base = next(
                (h for h in reversed(self._history) if stamp - h.stamp >= p.moving_baseline), None
            )
            self._history.append(_Seen.of(x, y, stamp, p))
            while stamp - self._history[0].stamp > 2.0 * p.moving_baseline:
                self._history.popleft()
            if base is not None and x.size:
                new = appeared(x, y, base, 2.0 * resolution, p) & compact
                if np.count_nonzero(new) >= p.moving_min_points:
                    movers = np.vstack((movers, _stamped(x[new], y[new], stamp)))
        movers = movers[stamp - movers[:, 2] <= p.moving_memory]
        if len(movers) > safety.MAX_MOVER_POINTS:
            movers = movers[np.argsort(movers[:, 2])[-safety.MAX_MOVER_POINTS :]]
        self._movers = movers
        if movers.size == 0 or x.size == 0:
            return np.zeros(x.shape, dtype=bool)
        d = np.hypot(x[:, None] - movers[None, :, 0], y[:, None] - movers[None, :, 1])
        out: BoolArray = (d.min(axis=1) <= p.moving_margin) & (x > bumper_x(p))
        return out


@pytest.mark.parametrize("seed", range(8))
def test_track_motion_matches_full_matrices(seed: int) -> None:
    # A person-sized blob drifting across the front while the car drives, then stands:
    # movers are seeded, followed, carried, aged out and capped the same way.
    rng = np.random.default_rng(100 + seed)
    p = SafetyParams()
    new, old = SafetyController(p), _Reference(p)
    flagged = followed = 0
    for k in range(60):
        stamp = 0.05 * k
        v = 0.0 if k >= 30 else 1.0
        cx, cy = 3.0 - 0.02 * k, -1.0 + 0.05 * k
        blob = np.column_stack((rng.normal(cx, 0.15, 60), rng.normal(cy, 0.15, 60)))
        wall = np.column_stack((rng.uniform(-1.0, 8.0, 200), np.full(200, 2.0)))
        pts = np.vstack((blob, wall))
        x, y = pts[:, 0].copy(), pts[:, 1].copy()
        compact = np.zeros(x.size, dtype=bool)
        compact[:60] = True
        if k % 7 == 0:  # a compact object on the path becomes a mover (``_suspect``)
            for sc in (new, old):
                sc._suspect(x, y, compact & (x > 2.0), stamp)
        got = new._track_motion(x, y, compact, v, 0.1, stamp, 0.004)
        want = old._track_motion(x, y, compact, v, 0.1, stamp, 0.004)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(new._movers, old._movers)
        flagged += int(np.count_nonzero(got))
        followed += int(new._movers.shape[0])
    assert flagged and followed  # the case exercises both searches


def reference_compact_objects(
    x: FloatArray, y: FloatArray, filled: BoolArray | None = None
) -> BoolArray:
    """``compact_objects`` as it was: the objects' extents by scattered ``ufunc.at``."""
    n = x.size
    out: BoolArray = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    held = np.zeros(n, dtype=bool) if filled is None else np.asarray(filled, dtype=bool)
    r = np.hypot(x, y)
    step = np.hypot(np.diff(x), np.diff(y))
    cut = step > safety.OBJECT_GAP + safety.OBJECT_GAP_RATE * np.minimum(r[1:], r[:-1])
    cut |= held[1:] != held[:-1]
    label = np.concatenate(([0], np.cumsum(cut)))
    k = int(label[-1]) + 1
    lo_x, hi_x = np.full(k, np.inf), np.full(k, -np.inf)
    lo_y, hi_y = np.full(k, np.inf), np.full(k, -np.inf)
    np.minimum.at(lo_x, label, x)
    np.maximum.at(hi_x, label, x)
    np.minimum.at(lo_y, label, y)
    np.maximum.at(hi_y, label, y)
    size = np.hypot(hi_x - lo_x, hi_y - lo_y)
    small = (size <= safety.COMPACT_SIZE) & (size >= safety.PERSON_SIZE)
    first = np.concatenate(([0], np.flatnonzero(cut) + 1))
    last = np.concatenate((first[1:] - 1, [n - 1]))
    before = np.where(first > 0, r[np.maximum(first - 1, 0)], np.inf)
    after = np.where(last < n - 1, r[np.minimum(last + 1, n - 1)], np.inf)
    free = (before > r[first] + safety.OBJECT_GAP) & (after > r[last] + safety.OBJECT_GAP)
    free &= ~held[first] & ~held[np.maximum(first - 1, 0)] & ~held[np.minimum(last + 1, n - 1)]
    keep: BoolArray = small & free
    measured = ~held
    for j in np.flatnonzero(keep):
        if safety._on_wall_line(x, y, r, int(first[j]), int(last[j]), measured):
            keep[j] = False
    result: BoolArray = keep[label]
    return result


@pytest.mark.parametrize("seed", range(20))
def test_compact_objects_match_scattered_extents(seed: int) -> None:
    # People-sized blobs in front of a wall, some points held from an earlier scan.
    rng = np.random.default_rng(seed)
    found = 0
    for _ in range(20):
        bearing = np.sort(rng.uniform(-1.2, 1.2, int(rng.integers(1, 500))))
        r = np.full(bearing.size, 6.0) + rng.normal(0.0, 0.01, bearing.size)
        for _ in range(int(rng.integers(0, 4))):
            c, half = rng.uniform(-1.0, 1.0), rng.uniform(0.01, 0.15)
            r[np.abs(bearing - c) < half] = rng.uniform(1.0, 4.0)
        x, y = r * np.cos(bearing), r * np.sin(bearing)
        filled = rng.random(bearing.size) < 0.05 if rng.random() < 0.5 else None
        got = safety.compact_objects(x, y, filled)
        np.testing.assert_array_equal(got, reference_compact_objects(x, y, filled))
        found += int(np.count_nonzero(got))
    assert found  # objects were found, not only rejected
