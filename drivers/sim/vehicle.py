"""The simulated car: a kinematic bicycle with servo and drive dynamics, and collisions.

Frames and placement: the robot origin is the **centre of the rear axle on the floor**
(x forward, y left, REP 103); ``x, y, yaw`` in :class:`VehicleState` are that point's
world pose. The front axle is ``wheelbase`` ahead. The footprint is a ``length`` ×
``width`` rectangle (0.55 × 0.30 m) from ``-rear_overhang`` to ``length - rear_overhang``
in x (default overhang 0.1125 m, so the body overhangs both axles equally) and
``±width/2`` in y.

Dynamics, per fixed step ``dt`` (integrate with 0.002–0.005 s steps):

- **Steering**: the commanded angle (clipped to ±``max_steering``) reaches the servo
  after ``servo_delay``; the wheels then move toward it at most ``steering_rate`` rad/s.
  A ``None`` steering command holds the servo where it is.
- **Speed**: the wheel speed follows the commanded speed through a first-order lag
  (``speed_tau``), exact for the step, and the change is limited to ``max_accel``
  (speeding up) or ``max_decel`` (slowing down, including a commanded zero). ``brake``
  decelerates at ``max_decel`` toward zero. A ``None`` speed command is a released motor
  (the VESC's timeout with no brake): the car coasts down at ``coast_decel``.
- **Motion**: exact arc integration of the bicycle with the step's mean speed and
  steering (yaw rate ``v·tan δ / L``), so a constant command drives a circle of radius
  ``L / tan δ`` about the rear axle exactly.
- **Collisions**: after each step the footprint is checked against the walls (segments
  and grid cells) and the obstacles at the step's time. A step that would collide is not
  taken: the car stays at its last free pose with zero speed. ``collided`` is set from
  the first blocked step until ``contact_hold`` (0.25 s) after the last one, and
  ``collisions`` counts contacts: pushing on against the same wall (the car creeps up
  to it) is one contact. The car can still drive away (for instance reverse).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt
import structlog

from drivers.sim.obstacles import obstacle_arrays
from drivers.sim.world import Pose2D, World

FloatArray = npt.NDArray[np.float64]

log = structlog.get_logger(__name__)


@dataclass(frozen=True)
class VehicleParams:
    """The car's geometry and actuator limits (SI units)."""

    wheelbase: float = 0.325
    max_steering: float = 0.34
    steering_rate: float = 3.2
    servo_delay: float = 0.05
    speed_tau: float = 0.2
    max_accel: float = 4.0
    max_decel: float = 6.0
    coast_decel: float = 0.5
    max_speed: float = 10.0
    length: float = 0.55
    width: float = 0.30
    rear_overhang: float = 0.1125

    def __post_init__(self) -> None:
        for name in ("wheelbase", "speed_tau", "length", "width"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"VehicleParams.{name} must be > 0")
        for name in ("max_steering", "steering_rate", "max_accel", "max_decel", "max_speed"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"VehicleParams.{name} must be > 0")
        if self.servo_delay < 0.0 or self.coast_decel < 0.0:
            raise ValueError("VehicleParams.servo_delay and coast_decel must be >= 0")

    def footprint_local(self) -> tuple[float, float, float, float]:
        """The footprint box in the robot frame: (xmin, xmax, ymin, ymax), m."""
        xmin = -self.rear_overhang
        return (xmin, xmin + self.length, -0.5 * self.width, 0.5 * self.width)


@dataclass(frozen=True)
class VehicleState:
    """A snapshot of the car (see the module docstring for the frame).

    ``distance`` is the path length driven (m, >= 0); ``signed_distance`` counts
    reversing as negative (what a VESC tachometer integrates). ``collisions`` is the
    number of contacts so far; ``collided`` is True while in contact.
    """

    t: float
    x: float
    y: float
    yaw: float
    speed: float
    steering: float
    collided: bool
    distance: float
    collisions: int
    signed_distance: float = 0.0


@dataclass(frozen=True)
class _Command:
    speed: float | None
    steering: float | None
    brake: bool


