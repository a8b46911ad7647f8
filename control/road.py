"""The road as the follower sees it: the followed boundary and the offset path through free space.

The follower does not model corners case by case. It asks one geometric question of the
scan, at any look-ahead radius ``rho``:

    Going round the circle of radius ``rho`` about the car (the rear axle) from the
    followed side toward the other, where is the first point that is visible, at least
    ``distance`` from the followed boundary and at least ``clearance`` from every return?

That point (the *goal*) lies on the path offset ``distance`` from the followed boundary,
``rho`` ahead, whatever the boundary's shape: a straight wall (the goal is on the offset
line), an inside corner (the wall ahead pushes the goal round toward the open side, so the
turn starts about ``rho`` early), an outside corner or a T-junction (past the wall's end
the circle is free on the followed side, so the goal swings round the end at
``distance``: the car follows the wall round, on its side), a curve, a race track.

The followed boundary (:class:`Boundary`)
-----------------------------------------
The returns of the side sector, in sweep order from behind the followed side toward the
front, after the scan clean-up of ``control.scan_filter`` (invalid bins and range spikes
dropped; ``inf`` and missing bins are *no return*: they never become a wall and a goal may
lie along them), less:

- the pieces of the chain (between steps) wholly across the car's centreline: in a
  narrow corridor the opposite wall is never part of the followed boundary, however near
  (it still counts for ``clearance``, as every return does), while a wall ahead joined to
  the followed one (an inside corner) is, however far across it runs;
- the points beyond ``view_range`` (the farthest radius asked about, plus ``distance``,
  is all the goal can be near);
- past the wall beside the car (the one followed a scan ago while it is still beside: the
  route chosen is kept; the wall level with the car instead, where it is a route the car
  can drive: ``beside_pieces``), what is seen beyond its end (``followed_pieces``): after
  a step deeper than ``bridge_depth``, or where the wall leaves the view, the chain is the
  far wall of the way on (round a corner, across a T-junction), which only counts for
  ``clearance``.

Free-standing objects, pieces of the chain at most ``object_size`` across and nearer than
the chain on both sides of them (a person, a post, a bottle), are not road at all: neither
followed nor kept ``clearance`` from, and their bins are no return for the visibility test
(the wall behind them is bridged like a hole). The road is the walls'; what stands in the
lane is the safety controller's to judge, which stops or slows the car for it.

**Gaps are bridged** when they are a recess, a doorway or a hole in a wall rather than a
way on: where the chain of points steps away (a discontinuity), the wall's local direction
at the jamb is extended; if the chain comes back onto that line within ``bridge_length``
of the jamb and everything in between lies behind the line by at most ``bridge_depth``,
the gap is closed with points along the chord. A side corridor (mouth wider than
``bridge_length``), the end of the wall (nothing comes back) and the far wall past a
T-junction (deeper than ``bridge_depth``) are not bridged. The same test runs from the
other jamb, so a recess the car is passing is bridged from behind too. A hole (bins with
no return) between two points of the same wall is a gap like any other.

The cost is a few O(n) passes over the sector and one (candidates x points) distance
matrix per radius asked about.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from control.messages import FloatArray, LaserScan
from control.scan_filter import (
    BoolArray,
    FilterParams,
    Side,
    extract_points,
    median,
    running_median,
)
from control.wall_fit import WallLine

_EMPTY = np.zeros(0, dtype=np.float64)
_EMPTY_MASK = np.zeros(0, dtype=bool)


@dataclass(frozen=True)
class RoadParams:
    """The geometry's settings (``[follower]`` keys where named so)."""

    side: Side = "right"
    distance: float = 1.0  # m; the offset of the path from the followed boundary
    clearance: float = 0.3  # m; the path keeps this far from every return (half width + margin)
    bridge_length: float = 1.5  # m; the longest gap closed (a doorway)
    bridge_depth: float = 0.5  # m; the deepest gap closed (a recess)
    view_range: float = 5.0  # m; returns farther than this are not part of the boundary
    step_deg: float = 1.0  # angular step of the candidate goals on each circle
    smooth_bins: int = 5  # running median of the ranges along the chain (noise)
    jump: float = 0.12  # m; consecutive points farther apart than this (+ beam spacing) step
    bridge_tolerance: float = 0.08  # m; how near the wall line the chain must come back
    spacing: float = 0.03  # m; the boundary is thinned to points this far apart
    object_size: float = 0.6  # m; a free-standing piece up to this wide is an obstacle
    beside_back: float = 1.5  # m; the wall beside the car: points from this far behind ...
    beside_ahead: float = 0.5  # m; ... to this far ahead of the rear axle
    route_tolerance: float = 0.3  # m; a piece this near the wall followed a scan ago is it
    # The wall beside: the car heads at most ``beside_deg`` away from it and at most
    # ``toward_deg`` at it (the steepest approach, 60 deg, and a margin).
    beside_deg: float = 60.0
    toward_deg: float = 75.0

    @property
    def sigma(self) -> float:
        """+1 for the left side, -1 for the right."""
        return 1.0 if self.side == "left" else -1.0


