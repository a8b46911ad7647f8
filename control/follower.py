"""The wall follower: pure pursuit on the path offset from the followed boundary.

Two laws, chosen by ``law`` (``[follower] law``):

``"pursuit"`` (default): stable by design from walking pace to race speed
--------------------------------------------------------------------------
Per scan, ``control.road`` finds the *goal*: the first point, going round the circle of
radius ``L`` about the rear axle from the followed side, that the scan saw free, at least
``distance`` from the followed boundary and ``clearance`` from every return. The car
steers along the arc through it (Coulter's pure pursuit):

    kappa = 2 * y_goal / L^2,     delta = atan(wheelbase * kappa),     |delta| <= max_steering
    L     = clamp(lookahead_time * v, lookahead_min, lookahead_max)    (v: the commanded speed)
    L    >= |e| / sin(theta)            (e: the error to the wall beside the car)

``theta`` is the steepest approach the car can still level out of before the set line
(``approach_angle``): turning from ``theta`` to parallel at the tightest radius it may drive,
``R(v) = max(wheelbase / tan(away_steering), v^2 / lateral_accel)`` (turning away from the
wall: the servo may reach less that way than ``max_steering``), after driving on for the
loop's delay ``tau`` (the scan period plus ``data_age``), it must end ``approach_margin``
short of the line:

    R(v) (1 - cos theta) + v tau sin theta <= |e| - approach_margin

capped at ``approach_max_deg`` and never below ``approach_deg`` (near the line, where no
angle fits, the small-error behaviour: a circle at least ``2 |e|`` long). The steeper angle
needs a line to approach: the wall beside must go on ahead (within 0.15 m of its line) to
where that approach meets the set line, ``|e| / tan(theta)`` ahead; round an outside corner,
where the wall ends, the floor holds.

Why this is stable at every speed (docs/control.md has the model and the margins): on a
straight wall, with ``y`` the offset from the offset line and ``psi`` the heading to the
wall, the goal's lateral position is ``-(y + L psi)`` for small angles, so

    y'' = v^2 kappa = -(2 v^2 / L^2) y - (2 v / L) y'

a second-order loop with ``omega_n = sqrt(2) v / L`` and damping ``1/sqrt(2)`` whatever
the speed. With ``L = lookahead_time * v`` the loop's bandwidth ``sqrt(2) /
lookahead_time`` does not grow with ``v``, so the phase the scan period and the delays
cost (``omega (T/2 + tau)``) stays small: the gains fall as ``1/v`` exactly as the loop's
gain rises with ``v``. The damping comes from the heading, which the goal's geometry
holds (the wall's angle), not from differencing fitted distances.

Corners, T-junctions, recesses, doorways and narrow corridors are the same question asked
of a different boundary (``control.road``): no guards.

Speed (the set ``speed`` is the top speed): the follower also asks for the goal at
``preview_radii`` radii from ``L`` out to ``preview``; the arc to each goal has curvature
``kappa_i``, and the car may drive no faster than ``sqrt(lateral_accel / max kappa_i)``
(nor, for the arc it steers now, ``sqrt(lateral_accel / kappa)``). A corner ahead raises
``kappa_i`` as it comes nearer (about ``1/s`` at ``s`` m), so the car slows on the way in,
``v^2 ~ lateral_accel * s``, and is back at the set speed once the road ahead is
straight. A circle with no goal at all (a dead end at that radius) caps the speed at
what stops the car in the free part of it, ``sqrt(2 lateral_accel (rho - distance))``.
``min_speed`` is the floor (or the set speed, if lower).

``"report"``: the lab report's PD, kept to reproduce the report's runs
-----------------------------------------------------------------------
The report's sweep (120 deg from the followed side's perpendicular toward the front), a
line fitted to it (``fit``), and equation 2.2 with ``p1 = kp``, ``p2 = kd``, ``p3 =
kslope``:

    e = d - distance,   e_dot = (e_k - e_{k-1}) / (t_k - t_{k-1})
    delta = sigma * (kp e + kd e_dot + ki I) + kslope * m,   clamp to max_steering

``sigma`` is +1 following the left wall, -1 the right; positive ``delta`` turns left
(REP 103). The derivative is reset when the previous estimate is older than ``max_gap``
(0.5 s); the integral (``ki``, off by default) is clamped to ``integral_limit`` and not
wound further while saturated. Its speed is ``speed_schedule``: ``"none"``,
``"steering"`` (linear down to ``min_speed`` at full lock) or ``"curvature"``
(``sqrt(lateral_accel / kappa)``). A discrete model of this loop loses its margin near
1.3 m/s at a 10 Hz scan (docs/control.md); it is not the default.

Both laws keep ``line``: the wall beside the car (a line fitted to the followed
boundary's points from ``side_window`` behind to ``side_ahead`` ahead of the rear axle for
pursuit, never a wall ahead, nor one the car is not alongside (``alongside``); or, where
``road.beside_pieces`` takes the wall the car is level with measured along the wall as a
route the car can drive (``drivable``), that wall's level points; the sweep's line for the
report), which the safety controller uses to tell the followed wall from an
obstacle.

No estimate (too few points, or no goal on any circle): ``update`` returns ``None`` and
counts it. The arbiter's navigation timeout then stops the car if it lasts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control.arc import arc_move
from control.messages import Drive, FloatArray, LaserScan
from control.road import (
    Boundary,
    Drivable,
    RoadParams,
    Route,
    arc_curvature,
    boundary,
    free_arc,
    goal,
    with_wall,
)
from control.scan_filter import FilterParams, ScanFilter, SectorPoints, Side
from control.wall_fit import FIT_METHODS, FitParams, WallLine, fit_wall

LAWS: tuple[str, ...] = ("pursuit", "report")
SPEED_SCHEDULES: tuple[str, ...] = ("none", "steering", "curvature")
REPORT_SECTOR_DEG = 120.0  # the report's sweep (section 2.1.1.1)
# m; a point this near the fitted line is on it (the fit's and the wall's roughness).
ON_LINE = 0.15


@dataclass(frozen=True)
class FollowerParams:
    """Follower settings; names match ``[follower]`` in ``firmware_host/config.py``.

    ``max_steering`` maps from ``[limits] max_steering``; the fields after it are
    internal (module doc).
    """

    side: str = "right"
    distance: float = 1.0
    speed: float = 1.0
    law: str = "pursuit"
    lookahead_time: float = 0.8
    # The turn into a wall ahead starts about L before it and must fit the tightest
    # radius (the MIT servo clip allows 0.263 rad right: 1.21 m): L >= that + 0.3 m.
    lookahead_min: float = 1.5
    lookahead_max: float = 3.0
    clearance: float = 0.3
    bridge_length: float = 1.5
    bridge_depth: float = 0.5
    sector_deg: float = 150.0
    rear_deg: float = 45.0
    outlier_k: float = 3.0
    min_points: int = 8
    fit: str = "huber"
    kp: float = 2.9
    kd: float = 2.0
    kslope: float = 0.1
    ki: float = 0.0
    integral_limit: float = 0.5
    speed_schedule: str = "none"
    min_speed: float = 0.5
    wheelbase: float = 0.325
    lateral_accel: float = 2.0
    max_steering: float = 0.34
    # The wheels' reach each way where the servo's clamp stops them short of
    # ``max_steering`` (``None``: ``max_steering``); the level-out's radius is the reach
    # away from the followed side.
    reach_left: float | None = None
    reach_right: float | None = None
    max_gap: float = 0.5  # s; report law: a longer gap between estimates resets e_dot
    ransac_seed: int = 0
    side_window: float = 1.5  # m; boundary points from this far behind abeam ...
    side_ahead: float = 0.5  # m; ... to this far ahead make ``line``
    reaction_time: float = 0.3  # s; scan period plus the drive's speed lag
    # The approach to the set line (``approach_angle``): never steeper than the car can
    # level out of before it, never below ``approach_deg``, never above ``approach_max_deg``.
    approach_deg: float = 30.0
    # Beyond 60 deg the approach saves little time and pure pursuit's arc overshoots the
    # chord's heading.
    approach_max_deg: float = 60.0
    approach_margin: float = 0.1  # m; the level-out ends this far short of the set line
    data_age: float = 0.035  # s; scan end to the follower (the bench's 25-35 ms)
    parallax_deg: float = 30.0  # extra sector asked of the assembler (``sector``)
    # The wall beside is one whose nearest point is at most this far behind abeam: a
    # start headed up to 45 deg away from the wall keeps it, a wall behind the car
    # (90 deg: the car heads away from it) is not the wall beside.
    beside_deg: float = 60.0

    def __post_init__(self) -> None:
        if self.side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {self.side!r}")
        if self.law not in LAWS:
            raise ValueError(f"law must be one of {LAWS}, got {self.law!r}")
        if self.fit not in FIT_METHODS:
            raise ValueError(f"fit must be one of {FIT_METHODS}, got {self.fit!r}")
        if self.speed_schedule not in SPEED_SCHEDULES:
            raise ValueError(
                f"speed_schedule must be one of {SPEED_SCHEDULES}, got {self.speed_schedule!r}"
            )
        if not self.max_steering >= 0.0:
            raise ValueError(f"max_steering must be >= 0, got {self.max_steering!r}")
        if not 0.0 < self.lookahead_min <= self.lookahead_max:
            raise ValueError(
                f"need 0 < lookahead_min <= lookahead_max, got {self.lookahead_min!r}, "
                f"{self.lookahead_max!r}"
            )

    @property
    def sigma(self) -> float:
        """+1 for the left wall, -1 for the right."""
        return 1.0 if self.side == "left" else -1.0

    @property
    def away_steering(self) -> float:
        """The largest steering angle (rad) the wheels reach turning away from the
        followed side: the tighter of ``max_steering`` and the servo's reach that way."""
        reach = self.reach_right if self.side == "left" else self.reach_left
        return self.max_steering if reach is None else min(self.max_steering, reach)


