"""Run metrics from the simulator's ground truth, not from the car's own estimate.

The true distance to the followed wall is measured from the robot origin (the
rear-axle centre, where the follower's fitted line is expressed) as the
shortest horizontal ray to a wall within +-45 degrees of the side's
perpendicular. For a straight wall that is exactly the perpendicular distance
while the car is within 45 degrees of parallel; in a corner it is the nearer
wall, which is the one the car must not hit.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.sim.raycast import RayCaster

FloatArray = npt.NDArray[np.float64]

FAN_HALF_WIDTH = math.radians(45.0)
FAN_RAYS = 31
PROBE_HEIGHT = 0.2  # m: below any wall's top, above the floor


@dataclass(frozen=True)
class Truth:
    """``truth.csv`` as arrays."""

    t: FloatArray
    x: FloatArray
    y: FloatArray
    yaw: FloatArray
    speed: FloatArray
    steering: FloatArray
    collided: npt.NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.t.size)


def read_truth(path: str | Path) -> Truth:
    """Read a ``truth.csv`` (columns ``t,x,y,yaw,speed,steering,collided``)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {
        k: np.array([float(r[k]) for r in rows], dtype=np.float64)
        for k in ("t", "x", "y", "yaw", "speed", "steering", "collided")
    }
    return Truth(
        cols["t"],
        cols["x"],
        cols["y"],
        cols["yaw"],
        cols["speed"],
        cols["steering"],
        cols["collided"] > 0.5,
    )


def true_wall_distance(
    caster: RayCaster, x: FloatArray, y: FloatArray, yaw: FloatArray, side: str
) -> FloatArray:
    """Distance (m) from each pose to the nearest wall on ``side``; inf where none is in reach."""
    perp = math.pi / 2 if side == "left" else -math.pi / 2
    offsets = np.linspace(-FAN_HALF_WIDTH, FAN_HALF_WIDTH, FAN_RAYS)
    out = np.full(x.shape, np.inf)
    elev = np.zeros(FAN_RAYS)
    for i in range(x.size):
        r = caster.cast(
            (float(x[i]), float(y[i]), PROBE_HEIGHT), yaw[i] + perp + offsets, elev, obstacles=False
        )
        out[i] = float(np.min(r))
    return out


@dataclass(frozen=True)
class ErrorStats:
    """Distance-error metrics (m) and the oscillation after settling."""

    loss_m: float
    mean_abs_error_m: float
    rms_error_m: float
    max_error_m: float
    oscillation_m: float
    oscillation_hz: float
    samples: int


def error_stats(t: FloatArray, e: FloatArray, settle_s: float = 2.0) -> ErrorStats:
    """Metrics of the error series ``e`` (finite samples only) sampled at times ``t``."""
    keep = np.isfinite(e)
    t, e = t[keep], e[keep]
    if e.size == 0:
        nan = math.nan
        return ErrorStats(nan, nan, nan, nan, nan, nan, 0)
    a = np.abs(e)
    settled = t >= (t[0] + settle_s)
    es, ts = (e[settled], t[settled]) if settled.sum() >= 8 else (e, t)
    lo, hi = np.percentile(es, [1, 99])
    freq = math.nan
    if es.size >= 16 and ts[-1] > ts[0]:
        # Resample evenly, remove the mean, take the strongest non-DC frequency.
        n = es.size
        grid = np.linspace(ts[0], ts[-1], n)
        ev = np.interp(grid, ts, es)
        ev = ev - ev.mean()
        spec = np.abs(np.fft.rfft(ev))
        freqs = np.fft.rfftfreq(n, d=(grid[1] - grid[0]))
        if spec.size > 1:
            k = int(np.argmax(spec[1:]) + 1)
            freq = float(freqs[k])
    return ErrorStats(
        loss_m=float(a.mean()),
        mean_abs_error_m=float(a.mean()),
        rms_error_m=float(np.sqrt(np.mean(e * e))),
        max_error_m=float(a.max()),
        oscillation_m=float(hi - lo),
        oscillation_hz=freq,
        samples=int(e.size),
    )