@dataclass(frozen=True, eq=False)
class Boundary:
    """What one scan says about the road.

    ``x, y``: the followed boundary (robot frame, sweep order, gaps bridged); ``ax, ay``:
    every kept return of the sector but free-standing objects' (for ``clearance``);
    ``angles, ranges``: the sector's bins (``inf`` for no return, and for objects) for the
    visibility test; ``bridged``: gaps closed; ``beside``: which of ``x, y`` are the wall
    beside the car (``followed_pieces``).
    """

    x: FloatArray
    y: FloatArray
    ax: FloatArray
    ay: FloatArray
    angles: FloatArray
    ranges: FloatArray
    bridged: int
    stamp: float
    lo: float = -math.pi  # the sector the boundary comes from (rad): goals lie within it
    hi: float = math.pi
    #: Over ``x, y``: the points the wall beside's line is fitted to, where it was chosen
    #: as the wall the car is level with (``beside_pieces``); ``None``: the car frame's
    #: window (and a boundary built by hand).
    beside: BoolArray | None = None

    @property
    def n(self) -> int:
        """The number of boundary points."""
        return int(self.x.size)


def _chord(
    ax: float, ay: float, bx: float, by: float, spacing: float
) -> tuple[FloatArray, FloatArray]:
    n = max(int(math.hypot(bx - ax, by - ay) / spacing), 1)
    t = np.arange(1, n, dtype=np.float64) / n
    return ax + t * (bx - ax), ay + t * (by - ay)


# numpy's hypot and math.hypot may round one ulp apart; a comparison this near its limit
# is judged with math.hypot, so that the result is the scalar code's exactly.
_HYPOT_EDGE = 1e-12


def _hypot_le(dx: FloatArray, dy: FloatArray, limit: float) -> BoolArray:
    """``math.hypot(dx[i], dy[i]) <= limit`` for every ``i``."""
    d = np.hypot(dx, dy)
    out: BoolArray = d <= limit
    edge = np.flatnonzero(np.abs(d - limit) <= _HYPOT_EDGE * max(abs(limit), 1.0))
    for i in edge.tolist():
        out[i] = math.hypot(float(dx[i]), float(dy[i])) <= limit
    return out


def _tangent_start(
    x: FloatArray | list[float],
    y: FloatArray | list[float],
    k: int,
    back: float,
    jump: BoolArray | list[bool],
) -> int:
    """The index ``a <= k`` about ``back`` m of continuous chain before ``k`` (``k`` if none).

    Lists give the same index as arrays, faster (Python floats, not numpy scalars)."""
    a = k
    run = 0.0
    while a > 0 and not jump[a - 1] and run < back:
        run += math.hypot(x[a] - x[a - 1], y[a] - y[a - 1])
        a -= 1
    return a


def _bridge_forward(
    x: FloatArray, y: FloatArray, jump: BoolArray, p: RoadParams
) -> list[tuple[int, int]]:
    """Gaps ``(k, j)`` to close, found from the jamb before each step in chain order."""
    out: list[tuple[int, int]] = []
    done = -1  # the chain up to here is already bridged
    xl, yl, jl = x.tolist(), y.tolist(), jump.tolist()
    for k in np.flatnonzero(jump).tolist():
        if k < done:
            continue
        a = _tangent_start(xl, yl, k, 0.3, jl)
        tx, ty = xl[k] - xl[a], yl[k] - yl[a]
        norm = math.hypot(tx, ty)
        if norm < 0.05:
            continue
        tx, ty = tx / norm, ty / norm
        # The line's normal pointing away from the car (behind the wall is positive depth).
        nx, ny = -ty, tx
        if nx * x[k] + ny * y[k] < 0.0:
            nx, ny = -nx, -ny
        rx, ry = x[k + 1 :] - x[k], y[k + 1 :] - y[k]
        along = rx * tx + ry * ty
        depth = rx * nx + ry * ny
        # The jamb points found lie up to a beam spacing inside the true corners.
        reach = np.hypot(rx, ry) <= p.bridge_length + 2.0 * p.bridge_tolerance
        back_on = reach & (np.abs(depth) <= p.bridge_tolerance) & (along > 0.0)
        hits = np.flatnonzero(back_on)
        if hits.size == 0:
            continue
        # The chain reaches the line along the far jamb's face: take the point nearest
        # the line among those within 0.3 m of the first one (the jamb's corner).
        j0 = int(hits[0])
        close = hits[np.hypot(rx[hits] - rx[j0], ry[hits] - ry[j0]) <= 0.3]
        j_rel = int(close[np.argmin(np.abs(depth[close]))])
        between = depth[:j_rel]
        if between.size and (
            float(between.min()) < -p.bridge_tolerance
            or float(between.max()) > p.bridge_depth + p.bridge_tolerance
        ):
            continue
        j = k + 1 + j_rel
        out.append((k, j))
        done = j
    return out