def scheduled_speed(steering: float, p: FollowerParams) -> float:
    """The report law's cruise speed after ``speed_schedule``, for a steering command in rad."""
    v = p.speed
    lo = min(p.min_speed, v)
    if p.speed_schedule == "steering":
        frac = min(abs(steering) / p.max_steering, 1.0) if p.max_steering > 0.0 else 0.0
        return v - (v - lo) * frac
    if p.speed_schedule == "curvature":
        kappa = math.tan(min(abs(steering), 1.5)) / p.wheelbase
        if kappa <= 0.0:
            return v
        return min(v, max(lo, math.sqrt(p.lateral_accel / kappa)))
    return v


def lookahead(speed: float, p: FollowerParams) -> float:
    """The pursuit look-ahead radius (m) at ``speed``: ``lookahead_time * v``, clamped."""
    return min(max(p.lookahead_time * max(speed, 0.0), p.lookahead_min), p.lookahead_max)


def level_radius(speed: float, p: FollowerParams) -> float:
    """The tightest radius (m) the car may drive at ``speed`` turning away from the
    followed side: the steering's reach that way (``away_steering``) or the lateral
    acceleration's, whichever is larger. The level-out onto the set line and the turn
    an inside corner needs both turn this way."""
    v = max(speed, 0.0)
    steer = math.tan(min(max(p.away_steering, 1e-6), 1.5))
    return max(p.wheelbase / steer, v * v / p.lateral_accel)


