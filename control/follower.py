"""The wall follower: a PD controller on the distance to the fitted wall.

Control law
-----------
Per scan with an estimate, with the wall ``y = m*x + b`` fitted in the robot frame
(x forward, y left; see ``control.wall_fit``) and ``d = |b| / sqrt(1 + m^2)``:

    e      = d - d_desired                         (report eq. 2.1; > 0 is too far)
    e_dot  = (e_k - e_{k-1}) / (t_k - t_{k-1})     (t = scan.stamp, seconds)
    I     += e * dt, clamped to [-integral_limit, +integral_limit]   (only when ki > 0)
    delta  = sigma * (kp*e + kd*e_dot + ki*I) + kslope * m
    delta  = clamp(delta, -max_steering, +max_steering)

``sigma = +1`` following the LEFT wall and ``-1`` following the RIGHT wall. Steering
follows REP 103: positive ``delta`` turns LEFT.

Why these signs:

- Left wall, too far (``e > 0``): turn toward it, left, ``+``. Right wall, too far: turn
  right, ``-``. Hence ``sigma``; too close is the opposite on each side (following the
  right wall too close gives ``e < 0`` and ``delta > 0``, a left turn away from it).
- ``e_dot`` has the same meaning as ``e`` (drifting away is ``> 0``), so it shares ``sigma``.
- The slope term needs no ``sigma``. Heading away from a left wall (car yawed right)
  makes the wall appear rotated counter-clockwise, ``m > 0``: turn left, ``+``. Heading
  away from a right wall (car yawed left) makes ``m < 0``: turn right, ``-``. Heading
  toward either wall flips the sign of ``m`` and the turn. ``m = 0`` when parallel, so it
  acts as a noise-free derivative term: ``e_dot ~ v * sin(atan(m))`` for each side.
- Corners: the fitted line rotates toward the front wall, so ``|m|`` grows with the sign
  that turns away from the followed side (left wall: ``m < 0``, right turn). Note the
  distance: while the line is a blend of the two walls it tilts toward the farther front
  wall, so ``d`` first *grows* (with the report's gains the car swings toward the
  followed wall) and falls below the desired distance only when the front wall is about
  ``1.2 * distance`` ahead, where the turn away starts. That is too late for the
  hallway's 90-degree corners at 0.5 m; see "Steep lines" below for what takes them.

Steep lines (corners)
---------------------
The law above reads ``d`` as the car's *lateral* distance to the wall, which holds only
while the line is nearly parallel to the heading. At a corner the line rotates onto the
front wall and ``d`` becomes the distance *ahead*: it is large (the front wall is far
before the turn starts) and the ``kp * e`` term then commands a hard turn TOWARD the
followed side, into the corner. That was the seed suite's corner collisions: following
the right (outer) wall into the hallway's left corner, the line's slope reached 1.1
(48 deg) with ``d = 1.38`` at 0.5 m/s, and the command was a full right turn
(``-(2.9 * 0.88) + 0.1 * 1.1 = -2.4`` rad, clamped) straight into the corner; one scan
later the line was the front wall (``nx = 0.99``, ``m = -8.4``) and it still said right.

So the follower also evaluates the line in its own frame. ``chi`` is the angle between
the heading and the wall's direction, measured toward the wall (``chi = atan2(nx,
sigma * ny)``: 0 parallel, > 0 heading toward the wall, 90 deg for a wall straight
ahead, exact for any orientation, no sign flip when the foot of the perpendicular
crosses straight ahead). The heading law steers to bring ``chi`` to a reference angle
set by the distance error:

    K       = kd * speed + kslope          (the small-angle gain of the PD law on chi,
                                            since e_dot = -v sin(chi) when parallel)
    chi_ref = clamp(kp * e / K, -approach_max, +approach_max)
    delta_h = -sigma * K * (chi - chi_ref)

For small ``chi`` this is the report's law with ``e_dot`` replaced by ``-v sin(chi)``.
The command is the report's ``delta`` while ``|chi| <= steep_lo_deg`` and ``delta_h``
beyond ``steep_hi_deg``, blended linearly between; the report's law, its measured
``e_dot`` and its gains are unchanged on a wall beside the car.

Three more guards, each from a seed-suite failure:

- **Turn-in floor** (``corner_weight``): the car turns away from the followed side at
  least ``max_steering * w``, with ``w`` 1 once the heading crosses the line within
  ``distance + R + corner_margin + speed * corner_lead`` (``R = wheelbase /
  tan(max_steering)``, 0.92 m) and ramping to 0 over ``corner_ramp`` beyond. The
  tightest turn ends ``distance`` from a front wall only if it starts ``distance + R``
  before it; the blended line alone turned in too late at 0.5 m (the car stopped
  0.3 m short of the front wall in ``sharp_right_v0.5_d0.5``).
- **Outside corners** (``side_support``): the steep-line rules apply only while the
  followed wall is beside the car (a kept point within ``side_window`` of abeam). Past
  an outside corner the sector sees only the next corridor's far wall; turning away
  from it sent the car back into the corner it had passed (``sharp_left_v0.5_d1``).
  Without the wall beside, the report's law (too far: toward the followed side) turns.
- **Poor lines and jumps**: a line with an RMS residual above ``max_residual`` is two
  walls blended (1 m seen past an outside corner at 1 m/s); with no wall beside the
  car the follower holds its last command for up to ``max_hold`` such scans. ``|e_dot|`` is bounded by
  ``max_rate_factor * speed + 0.1`` (a distance cannot change faster than the car
  moves; a faster change is the line jumping between walls) and the slope term uses
  ``m`` clamped to ``slope_cap`` (a near-perpendicular line has ``|m|`` up to 100).

Gains: ``kp = p1 = 2.9``, ``kd = p2 = 2``, ``kslope = p3 = 0.1`` (the report's tuning).

Timing: ``e_dot`` uses the scans' stamps, so a dropped or late scan does not change the
gain. When the previous estimate is older than ``max_gap`` (or the stamps do not move
forward) the derivative is reset to zero for that step rather than differencing across
the gap. The integral (off by default, ``ki = 0``) uses the same ``dt``, is clamped to
``integral_limit`` and is not integrated further while the output is saturated in the
direction the integral would push it (conditional integration, the second half of the
anti-windup).

Speed (``speed_schedule``):

- ``"none"``: ``speed``.
- ``"steering"``: linear from ``speed`` at zero steering down to ``min_speed`` at
  ``|delta| = max_steering``.
- ``"curvature"``: the commanded path curvature ``kappa = tan(|delta|) / wheelbase`` (the
  kinematic bicycle), speed ``sqrt(lateral_accel / kappa)`` clamped to
  ``[min_speed, speed]``.

No estimate: ``update`` returns ``None`` and counts it. The caller holds its last
command; the arbiter's navigation timeout then stops the car if it lasts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control.messages import Drive, FloatArray, LaserScan
from control.scan_filter import FilterParams, ScanFilter, SectorPoints, Side
from control.wall_fit import FIT_METHODS, FitParams, WallLine, fit_wall

SPEED_SCHEDULES: tuple[str, ...] = ("none", "steering", "curvature")


@dataclass(frozen=True)
class FollowerParams:
    """Follower settings; names match ``[follower]`` in ``firmware_host/config.py``.

    ``max_steering`` maps from ``[limits] max_steering``. ``max_gap``, ``ransac_seed``,
    ``steep_lo_deg``, ``steep_hi_deg`` and ``approach_max_deg`` are internal (the
    module doc's steep-line law).
    """

    side: str = "right"
    distance: float = 1.0
    speed: float = 1.0
    sector_deg: float = 120.0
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
    max_gap: float = 0.5  # s; a longer gap between estimates resets the derivative
    ransac_seed: int = 0
    steep_lo_deg: float = 15.0  # |chi| up to this: the report's law alone
    steep_hi_deg: float = 35.0  # |chi| from this: the heading law alone
    approach_max_deg: float = 30.0  # the steepest angle the heading law approaches a wall at
    steep_near: float = 1.0  # m past ``distance``: a steep line this near gets the heading law
    steep_far: float = 2.0  # m past ``distance``: a steep line this far gets the report's law
    wrong_side_deg: float = 20.0  # chi beyond 90 deg + this: a wall ahead on the other side
    corner_margin: float = 0.3  # m added to distance + turning radius: the last turn-in point
    corner_ramp: float = 0.4  # m before that the turn away starts to build up
    corner_lead: float = 0.4  # s of travel added to the turn-in point (scan, latency, servo)
    side_window: float = 1.0  # m; kept points this near abeam (|x|) count as the side wall
    max_residual: float = 0.25  # m RMS; a worse line is two walls blended: hold the command
    max_hold: int = 3  # consecutive poor lines held at most
    slope_cap: float = 1.0  # |m| the slope term uses (45 deg)
    max_rate_factor: float = 1.5  # |e_dot| <= this * speed (+0.1 m/s); beyond is a line jump

    def __post_init__(self) -> None:
        if self.side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {self.side!r}")
        if self.fit not in FIT_METHODS:
            raise ValueError(f"fit must be one of {FIT_METHODS}, got {self.fit!r}")
        if self.speed_schedule not in SPEED_SCHEDULES:
            raise ValueError(
                f"speed_schedule must be one of {SPEED_SCHEDULES}, got {self.speed_schedule!r}"
            )
        if not self.max_steering >= 0.0:
            raise ValueError(f"max_steering must be >= 0, got {self.max_steering!r}")

    @property
    def sigma(self) -> float:
        """+1 for the left wall, -1 for the right."""
        return 1.0 if self.side == "left" else -1.0


def scheduled_speed(steering: float, p: FollowerParams) -> float:
    """The cruise speed after the speed schedule, for a steering command in rad."""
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


def wall_angle(line: WallLine, side: str) -> float:
    """``chi``: the heading's angle to the wall, toward the wall positive (rad, (-pi, pi]).

    0 when parallel, ``pi/2`` for a wall straight ahead, from the normal form (exact for
    any orientation).
    """
    sigma = 1.0 if side == "left" else -1.0
    return math.atan2(line.nx, sigma * line.ny)


def _ramp(x: float, lo: float, hi: float) -> float:
    """0 at ``x <= lo``, 1 at ``x >= hi``, linear between."""
    if x <= lo:
        return 0.0
    if x >= hi:
        return 1.0
    return (x - lo) / (hi - lo)


def steep_weight(line: WallLine, p: FollowerParams) -> float:
    """The heading law's share of the command, 0 to 1 (module doc, steep lines).

    1 for a line steeper than ``steep_hi_deg`` within ``distance + steep_near``; 0 for a
    line within ``steep_lo_deg`` of parallel or farther than ``distance + steep_far``.
    """
    chi = abs(math.degrees(wall_angle(line, p.side)))
    steep = _ramp(chi, p.steep_lo_deg, p.steep_hi_deg)
    if steep == 0.0:
        return 0.0
    near = 1.0 - _ramp(line.distance, p.distance + p.steep_near, p.distance + p.steep_far)
    return steep * near


def side_support(x: FloatArray, y: FloatArray, p: FollowerParams) -> bool:
    """Whether the followed wall is beside the car: a kept point within ``side_window``
    of abeam (``|x|``) on the followed side, between 0.1 m and ``distance + 1`` out.

    Past a corner the followed wall turned away from (an outside corner), the wall
    beside is gone and the sector sees only the next corridor's far wall ahead: that
    steep line is not a wall to turn away from, so the steep-line rules are off and
    the report's law (too far: turn toward the followed side) takes the corner.
    """
    lateral = p.sigma * y
    near = (np.abs(x) <= p.side_window) & (lateral >= 0.1) & (lateral <= p.distance + 1.0)
    return bool(np.any(near))


def crossing_distance(line: WallLine, side: str) -> float:
    """How far ahead (m, robot frame) the heading crosses the line; inf if it never does
    or the line is a wall ahead on the side opposite ``side`` (see ``heading_law``)."""
    if line.nx <= 1e-9:
        return math.inf
    return line.distance / line.nx


def corner_weight(line: WallLine, p: FollowerParams) -> float:
    """0..1: how much of ``max_steering`` the car must turn away from the followed side.

    The car can just turn parallel to a wall it heads into, ending ``distance`` from it,
    if it turns in while the crossing point (``crossing_distance``) is at least
    ``distance + R`` ahead, ``R = wheelbase / tan(max_steering)`` its tightest radius.
    The weight is 1 from ``distance + R + corner_margin + speed * corner_lead`` in (the
    lead covers the scan period, the latency and the servo's slew at speed) and ramps
    to 0 over ``corner_ramp`` beyond. Lines within ``steep_lo_deg`` of parallel and walls ahead on
    the other side (``chi`` beyond ``90 + wrong_side_deg``) give 0.
    """
    chi = math.degrees(wall_angle(line, p.side))
    if chi <= p.steep_lo_deg or chi > 90.0 + p.wrong_side_deg:
        return 0.0
    if p.max_steering <= 0.0:
        return 0.0
    radius = p.wheelbase / math.tan(min(p.max_steering, 1.5))
    inner = p.distance + radius + p.corner_margin + max(p.speed, 0.0) * p.corner_lead
    return 1.0 - _ramp(crossing_distance(line, p.side), inner, inner + p.corner_ramp)


def heading_law(line: WallLine, e: float, p: FollowerParams) -> float:
    """``delta_h = -sigma * K * (chi - chi_ref)`` (module doc, steep lines), unclamped.

    A line with ``chi`` beyond ``90 + wrong_side_deg`` is a wall ahead whose foot lies
    on the side opposite the followed one (past a corner the followed wall turned away
    from, the next corridor's far wall): it is the opposite side's wall, so the car
    turns away from it, toward the followed side, ``sigma * K * (180 deg - chi)``.
    """
    k = p.kd * max(p.speed, 0.0) + p.kslope
    if k <= 0.0:
        return 0.0
    chi = wall_angle(line, p.side)
    if abs(chi) > math.radians(90.0 + p.wrong_side_deg):
        return p.sigma * k * (math.pi - abs(chi))
    lim = math.radians(p.approach_max_deg)
    chi_ref = min(max(p.kp * e / k, -lim), lim)
    return -p.sigma * k * (chi - chi_ref)


class WallFollower:
    """The PD(+I) wall follower. One instance per run; not thread-safe (one event loop).

    ``update(scan)`` filters the side sector, fits the wall and returns a ``Drive``,
    or ``None`` when there is no estimate. ``step(line)`` runs the controller on a line
    fitted elsewhere. The last line, error and error rate are kept for telemetry.
    """

    def __init__(self, params: FollowerParams | None = None) -> None:
        self.params = params or FollowerParams()
        p = self.params
        self.filter = ScanFilter.for_side(
            self._side,
            FilterParams(sector_deg=p.sector_deg, outlier_k=p.outlier_k, min_points=p.min_points),
        )
        self.fit_params = FitParams(method=p.fit)
        self._rng = np.random.default_rng(p.ransac_seed)
        self.line: WallLine | None = None
        self.points: SectorPoints | None = None  # the last kept points, for visualisation
        self.error: float | None = None
        self.error_rate = 0.0
        self.integral = 0.0
        self.last_drive: Drive | None = None
        self._last_stamp: float | None = None
        #: Whether the last scan had the followed wall beside the car (``side_support``);
        #: ``None`` (unknown, e.g. ``step`` on a line fitted elsewhere) counts as yes.
        self.side_support: bool | None = None
        self.estimates = 0
        self.no_estimate = 0
        self.saturated = 0
        self.held = 0  # steps that held the last command on a poor line (max_residual)
        self._held_run = 0

    @property
    def _side(self) -> Side:
        return "left" if self.params.side == "left" else "right"

    @property
    def sector(self) -> tuple[float, float]:
        """The side sector ``(lo, hi)`` in rad, for the scan assembler."""
        return self.filter.sector

    def reset(self) -> None:
        """Forget the controller's history (derivative and integral), e.g. on re-enable."""
        self.error = None
        self.error_rate = 0.0
        self.integral = 0.0
        self._last_stamp = None

    def fit(self, scan: LaserScan) -> WallLine | None:
        """Filter and fit one scan; ``None`` (counted) when there is no estimate."""
        pts = self.filter(scan)
        self.points = pts
        self.side_support = None if pts is None else side_support(pts.x, pts.y, self.params)
        line = None
        if pts is not None:
            line = fit_wall(
                pts.x, pts.y, self.fit_params, rng=self._rng, side=self._side, stamp=scan.stamp
            )
        if line is None:
            self.no_estimate += 1
        return line

    def update(self, scan: LaserScan) -> Drive | None:
        """The drive command for this scan, or ``None`` when there is no wall estimate."""
        line = self.fit(scan)
        if line is None:
            return None
        return self.step(line)

    def step(self, line: WallLine) -> Drive:
        """Run the control law on ``line`` (its ``stamp`` is the time)."""
        p = self.params
        e = line.error(p.distance)
        t = line.stamp
        dt = None if self._last_stamp is None else t - self._last_stamp
        usable = dt is not None and 0.0 < dt <= p.max_gap and self.error is not None
        poor = line.residual_std > p.max_residual and self.side_support is not True
        if poor and self.last_drive is not None and self._held_run < p.max_hold:
            # Not a wall: past an outside corner the fit blends the next corridor's far
            # wall with the new inner wall (RMS residual up to 1 m seen at 1 m/s) and
            # its distance jumps. Keep turning as before for at most max_hold scans, and
            # only with no wall beside the car: a person beside or ahead also spoils the
            # fit, and holding a turn then swerved the car (person_dancing).
            self.held += 1
            self._held_run += 1
            return self.last_drive
        self._held_run = 0
        if usable:
            assert dt is not None and self.error is not None
            # The distance to a wall cannot change faster than the car moves; a faster
            # change is the line jumping between walls (a corner), not motion.
            lim = p.max_rate_factor * max(p.speed, 0.0) + 0.1
            self.error_rate = min(max((e - self.error) / dt, -lim), lim)
        else:
            self.error_rate = 0.0
        self._last_stamp = t
        self.error = e
        sigma = p.sigma
        m = line.m
        unclamped = sigma * (p.kp * e + p.kd * self.error_rate + p.ki * self.integral)
        # The slope term is a small-angle heading term: a line near perpendicular has
        # |m| up to max_slope (100), which would swamp the rest (module doc).
        unclamped += p.kslope * min(max(m, -p.slope_cap), p.slope_cap)
        if self.side_support is not False:
            beta = steep_weight(line, p)
            if beta > 0.0:
                unclamped = (1.0 - beta) * unclamped + beta * heading_law(line, e, p)
            # The turn-in floor: never turn away less than the corner needs (module doc).
            away = -sigma * p.max_steering * corner_weight(line, p)
            if away * sigma < 0.0 and unclamped * sigma > away * sigma:
                unclamped = away
        if p.ki > 0.0 and usable:
            assert dt is not None
            # Conditional integration: do not wind up further while saturated that way.
            push = sigma * e
            saturated_same_way = abs(unclamped) >= p.max_steering and push * unclamped > 0.0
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