def _steps(x: FloatArray, y: FloatArray, r: FloatArray, th: FloatArray, p: RoadParams) -> BoolArray:
    """``jump[k]``: the chain steps between points ``k`` and ``k + 1`` (farther apart than
    ``jump`` plus twice the beams' spacing there)."""
    step = np.hypot(np.diff(x), np.diff(y))
    dth = np.abs(np.diff(th))
    # Beams apart where points were left out (no return, out of view) are a step too.
    beam = median(dth) if dth.size else 0.0
    spacing = np.maximum(r[:-1], r[1:]) * np.minimum(dth, 3.0 * beam)
    jump: BoolArray = step > p.jump + 2.0 * spacing
    return jump


def followed_side(
    x: FloatArray,
    y: FloatArray,
    r: FloatArray,
    th: FloatArray,
    p: RoadParams,
    jump: BoolArray | None = None,
) -> BoolArray:
    """The points of the chain's pieces (between steps) that reach the followed side of the
    car's centreline: the followed wall, and a wall ahead joined to it (an inside corner)
    however far across it runs, up to where the piece turns back toward the car. A piece
    wholly across the centreline (the opposite wall of a corridor, however near), or the
    part of one that comes back toward the car across it, is not followed. ``jump``:
    ``_steps`` of the chain, when the caller has it."""
    n = x.size
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    if jump is None:
        jump = _steps(x, y, r, th, p) if n > 1 else np.zeros(0, dtype=bool)
    on_side = p.sigma * y >= 0.0
    cuts = np.flatnonzero(jump) + 1
    starts = np.concatenate([[0], cuts])
    # Each piece's last point on the followed side (-1: none, wholly across the
    # centreline: the opposite wall).
    lasts = np.maximum.reduceat(np.where(on_side, np.arange(n), -1), starts)
    ends = np.concatenate([cuts, [n]])
    for a, e, last in zip(starts.tolist(), ends.tolist(), lasts.tolist(), strict=True):
        if last < 0:
            continue
        keep[a:e] = True
        # Past the last point on the followed side the piece runs across the front; where
        # it comes back toward the car (an opposite wall joined to the wall ahead at a
        # far corner) it is the opposite side's wall again.
        ax, ay = x[last:e], y[last:e]
        top = np.maximum.accumulate(ax)
        at_top = np.maximum.accumulate(np.where(ax >= top, np.arange(ax.size), 0))
        drop = top - ax  # how far the chain has come back toward the car ...
        run = np.abs(ay - ay[at_top])  # ... against how far it went sideways since
        back = np.flatnonzero((drop > 0.3) & (drop > run))
        if back.size:
            keep[last + int(back[0]) : e] = False
    return keep


def free_standing(
    x: FloatArray,
    y: FloatArray,
    r: FloatArray,
    th: FloatArray,
    p: RoadParams,
    jump: BoolArray | None = None,
) -> BoolArray:
    """The points of pieces of the chain that stand free in front of what is behind them:
    shorter than ``object_size`` and nearer than the chain on both sides (a person, a post,
    a bin). They are obstacles, not the wall to follow. ``jump``: ``_steps`` of the chain,
    when the caller has it."""
    n = x.size
    out = np.zeros(n, dtype=bool)
    if n < 3:
        return out
    if jump is None:
        jump = _steps(x, y, r, th, p)
    cuts = np.flatnonzero(jump)
    if cuts.size < 2:
        return out  # every piece is at the chain's end: it may be the wall itself
    # The pieces between the chain's ends: [a, e) each, all judged at once.
    a, e = cuts[:-1] + 1, cuts[1:] + 1
    small = _hypot_le(x[e - 1] - x[a], y[e - 1] - y[a], p.object_size)
    free = small & (r[a - 1] > r[a] + p.jump) & (r[e] > r[e - 1] + p.jump)
    piece = np.concatenate([[0], np.cumsum(jump)])
    chosen: BoolArray = np.concatenate([[False], free, [False]])
    loose: BoolArray = chosen[piece]
    return loose