def approach_angle(error: float, speed: float, delay: float, p: FollowerParams) -> float:
    """The steepest approach (rad) to the set line from ``error`` m off it at ``speed``.

    The largest ``theta`` with ``R (1 - cos theta) + v delay sin theta <= |error| -
    approach_margin`` (``R`` = ``level_radius``), clamped to ``[approach_deg,
    approach_max_deg]`` (module doc).
    """
    lo = math.radians(p.approach_deg)
    hi = max(math.radians(p.approach_max_deg), lo)
    room = abs(error) - p.approach_margin
    if room <= 0.0:
        return lo
    radius = level_radius(speed, p)
    run = max(speed, 0.0) * max(delay, 0.0)
    # R (1 - cos t) + run sin t = room  <=>  hyp sin(t - phi) = room - R, phi = atan2(R, run):
    # the left side grows with t up to t = phi + pi/2, past any cap used here.
    hyp = math.hypot(radius, run)
    if hyp <= 1e-9:
        return hi
    theta = math.atan2(radius, run) + math.asin(min(max((room - radius) / hyp, -1.0), 1.0))
    return min(max(theta, lo), hi)


def approach_length(
    theta: float, error: float, speed: float, delay: float, p: FollowerParams
) -> float:
    """The length (m) along the set line that an approach at ``theta`` uses, from where
    the car heads ``theta`` at the line ``|error|`` off it to where it is parallel on it:
    the delay's run ``v delay``, the straight, and the level-out on ``level_radius``."""
    t = min(max(theta, 1e-3), 0.5 * math.pi - 1e-3)
    radius = level_radius(speed, p)
    run = max(speed, 0.0) * max(delay, 0.0)
    room = max(abs(error) - p.approach_margin, 0.0)
    straight = max(room - radius * (1.0 - math.cos(t)) - run * math.sin(t), 0.0)
    return run * math.cos(t) + straight / math.tan(t) + radius * math.sin(t)


