"""The best loss an ideal car could score on a scenario that starts off the set line.

``python -m firmware_host.scenarios.approach_bound FILE [FILE ...]`` prints, for each
scenario, the loss (``loss_m``, the suite's own measure: ``firmware_host.metrics.
true_wall_distance`` on the scenario's world) of an ideal kinematic bicycle driving the
time-optimal approach to the set line at each approach angle, and the best of them.

The ideal car has no delay, no servo rate limit and no lateral-acceleration limit: from
``run.enable_at`` it speeds up from rest at ``limits.max_accel`` to the set speed, turns at
full lock toward the wall (each side's lock, the servo clip included) until it heads
``theta`` at it, drives straight, and turns at full lock away at the last moment that
leaves it parallel on the set line, then drives along the line to the goal. The followed
wall is taken as the straight line fitted to what a fan of rays from the start pose hits
on the followed side (the nearest wall: hits within twice its distance). A real follower (which sees the wall only through scans, a delay
later, and steers through a rate-limited servo) cannot score below the best figure, so a
scenario's ``max_loss`` below it asks for what the car cannot do.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.sim.raycast import RayCaster
from firmware_host.config import Config
from firmware_host.metrics import true_wall_distance
from firmware_host.scenarios.schema import Scenario, load_scenario
from firmware_host.scenarios.setup import build_world, goal_reached, runtime_config, start_pose

DT = 0.02  # s; the truth's sample period (50 Hz)
ANGLES_DEG = tuple(range(10, 90, 5))


@dataclass(frozen=True)
class Locks:
    """Full lock (rad, > 0) toward the followed side and away from it."""

    toward: float
    away: float


def steering_locks(cfg: Config) -> Locks:
    """Each way's lock: ``limits.max_steering`` or the servo clip, whichever is less."""
    v = cfg.vesc
    gain, off = v.steering_to_servo_gain, v.steering_to_servo_offset
    # steering = (servo - offset) / gain: the clip's two ends give each way's reach.
    ends = sorted(((v.servo_min - off) / gain, (v.servo_max - off) / gain))
    left = min(cfg.limits.max_steering, ends[1])
    right = min(cfg.limits.max_steering, -ends[0])
    if cfg.follower.side == "left":
        return Locks(toward=left, away=right)
    return Locks(toward=right, away=left)


def wall_line(
    caster: RayCaster, x: float, y: float, yaw: float, side: str
) -> tuple[float, float, float, float]:
    """The followed wall near ``(x, y)`` as ``(px, py, tx, ty)``: a point and the unit
    direction the car drives along it (the wall on ``side``)."""
    perp = yaw + (math.pi / 2 if side == "left" else -math.pi / 2)
    a = perp + np.linspace(-math.radians(80.0), math.radians(80.0), 161)
    r = caster.cast((x, y, 0.2), a, np.zeros(a.size), obstacles=False)
    # The wall nearest the car only: what lies past twice its distance is another wall.
    ok = np.isfinite(r) & (r <= 2.0 * float(np.min(r)))
    hx, hy = x + r[ok] * np.cos(a[ok]), y + r[ok] * np.sin(a[ok])
    cx, cy = float(hx.mean()), float(hy.mean())
    _, _, vt = np.linalg.svd(np.column_stack((hx - cx, hy - cy)), full_matrices=False)
    tx, ty = float(vt[0, 0]), float(vt[0, 1])
    if tx * math.cos(yaw) + ty * math.sin(yaw) < 0.0:
        tx, ty = -tx, -ty
    return cx, cy, tx, ty