def _bridge(
    x: FloatArray,
    y: FloatArray,
    r: FloatArray,
    th: FloatArray,
    p: RoadParams,
    jump: BoolArray | None = None,
) -> tuple[FloatArray, FloatArray, BoolArray, int]:
    """The chain with its gaps closed, in chain order, and ``cut[i]``: a step (not bridged)
    follows point ``i`` of it. ``jump``: ``_steps`` of the chain, when the caller has it."""
    n = x.size
    if n < 2:
        return x, y, np.zeros(n, dtype=bool), 0
    if jump is None:
        jump = _steps(x, y, r, th, p)
    cut = np.concatenate([jump, [False]])
    if n < 3 or not np.any(jump):
        return x, y, cut, 0
    gaps = _bridge_forward(x, y, jump, p)
    # The same from the other jamb: run on the reversed chain, map the indices back.
    rev = _bridge_forward(x[::-1].copy(), y[::-1].copy(), jump[::-1].copy(), p)
    gaps += [(n - 1 - j, n - 1 - k) for k, j in rev]
    if not gaps:
        return x, y, cut, 0
    # Gaps that overlap one taken already are left out: the chain stays in order.
    taken: list[tuple[int, int]] = []
    for k, j in sorted(gaps):
        if not taken or k >= taken[-1][1]:
            taken.append((k, j))
    parts_x: list[FloatArray] = []
    parts_y: list[FloatArray] = []
    parts_c: list[BoolArray] = []
    start = 0
    for k, j in taken:
        parts_x.append(x[start : k + 1])
        parts_y.append(y[start : k + 1])
        c = cut[start : k + 1].copy()
        c[-1] = False  # the chord follows point k
        parts_c.append(c)
        cx, cy = _chord(float(x[k]), float(y[k]), float(x[j]), float(y[j]), 0.05)
        parts_x.append(cx)
        parts_y.append(cy)
        parts_c.append(np.zeros(cx.size, dtype=bool))
        start = j
    parts_x.append(x[start:])
    parts_y.append(y[start:])
    parts_c.append(cut[start:])
    return (
        np.concatenate(parts_x),
        np.concatenate(parts_y),
        np.concatenate(parts_c),
        len(taken),
    )


LEVEL_SPAN = 0.15  # m; the wall's direction at a point: the chord this far either side


def level_with(
    x: FloatArray,
    y: FloatArray,
    piece: np.ndarray,
    sigma: float,
    back: float,
    ahead: float,
    away_deg: float,
    toward_deg: float,
) -> tuple[BoolArray, FloatArray]:
    """The chain's points the car is level with, measured along the wall: on the followed
    side of the car, and from ``back`` behind to ``ahead`` ahead of the foot of the
    perpendicular from the rear axle to the wall's direction there.

    The wall's direction at a point is its piece's chord ``LEVEL_SPAN`` either side,
    pointed the way the car drives it (the wall on the followed side). Parallel to a
    straight wall this is the car frame's window ``-back <= x <= ahead``; headed at or
    away from a wall it is still the part of that wall level with the car, whatever the
    heading (the wall beside is chosen from where the car is, not where it points), as
    long as the car heads at most ``away_deg`` away from the wall there and ``toward_deg``
    at it. Also returns each point's distance from the car to the wall's direction there.
    """
    n = x.size
    if n == 0:
        return np.zeros(0, dtype=bool), np.zeros(0, dtype=np.float64)
    run = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    idx = np.arange(n)
    first = np.searchsorted(piece, piece, side="left")
    last = np.searchsorted(piece, piece, side="right") - 1
    a = np.maximum(np.searchsorted(run, run - LEVEL_SPAN, side="left"), first)
    b = np.minimum(np.searchsorted(run, run + LEVEL_SPAN, side="right") - 1, last)
    a = np.where(a > idx, idx, a)
    b = np.where(b < idx, idx, b)
    ux, uy = x[b] - x[a], y[b] - y[a]
    norm = np.hypot(ux, uy)
    flat = norm < 0.02  # a lone point: the car frame's direction
    ux = np.where(flat, 1.0, ux / np.where(flat, 1.0, norm))
    uy = np.where(flat, 0.0, uy / np.where(flat, 1.0, norm))
    # The way the car drives the wall: the wall on the followed side of that direction.
    flip = sigma * (ux * y - uy * x) < 0.0
    ux, uy = np.where(flip, -ux, ux), np.where(flip, -uy, uy)
    along = ux * x + uy * y
    # Headed away from a wall by more than ``away_deg`` the car leaves it behind; headed
    # at one by more than ``toward_deg`` it is a wall ahead, to turn onto: neither is the
    # wall beside.
    heading = sigma * np.arctan2(uy, ux)  # > 0: away from the wall
    runs = (heading <= math.radians(away_deg)) & (heading >= -math.radians(toward_deg))
    out = (along >= -back) & (along <= ahead) & (sigma * y > 0.05) & runs
    return out, np.abs(ux * y - uy * x)


Route = tuple[float, float, float]
"""The wall followed a scan ago, moved into this scan's frame: ``nx x + ny y = c``."""