def path_length(xs: FloatArray, ys: FloatArray, line: WallLine, p: FollowerParams) -> float:
    """How far (m) the set line runs ahead of the car before it meets what blocks it.

    Measured along the line ``distance`` from ``line`` (the wall beside), from the foot of
    the perpendicular from the rear axle, to its first point nearer than ``distance -
    ON_LINE`` to a return in ``xs, ys`` (robot frame): a wall ahead, or a wall beside that
    bends toward the car. Nothing seen in the way: ``inf`` (what the scan does not cover
    is judged again as it comes into view, scan by scan).
    """
    if xs.size == 0:
        return math.inf
    nx, ny, sigma = line.nx, line.ny, p.sigma
    tx, ty = sigma * ny, -sigma * nx  # along the wall, the way the car drives it
    if tx < 0.0:  # headed more than 90 deg from the wall's direction: not this geometry
        return math.inf
    c = nx * xs + ny * ys - (line.distance - p.distance)  # offset from the set line
    s = tx * xs + ty * ys
    reach = p.distance - ON_LINE
    near = (np.abs(c) < reach) & (s > 0.0)
    if not bool(np.any(near)):
        return math.inf
    first = s[near] - np.sqrt(reach * reach - c[near] * c[near])
    return max(float(first.min()), 0.0)


def turn_length(speed: float, delay: float, p: FollowerParams) -> float:
    """The set line (m) a wall ahead takes from the car once it is on the line: the delay's
    run, then a turn on ``level_radius``, with ``ON_LINE`` to spare."""
    return max(speed, 0.0) * max(delay, 0.0) + level_radius(speed, p) + ON_LINE


def fitting_approach(
    error: float, speed: float, delay: float, free: float, p: FollowerParams
) -> float:
    """The steepest approach (rad) in ``[approach_deg, approach_angle]`` whose approach
    and level-out, then the delay's run and a turn on ``level_radius`` (the inside corner
    the wall ahead asks for), fit in ``free`` m of the set line (``path_length``);
    ``approach_deg`` if none does (module doc)."""
    lo = math.radians(p.approach_deg)
    steep = approach_angle(error, speed, delay, p)
    if steep <= lo or math.isinf(free):
        return steep
    turn = turn_length(speed, delay, p)
    steps = max(math.ceil(math.degrees(steep - lo)), 1)
    for k in range(steps + 1):
        theta = steep - (steep - lo) * k / steps
        if approach_length(theta, error, speed, delay, p) + turn <= free:
            return theta
    return lo


def drivable(error: float, speed: float, delay: float, free: float, p: FollowerParams) -> bool:
    """Whether a wall whose set line is ``error`` m off and free for ``free`` m ahead
    (``path_length``, and no farther than the wall runs) is a route the car can take: the
    steepest approach it can level out of (``approach_angle``) with its level-out
    (``approach_length``), then the delay's run and a turn on ``level_radius`` (the wall
    ahead, or the next wall taking over where this one ends), fit in ``free``. A short
    face whose offset path needs turns tighter than the car's reach is not a route."""
    theta = approach_angle(error, speed, delay, p)
    turn = turn_length(speed, delay, p)
    return approach_length(theta, error, speed, delay, p) + turn <= free


