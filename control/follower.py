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
  ``1.2 * distance`` ahead, where the turn away starts. The scenario suite checks this.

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

from control.messages import Drive, LaserScan
from control.scan_filter import FilterParams, ScanFilter, SectorPoints, Side
from control.wall_fit import FIT_METHODS, FitParams, WallLine, fit_wall

SPEED_SCHEDULES: tuple[str, ...] = ("none", "steering", "curvature")


@dataclass(frozen=True)
class FollowerParams:
    """Follower settings; names match ``[follower]`` in ``firmware_host/config.py``.

    ``max_steering`` maps from ``[limits] max_steering``. ``max_gap`` and ``ransac_seed``
    are internal.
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
        self.estimates = 0
        self.no_estimate = 0
        self.saturated = 0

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
        if usable:
            assert dt is not None and self.error is not None
            self.error_rate = (e - self.error) / dt
        else:
            self.error_rate = 0.0
        self._last_stamp = t
        self.error = e
        sigma = p.sigma
        m = line.m
        unclamped = sigma * (p.kp * e + p.kd * self.error_rate + p.ki * self.integral)
        unclamped += p.kslope * m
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