def followed_pieces(
    x: FloatArray, y: FloatArray, cut: BoolArray, p: RoadParams, route: Route | None = None
) -> BoolArray:
    """The points of the (bridged) chain that belong to the followed wall.

    The wall beside the car is the piece (between steps) holding most of the points from
    ``beside_back`` behind to ``beside_ahead`` ahead of the car on the followed side; with
    ``route`` (the wall followed a scan ago), the piece holding most of those points within
    ``route_tolerance`` of it, while one holds any: the route chosen stays chosen (between
    two walls equally near, the one already followed) until that wall leaves the window. The
    pieces before it (behind) stay. After it the chain stays followed across a step to a
    wall set back by at most ``bridge_depth`` from the jamb's line (or jutting toward the
    car), and ends at the first step deeper than that, or where the wall left the view:
    what is seen past the end of the followed wall (the far wall round a corner or across
    a T-junction) is the opposite wall of the way on, which only counts for
    ``clearance``. Without a wall beside the car every piece is followed.

    (``beside_pieces`` also weighs the wall the car is level with; this is its car-frame
    rule alone.)
    """
    return beside_pieces(x, y, cut, p, route)[0]


Drivable = Callable[[float, float, float, float], bool]
"""Whether the car can take a candidate wall as its route: ``drivable(nx, ny, c, extent)``
for the wall's line ``nx x + ny y = c`` (robot frame, ``c > 0``, the normal toward the
wall) that runs on (within ``ON_PIECE`` of its line) ``extent`` m ahead of the foot of the
perpendicular from the rear axle. The follower owns the car's model (``follower.drivable``)."""

ON_PIECE = 0.15  # m; a piece's point this near the piece's line is on it (roughness, fit)


def piece_line(
    x: FloatArray, y: FloatArray, fit: BoolArray, piece: BoolArray, sigma: float
) -> tuple[float, float, float, float] | None:
    """The line through the points ``fit`` (total least squares) as ``(nx, ny, c, extent)``
    (``Drivable``'s arguments): ``extent`` how far ahead of the car's foot on it, the way
    the car drives it (the wall on the followed side), the points ``piece`` stay on it.
    ``None`` for fewer than 3 points or a line through the car."""
    if int(np.count_nonzero(fit)) < 3:
        return None
    px, py = x[fit], y[fit]
    mx, my = float(px.mean()), float(py.mean())
    dx, dy = px - mx, py - my
    sxx, syy, sxy = float(dx @ dx), float(dy @ dy), float(dx @ dy)
    phi = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # the principal direction
    nx, ny = -math.sin(phi), math.cos(phi)
    c = nx * mx + ny * my
    if c < 0.0:
        nx, ny, c = -nx, -ny, -c
    if c < 1e-3:
        return None
    tx, ty = sigma * ny, -sigma * nx  # along the wall, the wall on the followed side
    on = piece & (np.abs(nx * x + ny * y - c) <= ON_PIECE)
    extent = float((tx * x[on] + ty * y[on]).max()) if bool(np.any(on)) else -math.inf
    return nx, ny, c, extent


def beside_pieces(
    x: FloatArray,
    y: FloatArray,
    cut: BoolArray,
    p: RoadParams,
    route: Route | None = None,
    drivable: Drivable | None = None,
    level_route: bool = False,
) -> tuple[BoolArray, BoolArray | None]:
    """``followed_pieces``, choosing the wall beside by whether the car can drive it, and
    the points the wall beside's line is to be fitted to (``None``: the car frame's
    window, ``-beside_back <= x <= beside_ahead`` on the followed side).

    Two walls can claim to be beside the car: the piece holding most of the car frame's
    window (``followed_pieces``' rule), and the piece holding most of the points the car
    is level with measured along the wall (``level_with``; headed at a wall, its nearest
    point can lie ahead of the window while the window holds only a wall behind). The
    route already followed is kept: by the window's rule, or (``level_route``: it was
    chosen as the wall level with the car) while the level points hold it. Otherwise the
    level-with wall is taken when it differs and ``drivable`` says the car can take it
    and the window's cannot, or both can and it is the nearer (a short block face whose
    offset path does not fit the car's turns is not a route; a long face is). Without
    ``drivable`` the window's rule alone.
    """
    n = x.size
    keep = np.ones(n, dtype=bool)
    if n == 0:
        return keep, None
    piece = np.concatenate([[0], np.cumsum(cut[:-1])]) if n > 1 else np.zeros(1, dtype=np.int64)
    pieces = int(piece[-1]) + 1
    window = (x >= -p.beside_back) & (x <= p.beside_ahead) & (p.sigma * y > 0.05)
    counts = np.bincount(piece[window], minlength=pieces)
    beside = int(np.argmax(counts)) if int(counts.max()) >= 3 else None
    level: BoolArray | None = None
    lv, across = _EMPTY_MASK, _EMPTY
    if drivable is not None:
        lv, across = level_with(
            x, y, piece, p.sigma, p.beside_back, p.beside_ahead, p.beside_deg, p.toward_deg
        )
    chosen: int | None = None  # the wall level with the car, taken as the route
    held = False
    if route is not None:
        nx, ny, c = route
        near_route = np.abs(nx * x + ny * y - c) <= p.route_tolerance
        # The route is held by the rule that chose it: its line runs on past its piece,
        # where it can cross another wall (a corner) in the other rule's points.
        pts = lv if (level_route and drivable is not None) else window
        still = np.bincount(piece[pts & near_route], minlength=pieces)
        if int(still.max()) >= 3:
            held = True
            if pts is window:
                beside = int(np.argmax(still))
            else:
                chosen = int(np.argmax(still))
    if drivable is not None and not held:
        lcounts = np.bincount(piece[lv], minlength=pieces)
        cand = int(np.argmax(lcounts)) if int(lcounts.max()) >= 3 else None
        if cand is not None and cand != beside:
            mine = _nearest(lv & (piece == cand), across, p)
            ln = piece_line(x, y, mine, piece == cand, p.sigma)
            if ln is not None and drivable(*ln):
                wn = None
                if beside is not None:
                    wn = piece_line(x, y, window & (piece == beside), piece == beside, p.sigma)
                if wn is None or not drivable(*wn) or ln[2] < wn[2]:
                    chosen = cand
    if chosen is not None:
        beside = chosen
        level = _nearest(lv & (piece == chosen), across, p)
    if beside is None or not np.any(cut):
        return keep, level
    for i in (int(k) for k in np.flatnonzero(cut[:-1])):
        if piece[i] < beside:
            continue
        if math.hypot(x[i], y[i]) < p.view_range - 0.2:
            a = _tangent_start(x, y, i, 0.3, cut[:-1])
            tx, ty = x[i] - x[a], y[i] - y[a]
            norm = math.hypot(tx, ty)
            if norm >= 0.05:
                # The jamb's normal pointing away from the car: behind the wall is depth.
                nx, ny = -ty / norm, tx / norm
                if nx * x[i] + ny * y[i] < 0.0:
                    nx, ny = -nx, -ny
                depth = nx * (x[i + 1] - x[i]) + ny * (y[i + 1] - y[i])
                if depth <= p.bridge_depth:
                    continue  # the same wall, set back (or jutting out)
        keep[i + 1 :] = False
        break
    return keep, level