class Vehicle:
    """The kinematic bicycle with actuator dynamics and collision checks (module docstring).

    ``start`` defaults to the world's recommended start pose. Commands go in with
    :meth:`command`; time advances only through :meth:`step` / :meth:`advance`.
    """

    def __init__(
        self,
        world: World,
        params: VehicleParams | None = None,
        *,
        start: Pose2D | None = None,
        t: float = 0.0,
    ) -> None:
        self.world = world
        self.params = params or VehicleParams()
        pose = start if start is not None else world.start
        self._t = float(t)
        self._x = float(pose.x)
        self._y = float(pose.y)
        self._yaw = float(pose.yaw)
        self._v = 0.0
        self._delta = 0.0
        self._distance = 0.0
        self._signed_distance = 0.0
        self._collided = False
        self._collisions = 0
        self._last_blocked = -math.inf
        self.contact_hold = 0.25
        self._cmd = _Command(0.0, 0.0, False)
        self._servo_target = 0.0
        self._servo_queue: deque[tuple[float, float]] = deque()
        xmin, xmax, ymin, ymax = self.params.footprint_local()
        self._box = (xmin, xmax, ymin, ymax)
        self._seg = world.segments
        # The segments' bounding boxes, for the per-step cull (the walls do not move).
        seg = self._seg
        self._seg_lo = np.minimum(seg[:, 0:2], seg[:, 2:4])
        self._seg_hi = np.maximum(seg[:, 0:2], seg[:, 2:4])
        self._grid_points = self._footprint_samples()
        if self.in_collision(self._x, self._y, self._yaw, self._t):
            log.warning("vehicle.start_in_collision", x=self._x, y=self._y, yaw=self._yaw)

    # ------------------------------------------------------------------ commands and state

    def command(self, speed: float | None, steering: float | None, brake: bool = False) -> None:
        """Set the drive command: speed (m/s; None = motor released, coast), steering (rad;
        None = hold the servo), brake (decelerate at ``max_decel`` to zero).

        The steering command reaches the wheels after ``servo_delay``; speed acts at once
        (through the lag). The command holds until replaced.
        """
        p = self.params
        if speed is not None:
            speed = _clamp(speed, -p.max_speed, p.max_speed)
        if steering is not None:
            steering = _clamp(steering, -p.max_steering, p.max_steering)
            self._servo_queue.append((self._t + p.servo_delay, steering))
        self._cmd = _Command(speed, steering, bool(brake))

    @property
    def state(self) -> VehicleState:
        """The current :class:`VehicleState`."""
        return VehicleState(
            t=self._t,
            x=self._x,
            y=self._y,
            yaw=self._yaw,
            speed=self._v,
            steering=self._delta,
            collided=self._collided,
            distance=self._distance,
            collisions=self._collisions,
            signed_distance=self._signed_distance,
        )

    @property
    def t(self) -> float:
        """Sim time (s)."""
        return self._t

    def pose(self) -> tuple[float, float, float]:
        """The robot origin's world pose (x, y, yaw) now."""
        return (self._x, self._y, self._yaw)

    def predicted_pose(self, t: float) -> tuple[float, float, float]:
        """The pose at sim time ``t`` (a few ms from now), by arc extrapolation of the
        current speed and steering: what the sensor sees while a batch of its packets
        is cast at once."""
        ds = self._v * (t - self._t)
        dyaw = ds * math.tan(self._delta) / self.params.wheelbase
        if abs(dyaw) > 1e-9:
            radius = ds / dyaw
            x = self._x + radius * (math.sin(self._yaw + dyaw) - math.sin(self._yaw))
            y = self._y - radius * (math.cos(self._yaw + dyaw) - math.cos(self._yaw))
        else:
            x = self._x + ds * math.cos(self._yaw)
            y = self._y + ds * math.sin(self._yaw)
        return (x, y, self._yaw + dyaw)

    # ------------------------------------------------------------------ integration

    def advance(self, until: float, dt: float = 0.002) -> VehicleState:
        """Step with ``dt`` until the sim time reaches ``until`` (the last step is shorter)."""
        while self._t < until - 1e-12:
            self.step(min(dt, until - self._t))
        return self.state

    def step(self, dt: float) -> VehicleState:
        """Advance the car by ``dt`` seconds (one fixed step) and return the new state."""
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        p = self.params
        t1 = self._t + dt
        # Servo: the delayed command becomes the target once its time has come.
        # The wheels move only for the part of the step after the target took effect.
        move_from = self._t
        while self._servo_queue and self._servo_queue[0][0] < t1 - 1e-12:
            t_eff, self._servo_target = self._servo_queue.popleft()
            move_from = max(move_from, t_eff)
        d0 = self._delta
        max_dd = p.steering_rate * (t1 - move_from)
        d1 = d0 + _clamp(self._servo_target - d0, -max_dd, max_dd)

        v0 = self._v
        v1 = self._next_speed(v0, dt)

        v_mid = 0.5 * (v0 + v1)
        d_mid = 0.5 * (d0 + d1)
        ds = v_mid * dt
        omega = v_mid * math.tan(d_mid) / p.wheelbase
        dyaw = omega * dt
        yaw0 = self._yaw
        if abs(dyaw) > 1e-9:
            radius = ds / dyaw
            x1 = self._x + radius * (math.sin(yaw0 + dyaw) - math.sin(yaw0))
            y1 = self._y - radius * (math.cos(yaw0 + dyaw) - math.cos(yaw0))
        else:
            x1 = self._x + ds * math.cos(yaw0 + 0.5 * dyaw)
            y1 = self._y + ds * math.sin(yaw0 + 0.5 * dyaw)
        yaw1 = math.remainder(yaw0 + dyaw, 2.0 * math.pi)

        self._delta = d1
        self._t = t1
        if self.in_collision(x1, y1, yaw1, t1):
            # A blocked step: stay at the last free pose, stopped. Pushing on against the
            # wall is the same contact, counted once, until the car has been free for
            # contact_hold seconds.
            if t1 > self._last_blocked + self.contact_hold:
                self._collisions += 1
                log.info("vehicle.collision", t=t1, x=self._x, y=self._y, speed=v0)
            self._last_blocked = t1
            self._v = 0.0
        else:
            self._x, self._y, self._yaw = x1, y1, yaw1
            self._v = v1
            self._distance += abs(ds)
            self._signed_distance += ds
        self._collided = t1 <= self._last_blocked + self.contact_hold
        return self.state

    def _next_speed(self, v0: float, dt: float) -> float:
        p = self.params
        cmd = self._cmd
        if cmd.brake:
            dv = _clamp(-v0, -p.max_decel * dt, p.max_decel * dt)
            return v0 + dv
        if cmd.speed is None:  # motor released: coast down
            dv = _clamp(-v0, -p.coast_decel * dt, p.coast_decel * dt)
            return v0 + dv
        target = cmd.speed
        # Exact first-order lag over the step, then the acceleration limits.
        dv = (target - v0) * (1.0 - math.exp(-dt / p.speed_tau))
        speeding_up = abs(v0 + dv) > abs(v0)
        limit = (p.max_accel if speeding_up else p.max_decel) * dt
        return v0 + _clamp(dv, -limit, limit)

    # ------------------------------------------------------------------ collisions

    def footprint(
        self, x: float | None = None, y: float | None = None, yaw: float | None = None
    ) -> FloatArray:
        """The footprint's 4 corners (4, 2) in the world frame (default: the current pose)."""
        x = self._x if x is None else x
        y = self._y if y is None else y
        yaw = self._yaw if yaw is None else yaw
        xmin, xmax, ymin, ymax = self._box
        local = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])
        c, s = math.cos(yaw), math.sin(yaw)
        return np.column_stack(
            [x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]]
        )

    def _footprint_samples(self) -> FloatArray:
        """Robot-frame points covering the footprint at ≤ half a grid cell spacing."""
        grid = self.world.grid
        if grid is None:
            return np.zeros((0, 2))
        xmin, xmax, ymin, ymax = self._box
        spacing = 0.5 * grid.resolution
        nx = max(2, math.ceil((xmax - xmin) / spacing) + 1)
        ny = max(2, math.ceil((ymax - ymin) / spacing) + 1)
        gx, gy = np.meshgrid(np.linspace(xmin, xmax, nx), np.linspace(ymin, ymax, ny))
        return np.column_stack([gx.ravel(), gy.ravel()])

    def in_collision(self, x: float, y: float, yaw: float, t: float) -> bool:
        """True when the footprint at pose (x, y, yaw) touches a wall or (at time t) an obstacle."""
        c, s = math.cos(yaw), math.sin(yaw)
        xmin, xmax, ymin, ymax = self._box
        # Centre of the box in the world, for the coarse culls.
        bcx_l = 0.5 * (xmin + xmax)
        bcy_l = 0.5 * (ymin + ymax)
        half_diag = 0.5 * math.hypot(xmax - xmin, ymax - ymin)
        wcx = x + c * bcx_l - s * bcy_l
        wcy = y + s * bcx_l + c * bcy_l
        seg = self._seg
        if seg.shape[0]:
            lo, hi = self._seg_lo, self._seg_hi
            near = (
                (lo[:, 0] <= wcx + half_diag)
                & (hi[:, 0] >= wcx - half_diag)
                & (lo[:, 1] <= wcy + half_diag)
                & (hi[:, 1] >= wcy - half_diag)
            )
            if near.any():
                # Segments into the robot frame, then a Liang-Barsky clip against the box.
                sn = seg[near]
                sx0, sy0 = sn[:, 0] - x, sn[:, 1] - y
                sx1, sy1 = sn[:, 2] - x, sn[:, 3] - y
                ax = c * sx0 + s * sy0
                ay = -s * sx0 + c * sy0
                bx = c * sx1 + s * sy1
                by = -s * sx1 + c * sy1
                if bool(np.any(_segments_hit_box(ax, ay, bx, by, self._box))):
                    return True
        if self._grid_points.shape[0] and self.world.grid is not None:
            pts = self._grid_points
            wx = x + c * pts[:, 0] - s * pts[:, 1]
            wy = y + s * pts[:, 0] + c * pts[:, 1]
            if bool(np.any(self.world.grid.is_occupied(wx, wy))):
                return True
        if self.world.obstacles:
            centres, radii, _heights = obstacle_arrays(self.world.obstacles, t)
            dx = centres[:, 0] - x
            dy = centres[:, 1] - y
            lx = c * dx + s * dy
            ly = -s * dx + c * dy
            cx = np.clip(lx, xmin, xmax)
            cy = np.clip(ly, ymin, ymax)
            if bool(np.any((lx - cx) ** 2 + (ly - cy) ** 2 <= radii**2)):
                return True
        return False


