"""Per-run metrics from the simulator's truth, pass/fail against ``[expect]``, trial statistics.

Names (exactly these keys in ``summary.json``; see ``docs/scenarios.md``):

- ``loss_m``: mean |e| (the MIT wall-follower lab's loss), e = d - desired, d the true
  distance from the robot origin to the followed wall (``firmware_host.metrics.
  true_wall_distance``), sampled at every truth row after autonomy starts while the car
  moves (> 0.05 m/s) and is not blocked by a collision; rows with no wall in reach are
  left out. ``mean_abs_error_m`` is the same number, ``rms_error_m``, ``max_error_m``.
- ``oscillation_m``: peak-to-peak (1st to 99th percentile) of e after ``run.settle``
  seconds of driving, and ``oscillation_hz`` its dominant frequency.
- ``collisions``: contacts (rising edges of truth's ``collided``).
- ``reached_goal`` / ``time_to_goal_s``: the robot origin inside the goal circle, and how
  long after autonomy started.
- ``stops``: how many times the car came to rest (speed < 0.02 m/s after > 0.2 m/s, not
  in a collision); ``stop_events`` lists each with its time, the zero command's time and
  ``clearance_m``, the free distance ahead of the car's front within its corridor then.
- ``false_stops``: stops after which the car could have driven on: at rest, some steering
  within its lock gives a free path (truth: ``firmware_host.metrics.free_arc`` over the
  car's U-turn length, ``turn_around_length``), and at the zero command the clearance
  ahead exceeded the safety controller's stop distance at the speed then plus
  :data:`FALSE_STOP_SLACK` (nothing was in the path within the stop distance), with no
  ``[[obstacles]]`` entry ahead within that distance plus ``safety.moving_margin`` of the
  car's footprint (safety widens its path that much for what may move, on whatever arc
  it steers, so a person beside a turning car's straight corridor counts). A stop
  in front of a dead end (no steering frees a U-turn's length) is not false, however
  early it came: the car, which never reverses, had nowhere to go.
- ``min_clearance_m``: the smallest gap between the car's footprint and any wall or
  obstacle over the run (sampled at 10 Hz).
- ``reaction_time_s``: from an ``[[obstacles]]`` entry first being in the car's corridor
  within the stop distance (truth) to the zero command that stopped the car (negative
  when it stopped earlier); None when no obstacle ever entered the path.
- ``stuck_s``: time after autonomy starts that the car stands, commanded to (a zero
  sent from one scan period after autonomy starts, when the first scan's answer is due;
  not in a collision), although some steering within its lock gives a free path
  ahead: the same test as a false stop's (the footprint swept over the car's U-turn
  length). A run that never leaves the start counts here, not as a run with no false
  stops; a car boxed in (a dead end) does not.
- ``moving_fraction``: the share of the time after autonomy starts that the car moves
  (truth speed > 0.05 m/s): a long run's "does it keep driving" figure.
- ``safety_stops``: safety's transitions into STOP, counted by reason (``obstacle``,
  ``no_path``, ``stale_scan``, ...); empty when the mode does not record them (HIL).
- ``time_capped_s``: time safety spent capping navigation's speed (state ``capped``);
  None when the mode does not record safety's state (HIL).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np

from control.safety import stop_distance
from drivers.sim.raycast import RayCaster
from drivers.sim.vehicle import VehicleParams
from drivers.sim.world import World
from firmware_host.config import Config
from firmware_host.control_stack import safety_params
from firmware_host.metrics import (
    clearance_ahead,
    clearance_around,
    count_collisions,
    error_stats,
    find_stops,
    free_arc,
    mean_std,
    path_entry_time,
    read_truth,
    true_wall_distance,
    turn_around_length,
)
from firmware_host.scenarios.record import RunRecord
from firmware_host.scenarios.schema import Scenario
from firmware_host.scenarios.setup import goal_reached, lidar_rpm

#: Metric names, in report order. Numbers (or None); ``reached_goal`` is a bool per trial.
METRIC_NAMES: tuple[str, ...] = (
    "loss_m",
    "mean_abs_error_m",
    "rms_error_m",
    "max_error_m",
    "oscillation_m",
    "oscillation_hz",
    "collisions",
    "reached_goal",
    "time_to_goal_s",
    "stops",
    "false_stops",
    "min_clearance_m",
    "reaction_time_s",
    "stuck_s",
    "moving_fraction",
    "time_capped_s",
)

FALSE_STOP_SLACK = 0.25  # m: geometry differences between the controller's corridor and truth
MOVING_SPEED = 0.05  # m/s: error samples are taken while the car moves faster than this
CLEARANCE_EVERY = 0.1  # s between min_clearance samples


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _person_near(
    world: World,
    pose: tuple[float, float, float],
    t: float,
    box: tuple[float, float, float, float],
    reach: float,
) -> bool:
    """Whether an ``[[obstacles]]`` entry (a person, a thing that may move) is within
    ``reach`` m of the car's footprint ``box`` at ``t``, and not behind its front: the
    berth safety keeps from what may move, on whatever arc the car steers."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    xmin, xmax, ymin, ymax = box
    for o in world.obstacles:
        ox, oy = o.position(t)
        lx = c * (ox - x) + s * (oy - y)
        ly = -s * (ox - x) + c * (oy - y)
        gap = math.hypot(max(xmin - lx, 0.0, lx - xmax), max(ymin - ly, 0.0, ly - ymax))
        if lx + o.radius >= xmax and gap - o.radius <= reach:
            return True
    return False