def _nearest(level: BoolArray, across: FloatArray, p: RoadParams) -> BoolArray:
    """Of the points ``level`` with the car, the nearest wall's (``across``: the car's
    distance to the wall's direction at each): a wall ahead joined to the wall beside can
    be level with the car too, farther off."""
    if not np.any(level):
        return level
    out: BoolArray = level & (across <= float(across[level].min()) + p.route_tolerance)
    return out


def boundary(
    scan: LaserScan,
    lo: float,
    hi: float,
    p: RoadParams,
    fp: FilterParams,
    route: Route | None = None,
    drivable: Drivable | None = None,
    level_route: bool = False,
) -> Boundary:
    """The followed boundary and the sector's returns of ``scan`` (module doc); ``route``:
    the wall followed a scan ago, in this scan's frame, ``drivable`` and ``level_route``
    the choice of the wall beside (``beside_pieces``)."""
    pts = extract_points(scan, lo, hi, fp)
    sigma = p.sigma
    # Sweep order: from behind the followed side toward the front and the other side.
    order = np.argsort(-sigma * pts.angles, kind="stable")
    r, th = pts.ranges[order], pts.angles[order]
    if p.smooth_bins > 1 and r.size > p.smooth_bins:
        r = running_median(r, p.smooth_bins)
    x, y = r * np.cos(th), r * np.sin(th)
    near = np.flatnonzero(r <= p.view_range)
    # Free-standing objects (a person, a post, a bottle) are not road: the road is built
    # from wall structure only, and what stands in the lane is the safety controller's to
    # judge (it stops or slows the car). The gap an object leaves is bridged like a hole.
    # The chain's steps are the same for each stage while it drops no point.
    jump = _steps(x[near], y[near], r[near], th[near], p) if near.size > 1 else None
    loose = near[free_standing(x[near], y[near], r[near], th[near], p, jump)]
    solid = np.ones(r.size, dtype=bool)
    solid[loose] = False
    if loose.size:
        near, jump = near[solid[near]], None
    side = followed_side(x[near], y[near], r[near], th[near], p, jump)
    if not side.all():
        near, jump = near[side], None
    bx, by, cut, bridged = _bridge(x[near], y[near], r[near], th[near], p, jump)
    wall, level = beside_pieces(bx, by, cut, p, route, drivable, level_route)
    # Distances only need the points a few cm apart (the bins are 4 mm apart at 1 m).
    thin = _thinned(bx[wall], by[wall], p.spacing)
    bx, by = bx[wall][thin], by[wall][thin]
    if level is not None:
        level = level[wall][thin]
    ax, ay = _thin(x[solid], y[solid], p.spacing)
    # Every bin of the scan, for the visibility test, small holes closed.
    n = scan.ranges.size
    angles = scan.angle_min + scan.angle_increment * np.arange(n, dtype=np.float64)
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ranges = np.where(np.isfinite(ranges) & (ranges > 0.0), ranges, np.inf)
    if loose.size and n > 1 and scan.angle_increment != 0.0:
        # An object hides no road: its bins read as no return, closed below with the
        # chord between the returns either side (the wall behind it).
        turn = 2.0 * math.pi * math.copysign(1.0, scan.angle_increment)
        rel = np.mod(th[loose] - scan.angle_min, turn)
        idx = np.rint(rel / scan.angle_increment).astype(np.int64)
        ranges[idx[(idx >= 0) & (idx < n)]] = np.inf
    ranges = close_holes(angles, ranges, p.bridge_length)
    # Bins no packet covered (``LaserScan.covered``, where the scan carries it) are not
    # "no return": nothing was measured there, so nothing there is seen free.
    covered = getattr(scan, "covered", None)
    if covered is not None and np.shape(covered) == ranges.shape:
        ranges = np.where(np.asarray(covered, dtype=bool), ranges, 0.0)
    return Boundary(bx, by, ax, ay, angles, ranges, bridged, float(scan.stamp), lo, hi, level)


