"""``road``'s vectorised chain stages against the piece-by-piece code they replaced: the
same points, bit for bit, on chains from synthetic scans (walls, gaps, people, noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import road
from control.road import Boundary, RoadParams, _hypot_le, _steps, followed_side, free_standing
from control.scan_filter import FilterParams, extract_points, running_median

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


def reference_goal(
    b: Boundary,
    rho: float,
    p: RoadParams,
    beside: tuple[float, float, float, float] | None = None,
    *,
    widest: bool = False,
) -> tuple[float, float] | None:
    """``road.goal`` as it was: both distance matrices over every candidate."""
    sigma = p.sigma
    step = math.radians(p.step_deg)
    k = math.ceil(math.pi / step)
    phi = sigma * (0.5 * math.pi - step * np.arange(k + 1, dtype=np.float64))
    cx, cy = rho * np.cos(phi), rho * np.sin(phi)
    # Only bearings in the sector: the scan's bins beyond it (the parallax margin) are
    # partly empty because the sector closed before the sensor saw them.
    vis = road._visible(b, phi, rho) & (phi >= b.lo) & (phi <= b.hi)
    if beside is not None:
        # Never behind the wall seen beside the car (``nx, ny, c`` up to ``x_max`` ahead):
        # a stretch of it the scan missed (lost packets, returns nearer than the sensor's
        # minimum range) is not a way through.
        nx, ny, c, x_max = beside
        vis &= ~((cx <= x_max) & (nx * cx + ny * cy > c))
    # Only points in the annulus within the clearances of the circle can be too near.
    reach = max(p.distance, p.clearance)
    rf = np.hypot(b.x, b.y)
    nf = np.abs(rf - rho) < reach
    ra = np.hypot(b.ax, b.ay)
    na = np.abs(ra - rho) < p.clearance
    cf = road._min_distance(cx, cy, b.x[nf], b.y[nf])
    ca = road._min_distance(cx, cy, b.ax[na], b.ay[na])
    room = vis & (ca >= p.clearance)
    ok = room & (cf >= p.distance)
    first = np.flatnonzero(ok)
    if first.size == 0:
        if not widest or not room.any():
            return None
        # Nowhere on the circle is ``distance`` from the followed boundary (a space
        # narrower than that): the middle of the free space, the point farthest from
        # every return.
        best = int(np.argmax(np.where(room, ca, -np.inf)))
        return rho * math.cos(phi[best]), rho * math.sin(phi[best])
    i = int(first[0])
    if i == 0:
        # The circle starts on the car's side of the path (headed toward the followed
        # wall, the circle's abeam point is short of the path). Where the sweep then
        # crosses the followed boundary's zone and comes out of it again, the circle
        # crossed the path twice: the first crossing is behind along the path (steering
        # for it turns the car across the path at full lock), the second is the way on.
        # With no such crossing (round the end of a wall) the free start stands.
        zone = room & (cf < p.distance)
        past = np.flatnonzero(zone)
        if past.size:
            later = first[first > past[0]]
            if later.size:
                i = int(later[0])
    a = phi[i]
    if i > 0 and vis[i - 1] and ca[i - 1] >= p.clearance and math.isfinite(cf[i]):
        c0, c1 = float(cf[i - 1]), float(cf[i])
        if c1 > c0:
            t = (p.distance - c0) / (c1 - c0)
            a = phi[i - 1] + min(max(t, 0.0), 1.0) * (phi[i] - phi[i - 1])
    return rho * math.cos(a), rho * math.sin(a)


def _boundaries(seed: int, count: int) -> list[tuple[Boundary, RoadParams]]:
    rng = np.random.default_rng(seed)
    fp = FilterParams()
    out = []
    for k in range(count):
        scan = make_scan(_world(rng), noise=float(rng.uniform(0.0, 0.03)), seed=seed * 1000 + k)
        for side in ("left", "right"):
            p = RoadParams(side=side, distance=float(rng.choice([0.5, 1.0])))
            lo, hi = (-2.36, 1.05) if side == "right" else (-1.05, 2.36)
            out.append((road.boundary(scan, lo, hi, p, fp), p))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_goal_matches_every_candidate_version(seed: int) -> None:
    found = missed = 0
    for b, p in _boundaries(seed, 15):
        for rho in (0.75, 1.5, 2.25, 3.0):
            for beside in (None, (0.0, -p.sigma, 0.8, 0.5)):
                for widest in (False, True):
                    want = reference_goal(b, rho, p, beside, widest=widest)
                    assert road.goal(b, rho, p, beside, widest=widest) == want
                    found += want is not None
                    missed += want is None
    assert found and missed  # both outcomes were exercised
