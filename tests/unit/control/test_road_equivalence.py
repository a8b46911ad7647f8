"""``road``'s vectorised chain stages against the piece-by-piece code they replaced: the
same points, bit for bit, on chains from synthetic scans (walls, gaps, people, noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.road import RoadParams, _hypot_le, _steps, followed_side, free_standing
from control.scan_filter import FilterParams, extract_points, median, running_median

from .synth import Segment, make_scan

BoolArray = np.ndarray
FloatArray = np.ndarray


def reference_steps(
    x: FloatArray, y: FloatArray, r: FloatArray, th: FloatArray, p: RoadParams
) -> BoolArray:
    step = np.hypot(np.diff(x), np.diff(y))
    dth = np.abs(np.diff(th))
    beam = float(np.median(dth)) if dth.size else 0.0
    spacing = np.maximum(r[:-1], r[1:]) * np.minimum(dth, 3.0 * beam)
    out: BoolArray = step > p.jump + 2.0 * spacing
    return out


def reference_free_standing(
    x: FloatArray, y: FloatArray, r: FloatArray, th: FloatArray, p: RoadParams
) -> BoolArray:
    n = x.size
    out = np.zeros(n, dtype=bool)
    if n < 3:
        return out
    jump = reference_steps(x, y, r, th, p)
    cuts = np.flatnonzero(jump)
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts + 1, [n]])
    for a, e in zip(starts, ends, strict=True):
        a, e = int(a), int(e)
        if a == 0 or e == n:
            continue
        if math.hypot(x[e - 1] - x[a], y[e - 1] - y[a]) > p.object_size:
            continue
        if r[a - 1] > r[a] + p.jump and r[e] > r[e - 1] + p.jump:
            out[a:e] = True
    return out


def reference_followed_side(
    x: FloatArray, y: FloatArray, r: FloatArray, th: FloatArray, p: RoadParams
) -> BoolArray:
    n = x.size
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    jump = reference_steps(x, y, r, th, p) if n > 1 else np.zeros(0, dtype=bool)
    on_side = p.sigma * y >= 0.0
    cuts = np.flatnonzero(jump) + 1
    for a, e in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [n]]), strict=True):
        a, e = int(a), int(e)
        side = np.flatnonzero(on_side[a:e])
        if side.size == 0:
            continue
        keep[a:e] = True
        last = a + int(side[-1])
        ax, ay = x[last:e], y[last:e]
        top = np.maximum.accumulate(ax)
        at_top = np.maximum.accumulate(np.where(ax >= top, np.arange(ax.size), 0))
        drop = top - ax
        run = np.abs(ay - ay[at_top])
        back = np.flatnonzero((drop > 0.3) & (drop > run))
        if back.size:
            keep[last + int(back[0]) : e] = False
    return keep


def _world(rng: np.random.Generator) -> list[Segment]:
    """A corridor with doorways and a wall ahead, people-sized boxes, a far wall."""
    left, right = rng.uniform(0.4, 2.5), -rng.uniform(0.4, 2.5)
    segs: list[Segment] = []
    x = -8.0
    while x < 8.0:  # each side's wall in pieces: doorways and recesses between them
        for y in (left, right):
            length = rng.uniform(0.3, 4.0)
            segs.append(((x, y), (x + length, y + rng.normal(0.0, 0.05))))
        x += rng.uniform(0.5, 4.5)
    if rng.random() < 0.6:
        ahead = rng.uniform(1.0, 7.0)
        segs.append(((ahead, right - 1.0), (ahead + rng.normal(0.0, 0.5), left + 1.0)))
    for _ in range(int(rng.integers(0, 4))):  # people, posts
        cx, cy, s = rng.uniform(-2.0, 6.0), rng.uniform(right, left), rng.uniform(0.1, 0.6)
        segs += [((cx - s, cy - s), (cx + s, cy - s)), ((cx - s, cy + s), (cx + s, cy + s))]
    return segs


def _chains(seed: int, count: int) -> list[tuple[FloatArray, ...]]:
    """(x, y, r, th) chains as ``road.boundary`` builds them, both sides."""
    rng = np.random.default_rng(seed)
    fp = FilterParams()
    out = []
    for k in range(count):
        scan = make_scan(_world(rng), noise=float(rng.uniform(0.0, 0.03)), seed=seed * 1000 + k)
        for side in ("left", "right"):
            p = RoadParams(side=side)
            pts = extract_points(scan, -2.2, 2.2, fp)
            order = np.argsort(-p.sigma * pts.angles, kind="stable")
            r, th = running_median(pts.ranges[order], p.smooth_bins), pts.angles[order]
            x, y = r * np.cos(th), r * np.sin(th)
            near = r <= p.view_range
            out.append((x[near], y[near], r[near], th[near], side))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_chain_stages_match_piece_by_piece(seed: int) -> None:
    found = {"steps": 0, "objects": 0, "across": 0}
    for x, y, r, th, side in _chains(seed, 25):
        p = RoadParams(side=side)
        jump = _steps(x, y, r, th, p) if x.size > 1 else np.zeros(0, dtype=bool)
        np.testing.assert_array_equal(jump, reference_steps(x, y, r, th, p))
        loose = free_standing(x, y, r, th, p)
        np.testing.assert_array_equal(loose, reference_free_standing(x, y, r, th, p))
        np.testing.assert_array_equal(free_standing(x, y, r, th, p, jump), loose)
        kept = followed_side(x, y, r, th, p)
        np.testing.assert_array_equal(kept, reference_followed_side(x, y, r, th, p))
        np.testing.assert_array_equal(followed_side(x, y, r, th, p, jump), kept)
        found["steps"] += int(np.count_nonzero(jump))
        found["objects"] += int(np.count_nonzero(loose))
        found["across"] += int(np.count_nonzero(~kept))
    assert all(found.values()), found  # every branch was exercised


def test_hypot_le_is_math_hypot_at_the_limit() -> None:
    # Pairs where numpy's and math's hypot round apart, judged at either value.
    rng = np.random.default_rng(7)
    dx, dy = rng.normal(0.0, 3.0, 200_000), rng.normal(0.0, 3.0, 200_000)
    apart = np.flatnonzero(np.hypot(dx, dy) != np.array(list(map(math.hypot, dx, dy))))
    assert apart.size  # else this platform's hypots agree and there is nothing to judge
    for i in apart[:50].tolist():
        for limit in (math.hypot(dx[i], dy[i]), float(np.hypot(dx[i], dy[i]))):
            got = _hypot_le(dx[i : i + 1], dy[i : i + 1], limit)
            assert bool(got[0]) == (math.hypot(dx[i], dy[i]) <= limit)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 100, 101])
def test_median_is_numpys(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(50):
        v = rng.choice(rng.uniform(0.0, 1e-2, 7), n)  # ties
        assert median(v) == float(np.median(v))
    assert math.isnan(median(np.array([1.0, np.nan, 2.0])))