def ideal_run(
    scenario: Scenario,
    cfg: Config,
    caster: RayCaster,
    theta: float,
    lateral_accel: float | None = None,
) -> tuple[float, bool]:
    """The ideal car's loss at approach angle ``theta`` (rad), and whether it reached the goal.

    ``lateral_accel``: also keep every turn within this lateral acceleration (m/s^2; the
    follower's budget), so each turn's radius is at least ``v^2 / lateral_accel``.
    """
    start = start_pose(scenario, build_world(scenario))
    f = cfg.follower
    sigma = 1.0 if f.side == "left" else -1.0
    px, py, tx, ty = wall_line(caster, start.x, start.y, start.yaw, f.side)
    nx, ny = -sigma * ty, sigma * tx  # toward the wall
    locks = steering_locks(cfg)
    wb = cfg.follower.wheelbase
    x, y, yaw, v, t = start.x, start.y, start.yaw, 0.0, 0.0
    wall_yaw = math.atan2(ty, tx)

    def offset(x: float, y: float) -> float:
        """Distance from the set line, > 0 too far from the wall."""
        return (px - x) * nx + (py - y) * ny - f.distance

    # The approach runs toward the line: toward the wall from too far, away from too near.
    way = 1.0 if offset(x, y) >= 0.0 else -1.0
    turn_in, level_out = (locks.toward, locks.away) if way > 0 else (locks.away, locks.toward)

    def lock(limit: float, v: float) -> float:
        """The steering a turn may use at speed ``v``: the lock, or the lateral budget's."""
        if lateral_accel is None or v <= 0.0:
            return limit
        return min(limit, math.atan(wb * lateral_accel / (v * v)))

    rows: list[tuple[float, float, float, float, float]] = []
    phase = 0  # 0 turn toward the line, 1 straight, 2 level out, 3 on the line
    end = scenario.run.enable_at + scenario.run.timeout
    reached = False
    while t < end:
        # psi: the heading toward the line; e: how far off it, both > 0 on the way in.
        psi = way * sigma * math.remainder(yaw - wall_yaw, 2.0 * math.pi)
        e = way * offset(x, y)
        steer = 0.0
        if t >= scenario.run.enable_at:
            if phase == 0 and psi >= theta:
                phase = 1
            r_out = wb / math.tan(lock(level_out, v))
            if phase < 2 and psi > 0.0 and e <= r_out * (1.0 - math.cos(psi)):
                phase = 2
            if phase == 2 and psi <= 0.0:
                phase = 3
            if phase == 0:
                steer = way * sigma * lock(turn_in, v)
            elif phase == 2:
                steer = -way * sigma * lock(level_out, v)
            elif phase == 3:
                # On the line, parallel (the ideal tracks it with no error).
                x, y, yaw = x + way * e * nx, y + way * e * ny, wall_yaw
            v = min(v + cfg.limits.max_accel * DT, f.speed)
        rows.append((t, x, y, yaw, v))
        if goal_reached(scenario, x, y):
            reached = True
            break
        x += v * math.cos(yaw) * DT
        y += v * math.sin(yaw) * DT
        yaw += v / wb * math.tan(steer) * DT
        t += DT
    arr = np.array(rows)
    moving = (arr[:, 0] >= scenario.run.enable_at) & (arr[:, 4] > 0.05)
    d = true_wall_distance(caster, arr[moving, 1], arr[moving, 2], arr[moving, 3], f.side)
    e_all = d[np.isfinite(d)] - f.distance
    return float(np.mean(np.abs(e_all))), reached


def main(argv: list[str] | None = None) -> int:
    """Print each scenario's ideal loss per approach angle and the best."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("files", nargs="+", type=Path)
    ap.add_argument(
        "--lateral-accel",
        type=float,
        default=None,
        help="m/s^2: keep the turns within this lateral acceleration (the follower's budget)",
    )
    args = ap.parse_args(argv)
    for path in args.files:
        scenario = load_scenario(path)
        cfg = runtime_config(scenario)
        caster = RayCaster(build_world(scenario))
        best: tuple[float, int] | None = None
        print(f"{scenario.name}:")
        for deg in ANGLES_DEG:
            loss, reached = ideal_run(scenario, cfg, caster, math.radians(deg), args.lateral_accel)
            print(f"  approach {deg:2d} deg: loss {loss:.3f} m{'' if reached else ' (no goal)'}")
            if reached and (best is None or loss < best[0]):
                best = (loss, deg)
        if best is not None:
            print(f"  best: {best[0]:.3f} m at {best[1]} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
