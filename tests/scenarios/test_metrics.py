"""Scenario metrics on synthetic truth with known answers."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_host.scenarios.metrics import aggregate, check_expect, run_metrics
from firmware_host.scenarios.record import CommandLog, RunRecord
from firmware_host.scenarios.schema import parse_scenario
from firmware_host.scenarios.setup import build_world, runtime_config

FRONT = 0.4375  # the simulated car's front edge ahead of the rear axle (VehicleParams)


def write_truth(
    path: Path, t: Any, x: Any, y: Any, yaw: Any, speed: Any, collided: Any = None
) -> None:
    path.mkdir(parents=True, exist_ok=True)
    n = len(t)
    col = np.zeros(n) if collided is None else np.asarray(collided)
    with (path / "truth.csv").open("w") as f:
        f.write("t,x,y,yaw,speed,steering,collided\n")
        for i in range(n):
            f.write(
                f"{t[i]:.6f},{x[i]:.6f},{y[i]:.6f},{yaw[i]:.6f},{speed[i]:.6f},0,{int(col[i])}\n"
            )


def scenario(**extra: Any) -> Any:
    raw = {
        "name": "synthetic",
        # A long straight wall on the right (y = -1) and one far on the left.
        "world": {"walls": [[-10.0, -1.0, 200.0, -1.0], [-10.0, 4.0, 200.0, 4.0]]},
        "follower": {"side": "right", "distance": 1.0, "speed": 1.0},
        "run": {"settle": 0.0, "enable_at": 0.0},
    }
    raw.update(extra)
    return parse_scenario(raw, "synthetic.toml")


def record(
    tmp: Path,
    commands: CommandLog | None = None,
    goal_time: float | None = None,
    enable_time: float = 0.0,
) -> RunRecord:
    return RunRecord(
        "synthetic",
        0,
        1,
        "lockstep",
        tmp,
        commands or CommandLog(),
        enable_time,
        goal_time=goal_time,
    )


def compute(
    sc: Any, tmp: Path, commands: CommandLog | None = None, enable_time: float = 0.0
) -> dict[str, Any]:
    rec = record(tmp, commands, enable_time=enable_time)
    return run_metrics(sc, runtime_config(sc), build_world(sc), rec)


def test_error_metrics_of_a_sinusoidal_weave(tmp_path: Path) -> None:
    # The car weaves about the desired line: d = 1 + 0.1 sin(2 pi 0.5 t), parallel to the wall.
    t = np.arange(0.0, 20.0, 0.01)
    e = 0.1 * np.sin(2 * math.pi * 0.5 * t)
    write_truth(tmp_path, t, t, -1.0 + 1.0 + e, np.zeros_like(t), np.ones_like(t))
    m = compute(scenario(), tmp_path)
    assert m["loss_m"] == pytest.approx(0.2 / math.pi, rel=0.01)  # mean |0.1 sin| = 0.2/pi
    assert m["mean_abs_error_m"] == m["loss_m"]
    assert m["rms_error_m"] == pytest.approx(0.1 / math.sqrt(2), rel=0.01)
    assert m["max_error_m"] == pytest.approx(0.1, abs=1e-3)
    assert m["oscillation_m"] == pytest.approx(0.2, abs=0.005)
    assert m["oscillation_hz"] == pytest.approx(0.5, abs=0.06)
    assert m["collisions"] == 0 and m["stops"] == 0 and m["false_stops"] == 0
    # The footprint (0.3 m wide) centred 1 m +- 0.1 m from the wall: 0.85 - 0.1 at closest.
    assert m["min_clearance_m"] == pytest.approx(0.75, abs=0.02)
    assert m["reaction_time_s"] is None


def test_collisions_count_contacts(tmp_path: Path) -> None:
    t = np.arange(0.0, 1.0, 0.1)
    col = [0, 1, 1, 0, 0, 1, 0, 0, 1, 1]
    write_truth(tmp_path, t, t, np.zeros_like(t), np.zeros_like(t), np.ones_like(t), col)
    assert compute(scenario(), tmp_path)["collisions"] == 3


def braking_run(tmp: Path) -> tuple[Any, CommandLog]:
    """1 m/s along y = 0, zero command at t = 4.0, stopped (4 m/s^2) by t = 4.25."""
    t = np.arange(0.0, 8.0, 0.01)
    v = np.where(t < 4.0, 1.0, np.maximum(0.0, 1.0 - 4.0 * (t - 4.0)))
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.01)])
    write_truth(tmp, t, x, np.zeros_like(t), np.zeros_like(t), v)
    cmd = CommandLog()
    for tc in np.arange(0.0, 8.0, 0.02):
        cmd.add(float(tc), "rpm", 1.0 if tc < 4.0 else 0.0, 0.0)
    return x, cmd


def test_stop_in_front_of_an_obstacle(tmp_path: Path) -> None:
    x, cmd = braking_run(tmp_path)
    x_rest = float(x[-1])  # 4.125 m
    # A person whose near side is 0.2 m ahead of the stopped car's front.
    ob_x = x_rest + FRONT + 0.2 + 0.25
    sc = scenario(obstacles=[{"radius": 0.25, "x": ob_x, "y": 0.0}])
    m = compute(sc, tmp_path, cmd)
    assert m["stops"] == 1
    ev = m["stop_events"][0]
    assert ev["t_command"] == pytest.approx(4.0, abs=0.02)
    assert ev["t"] == pytest.approx(4.25, abs=0.02)
    assert ev["clearance_m"] == pytest.approx(0.2, abs=0.01)
    assert m["false_stops"] == 0  # the person was 0.325 m ahead at the command: within reach
    # Reaction: the person enters the path within the stop distance at 1 m/s
    # (1/8 + 0.1 + 0.25 = 0.475 m from the front) when x = t = ob_x - 0.25 - FRONT - 0.475.
    t_in = ob_x - 0.25 - FRONT - 0.475
    assert t_in == pytest.approx(3.85, abs=0.01)
    assert m["reaction_time_s"] == pytest.approx(4.0 - t_in, abs=0.02)
    assert check_expect(sc, m) == []


def test_stop_with_nothing_ahead_is_false(tmp_path: Path) -> None:
    _x, cmd = braking_run(tmp_path)
    sc = scenario(expect={"must_stop": True})
    m = compute(sc, tmp_path, cmd)
    assert m["stops"] == 1 and m["false_stops"] == 1
    assert m["stop_events"][0]["clearance_m"] is None  # nothing ahead in the corridor at all
    assert any("false_stops" in w for w in check_expect(sc, m))
    # At rest from t = 4.25 to the end with a free road ahead, commanded to stand: stuck.
    assert m["stuck_s"] == pytest.approx(8.0 - 4.25, abs=0.15)


def test_a_person_beside_the_straight_corridor_within_the_berth_excuses_a_stop(
    tmp_path: Path,
) -> None:
    # At the zero command (front at x = 4.4375) a person stands 0.5 m ahead and 1.1 m to
    # the left: outside the straight corridor widened by the berth (0.2 + 0.5 + 0.25 m),
    # but 0.82 m from the footprint, within the stop distance (0.725 m) plus the berth.
    # Safety keeps that berth on whatever arc the car steers: not a false stop.
    _x, cmd = braking_run(tmp_path)
    near = scenario(obstacles=[{"radius": 0.25, "x": 4.0 + FRONT + 0.5, "y": 1.1}])
    assert compute(near, tmp_path, cmd)["false_stops"] == 0
    # 3 m to the side it excuses nothing.
    far = scenario(obstacles=[{"radius": 0.25, "x": 4.0 + FRONT + 0.5, "y": 3.0}])
    assert compute(far, tmp_path, cmd)["false_stops"] == 1


def test_stop_before_a_dead_end_is_not_false(tmp_path: Path) -> None:
    # A 2.4 m corridor closed 0.85 m ahead of the stopped car's front. The clearance at the
    # zero command (0.975 m) is more than the stop distance at 1 m/s plus the slack
    # (0.725 m), and the tightest turn (0.72 m past the front) would miss the end wall, but
    # no steering frees a U-turn's length (the car's needs 2.3 m of width): the car, which
    # never reverses, had nowhere to go. Not a false stop, and not stuck.
    x, cmd = braking_run(tmp_path)
    end = float(x[-1]) + FRONT + 0.85
    walls = [[-10.0, -1.2, end, -1.2], [-10.0, 1.2, end, 1.2], [end, -1.2, end, 1.2]]
    sc = scenario(world={"walls": walls}, expect={"must_stop": True})
    m = compute(sc, tmp_path, cmd)
    assert m["stops"] == 1
    ev = m["stop_events"][0]
    assert ev["clearance_at_command_m"] == pytest.approx(0.975, abs=0.01)
    assert m["false_stops"] == 0 and not ev["false"]
    assert m["stuck_s"] == 0.0
    assert check_expect(sc, m) == []


def test_stop_before_a_wall_it_can_turn_away_from_is_false(tmp_path: Path) -> None:
    # The same stop, but the end wall stands across an open room (walls 6 m to each side):
    # the car could have turned away on a free arc, so stopping there hinders it.
    x, cmd = braking_run(tmp_path)
    end = float(x[-1]) + FRONT + 0.85
    walls = [[-10.0, -6.0, end, -6.0], [-10.0, 6.0, end, 6.0], [end, -6.0, end, 6.0]]
    sc = scenario(world={"walls": walls})
    m = compute(sc, tmp_path, cmd)
    assert m["stops"] == 1 and m["false_stops"] == 1
    assert m["stuck_s"] == pytest.approx(8.0 - 4.25, abs=0.15)


def test_goal_and_expectations(tmp_path: Path) -> None:
    t = np.arange(0.0, 10.0, 0.01)
    write_truth(tmp_path, t, t, np.zeros_like(t), np.zeros_like(t), np.ones_like(t))
    sc = scenario(goal={"x": 6.0, "y": 0.0, "radius": 0.5}, expect={"max_loss": 0.001})
    m = compute(sc, tmp_path)
    assert m["reached_goal"] and m["time_to_goal_s"] == pytest.approx(5.5, abs=0.011)
    assert m["loss_m"] == pytest.approx(0.0, abs=1e-3)
    far = scenario(goal={"x": 60.0, "y": 0.0}, run={"timeout": 10.0})
    m2 = compute(far, tmp_path)
    assert not m2["reached_goal"] and m2["time_to_goal_s"] is None
    assert any("goal" in w for w in check_expect(far, m2))


def test_aggregate_mean_and_std_ignore_missing() -> None:
    trials = [
        {"loss_m": 0.1, "collisions": 0, "reached_goal": True, "reaction_time_s": None},
        {"loss_m": 0.3, "collisions": 2, "reached_goal": False, "reaction_time_s": 0.2},
    ]
    means, stds = aggregate(trials)
    assert means["loss_m"] == pytest.approx(0.2) and stds["loss_m"] == pytest.approx(0.1)
    assert means["collisions"] == 1.0 and means["reached_goal"] == 0.5
    assert means["reaction_time_s"] == pytest.approx(0.2) and stds["reaction_time_s"] == 0.0
    assert means["time_to_goal_s"] is None


def test_moving_fraction_counts_the_time_after_the_start_and_fails_min_moving(
    tmp_path: Path,
) -> None:
    # Enabled at 1 s, driving 1-7 s, then standing to 10 s: moving 6 of the 9 s after it.
    t = np.arange(0.0, 10.0, 0.02)
    speed = np.where((t >= 1.0) & (t < 7.0), 1.0, 0.0)
    x = np.cumsum(speed) * 0.02
    write_truth(tmp_path, t, x, np.zeros_like(t), np.zeros_like(t), speed)
    sc = scenario(run={"settle": 0.0, "enable_at": 1.0}, expect={"min_moving": 0.95})
    rec = record(tmp_path)
    rec.enable_time = 1.0
    rec.safety_stops = [(7.0, "obstacle"), (8.0, "no_path"), (9.0, "obstacle")]
    m = run_metrics(sc, runtime_config(sc), build_world(sc), rec)
    assert m["moving_fraction"] == pytest.approx(6.0 / 9.0, abs=0.01)
    assert m["safety_stops"] == {"obstacle": 2, "no_path": 1}
    assert any(w.startswith("moving_fraction") for w in check_expect(sc, m))
    lenient = scenario(run={"settle": 0.0, "enable_at": 1.0}, expect={"min_moving": 0.6})
    assert not any(w.startswith("moving_fraction") for w in check_expect(lenient, m))


def test_the_wait_for_the_first_command_after_enable_is_not_stuck(tmp_path: Path) -> None:
    # Autonomy starts at 0.5 s; the output loop's brake goes on until the first scan's
    # command at 0.56 s (a 10 Hz scan: due by 0.6 s); the car gets going at 0.6 s.
    t = np.arange(0.0, 4.0, 0.02)
    v = np.where(t < 0.6, 0.0, 1.0)
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.02)])
    write_truth(tmp_path, t, x, np.zeros_like(t), np.zeros_like(t), v)
    cmd = CommandLog()
    for tc in np.arange(0.02, 0.56, 0.02):  # the output loop's zero, also after 0.5
        cmd.add(float(tc), "brake", 0.0, 0.0)
    for tc in np.arange(0.56, 4.0, 0.04):
        cmd.add(float(tc), "rpm", 1.0, 0.0)
    assert compute(scenario(), tmp_path, cmd, enable_time=0.5)["stuck_s"] == 0.0
    # A controller that answers with zeros until 1 s: from its first answer, a stand.
    v = np.where(t < 1.0, 0.0, 1.0)
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.02)])
    write_truth(tmp_path, t, x, np.zeros_like(t), np.zeros_like(t), v)
    cmd = CommandLog()
    for tc in np.arange(0.02, 4.0, 0.04):
        cmd.add(float(tc), "brake" if tc < 0.5 else "rpm", 0.0 if tc < 0.96 else 1.0, 0.0)
    assert compute(scenario(), tmp_path, cmd, enable_time=0.5)["stuck_s"] == pytest.approx(
        0.4, abs=0.15
    )