def close_holes(angles: FloatArray, ranges: FloatArray, bridge_length: float) -> FloatArray:
    """``ranges`` with each run of no-return bins between two returns at most
    ``bridge_length`` apart filled with the chord between them (a hole in a wall, not a
    way through); wider runs stay no return (free)."""
    miss = ~np.isfinite(ranges)
    if not miss.any() or miss.all():
        return ranges
    out: FloatArray = ranges.copy()
    # Runs of missing bins: starts where miss goes 0 -> 1, ends where 1 -> 0.
    edges = np.diff(miss.astype(np.int8))
    starts = np.flatnonzero(edges == 1) + 1
    ends = np.flatnonzero(edges == -1) + 1  # exclusive
    # A run's end is the first end after its start; a run to the last bin has none.
    nxt = np.searchsorted(ends, starts, side="right")
    has = nxt < ends.size
    # The returns on either side of each run, and the chord between them.
    i_all, j_all = starts[has] - 1, ends[nxt[has]]
    ri, rj = ranges[i_all], ranges[j_all]
    ti, tj = angles[i_all], angles[j_all]
    xi_all, yi_all = ri * np.cos(ti), ri * np.sin(ti)
    ex_all, ey_all = rj * np.cos(tj) - xi_all, rj * np.sin(tj) - yi_all
    ok = _hypot_le(ex_all, ey_all, bridge_length)
    if not ok.any():
        return out
    # Every bridged run's bins at once, each with its run's chord.
    i0, j0, xi_r, yi_r = i_all[ok], j_all[ok], xi_all[ok], yi_all[ok]
    ex_r, ey_r, near = ex_all[ok], ey_all[ok], np.minimum(ri, rj)[ok]
    count = j0 - i0 - 1
    bins = np.repeat(i0 + 1 - (np.cumsum(count) - count), count) + np.arange(int(count.sum()))
    th = angles[bins]
    xi, yi = np.repeat(xi_r, count), np.repeat(yi_r, count)
    ex, ey = np.repeat(ex_r, count), np.repeat(ey_r, count)
    # The ray at bearing th meets the chord P_i P_j at range t (2-D cross products).
    den = np.cos(th) * ey - np.sin(th) * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (xi * ey - yi * ex) / den
    out[bins] = np.where(np.isfinite(t) & (t > 0.0), t, np.repeat(near, count))
    return out


def _thinned(x: FloatArray, y: FloatArray, spacing: float) -> BoolArray:
    """Every point that starts a new ``spacing`` of path along the chain (and the last)."""
    if x.size < 3 or spacing <= 0.0:
        return np.ones(x.size, dtype=bool)
    run = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    cell = np.floor(run / spacing)
    keep = np.concatenate([[True], cell[1:] != cell[:-1]])
    keep[-1] = True
    return keep


def _thin(x: FloatArray, y: FloatArray, spacing: float) -> tuple[FloatArray, FloatArray]:
    """``x, y`` at ``_thinned``'s points."""
    keep = _thinned(x, y, spacing)
    return x[keep], y[keep]


def with_wall(b: Boundary, line: WallLine, x0: float, x1: float) -> Boundary:
    """``b`` with points every ``spacing`` along ``line`` from ``x0`` to ``x1`` (robot frame)
    added to the boundary and to the returns."""
    tx, ty = -line.ny, line.nx  # along the line
    if abs(tx) < 1e-6:
        return b
    # The foot of the perpendicular, then the line's points at the wanted x.
    fx, fy = line.nx * line.distance, line.ny * line.distance
    s0, s1 = sorted(((x0 - fx) / tx, (x1 - fx) / tx))
    s = np.arange(s0, s1, 0.05)
    px, py = fx + s * tx, fy + s * ty
    beside = None if b.beside is None else np.concatenate([b.beside, np.ones(px.size, dtype=bool)])
    return dataclasses.replace(
        b,
        x=np.concatenate([b.x, px]),
        y=np.concatenate([b.y, py]),
        beside=beside,
        ax=np.concatenate([b.ax, px]),
        ay=np.concatenate([b.ay, py]),
    )