def count_collisions(collided: Iterable[bool]) -> int:
    """Rising edges of the collided flag."""
    n, prev = 0, False
    for c in collided:
        if c and not prev:
            n += 1
        prev = bool(c)
    return n


# --------------------------------------------------------------------------- scenario metrics
#
# Building blocks for the scenario runner (firmware_host.scenarios.metrics): clearance
# ahead of the car and around it, stops, obstacles entering the path, and multi-trial
# statistics. All geometry is the simulator's truth.


def clearance_ahead(
    caster: RayCaster,
    x: float,
    y: float,
    yaw: float,
    t: float,
    *,
    front: float,
    half_width: float,
    rays: int = 7,
) -> float:
    """Free distance (m) ahead of the car's front edge within its swept corridor.

    ``front`` is the front edge's distance ahead of the robot origin, ``half_width``
    the corridor's half width; ``rays`` parallel horizontal rays leave the front edge
    across the corridor, straight ahead, and hit walls and (at time ``t``) obstacles.
    ``inf`` when nothing is within the caster's range.
    """
    c, s = math.cos(yaw), math.sin(yaw)
    best = math.inf
    for lat in np.linspace(-half_width, half_width, rays):
        ox = x + c * front - s * lat
        oy = y + s * front + c * lat
        r = caster.cast((ox, oy, PROBE_HEIGHT), np.array([yaw]), 0.0, t)
        best = min(best, float(r[0]))
    return best


def clearance_around(
    caster: RayCaster,
    x: float,
    y: float,
    yaw: float,
    t: float,
    box: tuple[float, float, float, float],
    rays: int = 72,
) -> float:
    """Smallest gap (m) between the car's footprint ``box`` (xmin, xmax, ymin, ymax in the
    robot frame) and any wall or obstacle, from a horizontal fan cast from the box centre.

    Each ray's range minus the distance from the centre to the box edge along it; exact
    for a wall or obstacle point on a ray, so it is a (tight) upper bound between rays.
    """
    xmin, xmax, ymin, ymax = box
    cx_l, cy_l = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    hx, hy = 0.5 * (xmax - xmin), 0.5 * (ymax - ymin)
    c, s = math.cos(yaw), math.sin(yaw)
    ox = x + c * cx_l - s * cy_l
    oy = y + s * cx_l + c * cy_l
    local = np.linspace(-math.pi, math.pi, rays, endpoint=False)
    r = caster.cast((ox, oy, PROBE_HEIGHT), yaw + local, 0.0, t)
    with np.errstate(divide="ignore"):
        edge = np.minimum(
            hx / np.maximum(np.abs(np.cos(local)), 1e-12),
            hy / np.maximum(np.abs(np.sin(local)), 1e-12),
        )
    return float(np.min(r - edge))


def turn_around_length(wheelbase: float, max_steering: float) -> float:
    """The path length (m) of the car's tightest U-turn: half a circle at full lock,
    ``pi * wheelbase / tan(max_steering)``.

    A car that cannot reverse is boxed in when no steering keeps it free for this long:
    whatever room it has left ends before it could even turn round (a dead end). A path
    free for a U-turn's length lets it turn away, or drive on.
    """
    return math.pi * wheelbase / math.tan(max_steering)