def run_metrics(scenario: Scenario, cfg: Config, world: World, record: RunRecord) -> dict[str, Any]:
    """The metrics of one trial (see the module docstring), plus its error series."""
    truth = read_truth(record.truth_path)
    caster = RayCaster(world)
    vp = VehicleParams()
    box = vp.footprint_local()
    front = box[1]
    sp = safety_params(cfg)
    corridor = sp.half_width + sp.corridor_margin
    way_out = turn_around_length(vp.wheelbase, vp.max_steering)

    def can_go(pose: tuple[float, float, float], t: float) -> bool:
        """Some steering frees a U-turn's length from ``pose``: the car is not boxed in."""
        return free_arc(caster, pose, t, box, vp.wheelbase, vp.max_steering, way_out)

    side, desired = cfg.follower.side, cfg.follower.distance
    after = truth.t >= record.enable_time
    moving = after & (truth.speed > MOVING_SPEED) & ~truth.collided
    d = true_wall_distance(caster, truth.x[moving], truth.y[moving], truth.yaw[moving], side)
    e = d - desired
    t_e = truth.t[moving]
    stats = error_stats(t_e, e, settle_s=scenario.run.settle)

    cmd_t = np.asarray(record.commands.t, dtype=np.float64)
    cmd_v = np.asarray(record.commands.speed, dtype=np.float64)
    stops = find_stops(truth, cmd_t, cmd_v, start=record.enable_time)
    events: list[dict[str, Any]] = []
    false_stops = 0
    for ev in stops:
        clear = clearance_ahead(caster, ev.x, ev.y, ev.yaw, ev.t, front=front, half_width=corridor)
        j = int(np.clip(np.searchsorted(truth.t, ev.t_command), 0, len(truth) - 1))
        clear_cmd = clearance_ahead(
            caster,
            float(truth.x[j]),
            float(truth.y[j]),
            float(truth.yaw[j]),
            ev.t_command,
            front=front,
            half_width=corridor,
        )
        limit = stop_distance(ev.speed_at_command, sp) + FALSE_STOP_SLACK
        # Not false either when the car stopped near an [[obstacles]] entry (a person):
        # safety keeps moving_margin from things that may move, wherever the car heads.
        pose = (float(truth.x[j]), float(truth.y[j]), float(truth.yaw[j]))
        person = _person_near(world, pose, ev.t_command, box, limit + sp.moving_margin)
        false = clear_cmd > limit and not person and can_go((ev.x, ev.y, ev.yaw), ev.t)
        false_stops += int(false)
        events.append(
            {
                "t": round(ev.t, 3),
                "t_command": round(ev.t_command, 3),
                "x": round(ev.x, 3),
                "y": round(ev.y, 3),
                "clearance_m": _num(round(clear, 3)),
                "clearance_at_command_m": _num(round(clear_cmd, 3)),
                "false": bool(false),
            }
        )

    min_clear = math.inf
    next_t = -math.inf
    for i in range(len(truth)):
        t = float(truth.t[i])
        if t >= next_t:
            next_t = t + CLEARANCE_EVERY
            min_clear = min(
                min_clear,
                clearance_around(
                    caster, float(truth.x[i]), float(truth.y[i]), float(truth.yaw[i]), t, box
                ),
            )

    # The runner's own goal check (at its step) first: the last truth row may be just short.
    goal_t: float | None = record.goal_time
    if scenario.goal is not None and goal_t is None:
        inside = [
            i
            for i in range(len(truth))
            if goal_reached(scenario, float(truth.x[i]), float(truth.y[i]))
        ]
        goal_t = float(truth.t[inside[0]]) if inside else None

    stuck = 0.0
    # Until one scan period after autonomy starts, the zero the output loop still sends is
    # the wait for the first scan's command, not the controllers holding the car.
    answered = record.enable_time + 60.0 / lidar_rpm(scenario)
    standing = after & (truth.speed < MOVING_SPEED) & ~truth.collided
    next_t = -math.inf
    for k in np.flatnonzero(standing):
        i = int(k)
        t = float(truth.t[i])
        if t < next_t:
            continue
        next_t = t + CLEARANCE_EVERY
        j = int(np.searchsorted(cmd_t, t, side="right")) - 1
        if j < 0 or cmd_t[j] < answered:
            continue  # the controllers' first answer is a scan away: not yet a hold
        if cmd_v[j] != 0.0:
            continue  # commanded to move, getting going: not held
        pose = (float(truth.x[i]), float(truth.y[i]), float(truth.yaw[i]))
        if can_go(pose, t):
            stuck += CLEARANCE_EVERY
    moving_fraction = float(np.mean(truth.speed[after] > MOVING_SPEED)) if after.any() else 0.0
    capped: float | None = None
    if record.safety_states:
        st_t = np.array([s for s, _ in record.safety_states])
        dt = np.diff(st_t, append=st_t[-1])
        capped = float(
            sum(d for d, (_, st) in zip(dt, record.safety_states, strict=True) if st == "capped")
        )

    reaction: float | None = None
    t_in = path_entry_time(
        truth,
        world.obstacles,
        start=record.enable_time,
        front=front,
        half_width=corridor,
        reach=lambda v: stop_distance(v, sp),
    )
    if t_in is not None:
        zero = cmd_v == 0.0
        switch = np.flatnonzero(zero[1:] & ~zero[:-1]) + 1
        later = [float(cmd_t[k]) for k in switch if cmd_t[k] >= t_in - 1.0]
        if later:
            reaction = later[0] - t_in

    return {
        "loss_m": _num(stats.loss_m),
        "mean_abs_error_m": _num(stats.mean_abs_error_m),
        "rms_error_m": _num(stats.rms_error_m),
        "max_error_m": _num(stats.max_error_m),
        "oscillation_m": _num(stats.oscillation_m),
        "oscillation_hz": _num(stats.oscillation_hz),
        "collisions": count_collisions(truth.collided),
        "reached_goal": goal_t is not None,
        "time_to_goal_s": None if goal_t is None else goal_t - record.enable_time,
        "stops": len(stops),
        "stop_events": events,
        "false_stops": false_stops,
        "min_clearance_m": _num(min_clear),
        "reaction_time_s": reaction,
        "stuck_s": round(stuck, 3),
        "moving_fraction": round(moving_fraction, 4),
        "safety_stops": dict(Counter(reason for _, reason in record.safety_stops)),
        "time_capped_s": None if capped is None else round(capped, 3),
        "error_samples": int(stats.samples),
        "_series": (t_e, e),
    }