def _min_distance(cx: FloatArray, cy: FloatArray, px: FloatArray, py: FloatArray) -> FloatArray:
    if px.size == 0:
        return np.full(cx.size, np.inf)
    d2 = (cx[:, None] - px[None, :]) ** 2 + (cy[:, None] - py[None, :]) ** 2
    out: FloatArray = np.sqrt(d2.min(axis=1))
    return out


def _visible(b: Boundary, phi: FloatArray, rho: float) -> BoolArray:
    """Whether the scan saw free space out to ``rho`` along each bearing (no return = free).

    A bearing outside the scan's bins is not visible.
    """
    n = b.angles.size
    if n == 0:
        return np.zeros(phi.size, dtype=bool)
    inc = float(b.angles[1] - b.angles[0]) if n > 1 else 1.0
    if not (math.isfinite(inc) and abs(inc) > 1e-9):
        return np.zeros(phi.size, dtype=bool)
    # Each bearing's offset from the first bin, wrapped the way the bins run.
    a0 = float(b.angles[0])
    rel = (phi - a0) % (2.0 * math.pi) if inc > 0.0 else -((a0 - phi) % (2.0 * math.pi))
    idx = np.rint(rel / inc).astype(np.int64)
    inside = (idx >= 0) & (idx < n)
    idx = np.clip(idx, 0, n - 1)
    lo = np.clip(idx - 1, 0, n - 1)
    hi = np.clip(idx + 1, 0, n - 1)
    r = np.minimum(np.minimum(b.ranges[idx], b.ranges[lo]), b.ranges[hi])
    vis: BoolArray = inside & (r >= rho)
    return vis


def goal(
    b: Boundary,
    rho: float,
    p: RoadParams,
    beside: tuple[float, float, float, float] | None = None,
    *,
    widest: bool = False,
) -> tuple[float, float] | None:
    """The goal at radius ``rho`` (module doc), robot frame; ``None`` when no free point of
    the circle is ``distance`` from the followed boundary (with ``widest``: then the free
    point farthest from every return, the middle of a space narrower than that, and
    ``None`` only when nothing on the circle is free). ``beside``: the wall line beside the
    car ``(nx, ny, c, x_max)``, which no goal lies behind up to ``x_max`` ahead.

    Between the last candidate too near the followed boundary and the first free one the
    bearing is interpolated on the clearance, so the goal moves continuously with the car.
    """
    sigma = p.sigma
    step = math.radians(p.step_deg)
    k = math.ceil(math.pi / step)
    phi = sigma * (0.5 * math.pi - step * np.arange(k + 1, dtype=np.float64))
    cx, cy = rho * np.cos(phi), rho * np.sin(phi)
    # Only bearings in the sector: the scan's bins beyond it (the parallax margin) are
    # partly empty because the sector closed before the sensor saw them.
    vis = _visible(b, phi, rho) & (phi >= b.lo) & (phi <= b.hi)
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
    # Distances only where they are read: the returns' where the bearing is visible, the
    # boundary's where there is room (elsewhere inf, never read).
    ca = np.full(phi.size, np.inf)
    seen = np.flatnonzero(vis)
    ca[seen] = _min_distance(cx[seen], cy[seen], b.ax[na], b.ay[na])
    room = vis & (ca >= p.clearance)
    cf = np.full(phi.size, np.inf)
    free = np.flatnonzero(room)
    cf[free] = _min_distance(cx[free], cy[free], b.x[nf], b.y[nf])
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


def free_arc(
    b: Boundary, kappa: float, clearance: float, length: float, step: float = 0.1
) -> float:
    """How far (m of path) the car can drive along the arc of curvature ``kappa`` from the
    rear axle before the arc comes within ``clearance`` of a return; ``length`` if never."""
    n = max(int(length / step), 1)
    s = step * np.arange(1, n + 1, dtype=np.float64)
    if abs(kappa) < 1e-6:
        px, py = s, np.zeros_like(s)
    else:
        px = np.sin(kappa * s) / kappa
        py = (1.0 - np.cos(kappa * s)) / kappa
    if b.ax.size == 0:
        return length
    near = np.hypot(b.ax, b.ay) <= length + clearance
    d = _min_distance(px, py, b.ax[near], b.ay[near])
    hit = np.flatnonzero(d < clearance)
    return float(s[hit[0]] - step) if hit.size else length


def arc_curvature(gx: float, gy: float) -> float:
    """The curvature (1/m, left positive) of the arc from the car, tangent to its heading,
    through ``(gx, gy)``: pure pursuit's ``2 y / L^2``."""
    d2 = gx * gx + gy * gy
    return 0.0 if d2 <= 0.0 else 2.0 * gy / d2


__all__ = [
    "Boundary",
    "RoadParams",
    "Route",
    "arc_curvature",
    "boundary",
    "close_holes",
    "free_arc",
    "goal",
    "with_wall",
]