def free_arc(
    caster: RayCaster,
    pose: tuple[float, float, float],
    t: float,
    box: tuple[float, float, float, float],
    wheelbase: float,
    max_steering: float,
    length: float,
    *,
    steerings: int = 9,
    step: float = 0.1,
    gap: float = 0.02,
) -> bool:
    """Whether some steering within ``max_steering`` gives a free path from ``pose``.

    For each of ``steerings`` angles, the footprint ``box`` (robot frame) is placed every
    ``step`` m along the arc (curvature ``tan(delta) / wheelbase``) over ``length`` m; the
    path is free when every placement keeps ``gap`` from every wall and obstacle. Only
    constant-steering arcs: a way out that needs an S-bend is not found (a lower bound).
    """
    x0, y0, yaw0 = pose
    for delta in np.linspace(-max_steering, max_steering, steerings):
        kappa = math.tan(float(delta)) / wheelbase
        ok = True
        for s in np.arange(0.0, length + 1e-9, step):
            yaw = yaw0 + kappa * s
            if abs(kappa) > 1e-9:
                x = x0 + (math.sin(yaw) - math.sin(yaw0)) / kappa
                y = y0 - (math.cos(yaw) - math.cos(yaw0)) / kappa
            else:
                x, y = x0 + s * math.cos(yaw0), y0 + s * math.sin(yaw0)
            if clearance_around(caster, x, y, yaw, t, box, rays=48) < gap:
                ok = False
                break
        if ok:
            return True
    return False


@dataclass(frozen=True)
class StopEvent:
    """The car came to rest: when (``t``), after which zero command (``t_command``), where."""

    t: float
    t_command: float
    x: float
    y: float
    yaw: float
    speed_at_command: float


def find_stops(
    truth: Truth,
    command_t: FloatArray,
    command_speed: FloatArray,
    *,
    start: float = 0.0,
    moving: float = 0.2,
    rest: float = 0.02,
) -> list[StopEvent]:
    """Every time the car comes to rest (speed below ``rest`` m/s after it exceeded
    ``moving`` m/s) after ``start``, not while it is blocked by a collision.

    ``t_command`` is the last change of the commanded speed from non-zero to zero at
    or before the rest (the zero that stopped it), or the rest time when none is found.
    """
    out: list[StopEvent] = []
    armed = False
    cmd_zero = command_speed == 0.0
    # Times at which the command switched from driving to zero.
    switch = np.flatnonzero(cmd_zero[1:] & ~cmd_zero[:-1]) + 1
    switch_t = command_t[switch] if switch.size else np.zeros(0)
    for i in range(len(truth)):
        t = float(truth.t[i])
        if t < start:
            continue
        v = float(truth.speed[i])
        if v > moving:
            armed = True
        elif armed and v < rest:
            armed = False
            if bool(truth.collided[i]):
                continue
            k = int(np.searchsorted(switch_t, t, side="right")) - 1
            tc = float(switch_t[k]) if k >= 0 else t
            j = int(np.clip(np.searchsorted(truth.t, tc), 0, len(truth) - 1))
            out.append(
                StopEvent(
                    t,
                    tc,
                    float(truth.x[i]),
                    float(truth.y[i]),
                    float(truth.yaw[i]),
                    float(truth.speed[j]),
                )
            )
    return out


def path_entry_time(
    truth: Truth,
    obstacles: Iterable[Any],
    *,
    start: float,
    front: float,
    half_width: float,
    reach: Callable[[float], float],
) -> float | None:
    """First truth time after ``start`` at which an obstacle's circle is in the car's
    straight corridor ahead (half width ``half_width``), within ``reach(speed)`` of the
    front edge (``front`` m ahead of the robot origin); None when it never is.

    ``obstacles`` are ``drivers.sim.obstacles.Obstacle`` (anything with ``radius`` and
    ``position(t)``).
    """
    obs = list(obstacles)
    if not obs:
        return None
    for i in range(len(truth)):
        t = float(truth.t[i])
        if t < start:
            continue
        c, s = math.cos(truth.yaw[i]), math.sin(truth.yaw[i])
        limit = front + reach(float(truth.speed[i]))
        for o in obs:
            ox, oy = o.position(t)
            dx, dy = ox - truth.x[i], oy - truth.y[i]
            lon = c * dx + s * dy
            lat = -s * dx + c * dy
            if (
                abs(lat) <= half_width + o.radius
                and front <= lon + o.radius
                and lon - o.radius <= limit
            ):
                return t
    return None


def mean_std(values: Sequence[float | None]) -> tuple[float | None, float | None]:
    """Mean and (population) standard deviation of the finite values; None when there are none."""
    arr = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if arr.size == 0:
        return None, None
    return float(arr.mean()), float(arr.std())