def _clamp(v: float, lo: float, hi: float) -> float:
    # Scalars at the physics rate: np.clip's dispatch costs more than the step's arithmetic.
    return min(max(float(v), lo), hi)


def _segments_hit_box(
    ax: FloatArray,
    ay: FloatArray,
    bx: FloatArray,
    by: FloatArray,
    box: tuple[float, float, float, float],
) -> npt.NDArray[np.bool_]:
    """Whether each segment a-b meets the axis-aligned box (xmin, xmax, ymin, ymax)."""
    xmin, xmax, ymin, ymax = box
    dx = bx - ax
    dy = by - ay
    t0 = np.zeros(ax.shape)
    t1 = np.ones(ax.shape)
    ok = np.ones(ax.shape, dtype=np.bool_)
    for p, q in ((-dx, ax - xmin), (dx, xmax - ax), (-dy, ay - ymin), (dy, ymax - ay)):
        parallel = p == 0.0
        ok &= ~(parallel & (q < 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = q / p
        entering = (p < 0.0) & ~parallel
        leaving = (p > 0.0) & ~parallel
        t0 = np.where(entering, np.maximum(t0, r), t0)
        t1 = np.where(leaving, np.minimum(t1, r), t1)
    result: npt.NDArray[np.bool_] = ok & (t0 <= t1)
    return result


class VescLike(Protocol):
    """The part of ``drivers.sim.vesc.VescActuatorState`` the vehicle needs."""

    @property
    def mode(self) -> str: ...
    @property
    def brake_current(self) -> float: ...
    @property
    def commanded_speed(self) -> float: ...
    @property
    def commanded_steering(self) -> float: ...


def command_from_vesc(vesc: VescLike) -> tuple[float | None, float, bool]:
    """Map the simulated VESC's actuator state to :meth:`Vehicle.command` arguments.

    ``"rpm"``: drive at the commanded speed. ``"brake"``, ``"handbrake"`` and a
    ``"timeout"`` with a brake current: brake to zero. A timeout with 0 A, nothing
    commanded yet (``"none"``), and the modes this kinematic model does not simulate
    (``"duty"``, ``"current"``, ``"pos"``): the motor is released and the car coasts.
    The servo always holds its last position (``commanded_steering``).
    """
    steering = vesc.commanded_steering
    mode = vesc.mode
    if mode == "rpm":
        return (vesc.commanded_speed, steering, False)
    if mode in ("brake", "handbrake") or (mode == "timeout" and vesc.brake_current > 0.0):
        return (0.0, steering, True)
    return (None, steering, False)