def alongside(line: WallLine, p: FollowerParams) -> bool:
    """Whether the car is alongside ``line``: the wall's nearest point (the foot of the
    perpendicular from the rear axle) is no more than ``beside_deg`` behind the followed
    side's perpendicular. Past that the wall is behind the car, which heads away from
    it: not a wall to follow beside, whatever the window holds of it."""
    along = -line.nx  # how far behind abeam the nearest point lies (robot x, negated)
    across = p.sigma * line.ny  # toward the followed side
    return math.atan2(along, across) <= math.radians(p.beside_deg)


def curve_speed(kappa: float, p: FollowerParams) -> float:
    """The highest speed whose lateral acceleration on curvature ``kappa`` is ``lateral_accel``."""
    k = abs(kappa)
    return math.inf if k <= 1e-9 else math.sqrt(p.lateral_accel / k)


def sector_angles(p: FollowerParams) -> tuple[float, float]:
    """The follower's sector ``(lo, hi)`` in rad, robot frame.

    Pursuit: from ``rear_deg`` behind the followed side's perpendicular, ``sector_deg``
    toward the front and the other side. Report: the report's 120 deg sweep.
    """
    if p.law == "report":
        rear, width = 0.0, REPORT_SECTOR_DEG
    else:
        rear, width = p.rear_deg, p.sector_deg
    a = math.radians(90.0 + rear)
    b = math.radians(90.0 - width)
    return (-a, -b) if p.side == "right" else (b, a)


@dataclass(frozen=True)
class Plan:
    """One pursuit step's geometry, for telemetry and tests.

    ``goal`` the steering goal (robot frame), ``lookahead`` its radius, ``curvature`` the
    arc to it, ``speed_limit`` the road's speed (before ``min_speed`` and the set speed),
    ``approach`` the approach angle (rad) that bounded the circles (``approach_angle``).
    """

    goal: tuple[float, float]
    lookahead: float
    curvature: float
    speed_limit: float
    approach: float = 0.0