def check_expect(scenario: Scenario, m: dict[str, Any]) -> list[str]:
    """Why one trial fails its ``[expect]`` (empty when it passes)."""
    x = scenario.expect
    why: list[str] = []

    def over(key: str, limit: float | None) -> None:
        if limit is None:
            return
        v = m.get(key)
        if v is None:
            why.append(f"{key} is not available (limit {limit:g})")
        elif v > limit:
            why.append(f"{key} {v:.3f} > {limit:g}")

    over("loss_m", x.max_loss)
    over("max_error_m", x.max_error)
    over("reaction_time_s", x.max_reaction_time)
    over("stuck_s", x.max_stuck)
    if x.min_moving is not None and m["moving_fraction"] < x.min_moving:
        why.append(f"moving_fraction {m['moving_fraction']:.3f} < {x.min_moving:g}")
    if m["collisions"] > x.collisions:
        why.append(f"collisions {m['collisions']} > {x.collisions}")
    if m["false_stops"] > x.false_stops:
        why.append(f"false_stops {m['false_stops']} > {x.false_stops}")
    if x.max_stops is not None and m["stops"] > x.max_stops:
        why.append(f"stops {m['stops']} > {x.max_stops}")
    if x.must_stop and (m["stops"] == 0 or m["collisions"] > 0):
        why.append("must_stop: the car did not come to rest short of the obstacle")
    if scenario.reach_goal_expected and not m["reached_goal"]:
        why.append(f"did not reach the goal within {scenario.run.timeout:g} s")
    return why


def aggregate(per_trial: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Trial means and standard deviations of every metric (``reached_goal``: the fraction)."""
    means: dict[str, Any] = {}
    stds: dict[str, Any] = {}
    for name in METRIC_NAMES:
        vals = [t.get(name) for t in per_trial]
        nums = [float(v) if v is not None else None for v in vals]
        mu, sd = mean_std(nums)
        means[name] = mu
        stds[name] = sd
    return means, stds