class WallFollower:
    """The wall follower. One instance per run; not thread-safe (one event loop).

    ``update(scan)`` returns a ``Drive``, or ``None`` when there is no estimate. ``line``
    is the last fitted wall beside the car; ``sector`` the scan sector it needs.
    """

    def __init__(self, params: FollowerParams | None = None) -> None:
        self.params = params or FollowerParams()
        p = self.params
        lo, hi = sector_angles(p)
        self.filter = ScanFilter(
            lo,
            hi,
            FilterParams(sector_deg=p.sector_deg, outlier_k=p.outlier_k, min_points=p.min_points),
            self._side,
        )
        self.road = RoadParams(
            side=self._side,
            distance=p.distance,
            clearance=p.clearance,
            bridge_length=p.bridge_length,
            bridge_depth=p.bridge_depth,
            view_range=p.lookahead_max + p.distance + 1.0,
            beside_back=p.side_window,
            beside_ahead=p.side_ahead,
            beside_deg=p.beside_deg,
        )
        self.fit_params = FitParams(method=p.fit)
        self._rng = np.random.default_rng(p.ransac_seed)
        self.line: WallLine | None = None
        # ``line`` was chosen as the wall the car is level with (``road.beside_pieces``).
        self._level_route = False
        #: The last kept points (sector points for the report law, the followed boundary
        #: for pursuit), for visualisation.
        self.points: SectorPoints | Boundary | None = None
        self.plan: Plan | None = None
        self.error: float | None = None
        self.error_rate = 0.0
        self.integral = 0.0
        self.last_drive: Drive | None = None
        self._last_stamp: float | None = None
        self._scan_stamp: float | None = None  # the last scan's, for the loop's period
        self.estimates = 0
        self.no_estimate = 0
        self.saturated = 0
        self.bridged = 0  # gaps closed (recesses, doorways, holes), summed over scans

    @property
    def _side(self) -> Side:
        return "left" if self.params.side == "left" else "right"

    @property
    def sector(self) -> tuple[float, float]:
        """The sector ``(lo, hi)`` in rad, for the scan assembler.

        Pursuit asks for ``parallax_deg`` more at both edges than it uses: the LIDAR sits
        ahead of the robot origin, so a wall point near the car behind abeam is seen at a
        sensor azimuth up to ~30 deg beyond its robot-frame bearing, and a sector closed at
        the bearing would miss it (the wall beside the car vanished behind abeam).
        """
        lo, hi = self.filter.sector
        if self.params.law == "report":
            return (lo, hi)
        m = math.radians(self.params.parallax_deg)
        return (max(lo - m, -math.pi), min(hi + m, math.pi))

    def reset(self) -> None:
        """Forget the controller's history, e.g. on re-enable."""
        self.error = None
        self.error_rate = 0.0
        self.integral = 0.0
        self._last_stamp = None
        self._scan_stamp = None
        self.last_drive = None

    def update(self, scan: LaserScan) -> Drive | None:
        """The drive command for this scan, or ``None`` when there is no estimate."""
        if self.params.law == "report":
            line = self.fit(scan)
            return None if line is None else self.step(line)
        return self._pursue(scan)

    # ------------------------------------------------------------------ pursuit

    def _side_line(self, b: Boundary, stamp: float) -> WallLine | None:
        p = self.params
        # Beside, not ahead: a wall ahead must never read as the followed wall (safety
        # ignores points near this line).
        if b.beside is not None:
            beside = b.beside  # the wall level with the car, chosen as drivable (road)
        else:
            beside = (b.x >= -p.side_window) & (b.x <= p.side_ahead) & (p.sigma * b.y > 0.05)
        if int(np.count_nonzero(beside)) < max(p.min_points, 2):
            return None
        return fit_wall(
            b.x[beside], b.y[beside], self.fit_params, rng=self._rng, side=self._side, stamp=stamp
        )

    def _route(self, stamp: float) -> Route | None:
        """The wall followed a scan ago (``line``) moved into this scan's frame by the
        car's travel since on the last command's arc; ``None`` without a recent one."""
        last, drive = self.line, self.last_drive
        if last is None or drive is None:
            return None
        dt = stamp - last.stamp
        if not 0.0 <= dt <= self.params.max_gap:
            return None
        d = max(drive.speed, 0.0) * dt
        dx, dy, yaw = arc_move(d, math.tan(drive.steering) / self.params.wheelbase)
        # A point p of the old frame is R(yaw) q + (dx, dy) in the new one's terms q.
        c, s = math.cos(yaw), math.sin(yaw)
        nx = c * last.nx + s * last.ny
        ny = -s * last.nx + c * last.ny
        return nx, ny, last.distance - (last.nx * dx + last.ny * dy)

    def _drivable(self, scan: LaserScan, delay: float) -> Drivable:
        """``road.Drivable`` for this scan: ``drivable`` at the last command's speed and
        the loop's ``delay``, against every return of the scan."""
        p = self.params
        v = self.last_drive.speed if self.last_drive is not None else p.speed
        points: list[FloatArray] = []  # the scan's returns, built on the first check only

        def check(nx: float, ny: float, c: float, extent: float) -> bool:
            if not points:
                rs = np.asarray(scan.ranges, dtype=np.float64)
                th = scan.angle_min + scan.angle_increment * np.arange(rs.size, dtype=np.float64)
                with np.errstate(invalid="ignore"):
                    seen = np.isfinite(rs) & (rs > 0.0)
                points.extend((rs[seen] * np.cos(th[seen]), rs[seen] * np.sin(th[seen])))
            line = WallLine(0.0, 0.0, c, nx, ny, 0, 0, 0.0)
            free = min(path_length(points[0], points[1], line, p), extent)
            return drivable(c - p.distance, v, delay, free, p)

        return check

    def _arc_clear(self, b: Boundary, target: tuple[float, float]) -> bool:
        """Whether the arc from the car to ``target`` keeps ``clearance`` from every return."""
        kappa = arc_curvature(*target)
        chord = math.hypot(*target)
        half = 0.5 * abs(kappa) * chord
        length = chord if half < 1e-6 else 2.0 * math.asin(min(half, 1.0)) / abs(kappa)
        return free_arc(b, kappa, self.params.clearance, length) >= length - 0.1

    def _pursue(self, scan: LaserScan) -> Drive | None:
        p = self.params
        # The wall followed a scan ago stays the followed wall while it is beside the car
        # (``road.followed_pieces``): the route, once chosen, is not chosen again per scan.
        route = self._route(scan.stamp)
        # The loop's delay: the scan period (measured between scans; the slowest normal
        # scan, 10 Hz, before there are two) plus the data's age.
        prev = self._scan_stamp
        period = 0.1 if prev is None else min(max(scan.stamp - prev, 0.0), p.max_gap)
        delay = period + p.data_age
        b = boundary(
            scan,
            self.filter.lo,
            self.filter.hi,
            self.road,
            self.filter.params,
            route,
            self._drivable(scan, delay),
            self._level_route,
        )
        self.points = b
        self.bridged += b.bridged
        if b.ax.size < max(p.min_points, 2):
            self.no_estimate += 1
            return None
        recent = self.line
        line = self._side_line(b, scan.stamp)
        reach = p.side_ahead
        if line is not None and not alongside(line, p):
            # A wall the window holds but the car is not alongside (its nearest point
            # behind, the car headed away from it) is not the wall beside: neither kept
            # as the route nor replaced by the last one (the scan saw it, and it is not
            # where the car is going).
            line = None
            self.line = None
        elif line is not None:
            self.line = line
            self._level_route = b.beside is not None
            self.error = line.error(p.distance)
        elif recent is not None and 0.0 <= scan.stamp - recent.stamp <= p.max_gap:
            # The wall beside was there a moment ago and this scan shows none of it: nearer
            # than the sensor's minimum range, or packets lost. Nothing was seen there, which
            # is not free space: keep the wall where it was for the goal (a real wall end
            # leaves its end face and the next wall beside the car).
            b = with_wall(b, recent, -p.side_window, p.side_ahead + 1.0)
            reach = p.side_ahead + 1.0
        v_ref = self.last_drive.speed if self.last_drive is not None else p.speed
        la = lookahead(max(v_ref, min(p.min_speed, p.speed)), p)
        self._scan_stamp = scan.stamp  # a scan with no estimate (above) keeps the last one's
        # Far off the line, a goal on a circle of radius L would be nearly abeam: the car
        # would head at the wall. No circle shorter than ``|e| / sin(theta)`` is asked, with
        # ``theta`` the steepest approach the car can level out of (``approach_angle``;
        # pure pursuit's large-error fix, the gains only fall): a shorter one need not
        # reach the path at all, and its first free point, abeam, is full lock toward it.
        shortest = 0.5
        theta = math.radians(p.approach_deg)
        if line is not None:
            err = line.error(p.distance)
            if p.approach_max_deg > p.approach_deg:
                # The steepest approach that the road ahead has room for: its level-out
                # and the turn a wall ahead then asks for must fit before the set line
                # meets that wall (``fitting_approach``; every bin of the scan counts,
                # free-standing objects' aside, which ``boundary`` already dropped).
                seen = np.isfinite(b.ranges) & (b.ranges > 0.0)
                rs, th = b.ranges[seen], b.angles[seen]
                free = path_length(rs * np.cos(th), rs * np.sin(th), line, p)
                steep = fitting_approach(err, v_ref, delay, free, p)
                # A steeper approach needs the line to approach: the wall beside must go
                # on ahead to where that approach meets the set line (not round an
                # outside corner, where the wall ends and the error is not an offset).
                meet = abs(err) / math.tan(steep)
                on = np.abs(line.nx * b.x + line.ny * b.y - line.distance) <= ON_LINE
                ahead = b.x[on & (b.x > p.side_ahead)]
                if ahead.size and float(ahead.max()) >= meet:
                    theta = steep
            shortest = max(shortest, abs(err) / math.sin(theta))
        la = max(la, shortest)
        beside = None
        last = self.line
        if last is not None and 0.0 <= scan.stamp - last.stamp <= p.max_gap:
            beside = (last.nx, last.ny, last.distance, reach)
        target = goal(b, la, self.road, beside)
        if target is None:
            # No point of the circle is on the path: the path may cross a larger circle
            # (round a corner at the set distance) or a smaller one; failing both, the
            # middle of the free space on the look-ahead circle.
            for frac in (1.5, 2.0, 0.75, 0.5):
                if la * frac < shortest:
                    continue
                target = goal(b, la * frac, self.road, beside)
                if target is not None:
                    la *= frac
                    break
        if target is None:
            target = goal(b, la, self.road, beside, widest=True)
        if target is None:
            self.no_estimate += 1
            return None
        # Pure pursuit cuts corners: round the end of a wall the arc to a far goal passes
        # inside it. The arc must keep ``clearance`` from every return; if it does not, a
        # nearer goal on the same path (a shorter circle, not below ``shortest``) is taken.
        rho = la
        while not self._arc_clear(b, target) and rho * 0.8 >= shortest:
            rho *= 0.8
            nearer = goal(b, rho, self.road, beside)
            if nearer is None:
                break
            target, la = nearer, rho
        kappa = arc_curvature(*target)
        unclamped = math.atan(p.wheelbase * kappa)
        steering = min(max(unclamped, -p.max_steering), p.max_steering)
        if steering != unclamped:
            self.saturated += 1
        # The road's speed: the arc steered now must fit the lateral acceleration, and the
        # free length along it must leave room for a turn at that acceleration that ends
        # ``distance`` from what blocks it (a wall ahead: v^2 = lateral_accel * R).
        # The arc's curvature is the goal's, even where the steering cannot reach it.
        limit = curve_speed(kappa, p)
        reach = p.speed * p.speed / p.lateral_accel + p.distance + p.clearance
        free = free_arc(b, math.tan(steering) / p.wheelbase, p.clearance, reach)
        if free < reach:
            # Less the ground covered before a slower command takes hold (scan, speed lag).
            room = max(free + p.clearance - p.distance - v_ref * p.reaction_time, 0.0)
            limit = min(limit, math.sqrt(p.lateral_accel * room))
        floor = min(p.min_speed, p.speed)
        speed = min(p.speed, max(floor, limit))
        self.plan = Plan(target, la, kappa, limit, theta)
        self.estimates += 1
        drive = Drive(speed=speed, steering=steering)
        self.last_drive = drive
        return drive

    # ------------------------------------------------------------------ report

    def fit(self, scan: LaserScan) -> WallLine | None:
        """Report law: filter the report's sweep and fit the wall; ``None`` (counted) if none."""
        pts = self.filter(scan)
        self.points = pts
        line = None
        if pts is not None:
            line = fit_wall(
                pts.x, pts.y, self.fit_params, rng=self._rng, side=self._side, stamp=scan.stamp
            )
        if line is None:
            self.no_estimate += 1
        return line

    def step(self, line: WallLine) -> Drive:
        """Report law on ``line`` (its ``stamp`` is the time): equation 2.2 (module doc)."""
        p = self.params
        e = line.error(p.distance)
        t = line.stamp
        dt = None if self._last_stamp is None else t - self._last_stamp
        usable = dt is not None and 0.0 < dt <= p.max_gap and self.error is not None
        if usable:
            assert dt is not None and self.error is not None
            self.error_rate = (e - self.error) / dt
        else:
            self.error_rate = 0.0
        self._last_stamp = t
        self.error = e
        sigma = p.sigma
        unclamped = sigma * (p.kp * e + p.kd * self.error_rate + p.ki * self.integral)
        unclamped += p.kslope * line.m
        if p.ki > 0.0 and usable:
            assert dt is not None
            # Conditional integration: do not wind up further while saturated that way.
            saturated_same_way = abs(unclamped) >= p.max_steering and sigma * e * unclamped > 0.0
            if not saturated_same_way:
                lim = p.integral_limit
                self.integral = min(max(self.integral + e * dt, -lim), lim)
        steering = min(max(unclamped, -p.max_steering), p.max_steering)
        if steering != unclamped:
            self.saturated += 1
        self.line = line
        self.estimates += 1
        drive = Drive(speed=scheduled_speed(steering, p), steering=steering)
        self.last_drive = drive
        return drive
