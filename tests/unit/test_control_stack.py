"""ControlStack wiring: the sectors it asks the assembler for."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_host.config import default_sim_config
from firmware_host.control_stack import SAFETY_SECTOR, ControlStack, follower_params


def test_safety_sector_covers_the_parallax_of_near_points() -> None:
    cfg = default_sim_config()
    stack = ControlStack(cfg)
    lo, hi = stack.sectors[SAFETY_SECTOR]
    cone_lo, cone_hi = stack.safety.cone
    mx, my = cfg.lidar.mount_x, cfg.lidar.mount_y
    # Every point the sensor can return (range >= range_min from the sensor) whose
    # robot-frame angle lies in the cone must have a robot-frame-equivalent sensor
    # bearing (its direction from the sensor) inside the requested sector.
    for r in np.linspace(cfg.lidar.range_min, 5.0, 50):
        for psi in np.linspace(-math.pi, math.pi, 721):  # bearing from the sensor
            x, y = mx + r * math.cos(psi), my + r * math.sin(psi)
            robot_angle = math.atan2(y, x)
            if cone_lo <= robot_angle <= cone_hi:
                assert lo - 1e-9 <= psi <= hi + 1e-9, (r, math.degrees(psi))
    assert lo < cone_lo and hi > cone_hi


def test_safety_plans_for_cruise_speed_while_autonomy_is_enabled() -> None:
    from firmware_host.arbiter import NAVIGATION

    cfg = default_sim_config()
    stack = ControlStack(cfg)
    assert stack.commanded_speed(0.0) == 0.0  # autonomy off, nothing sent
    stack.arbiter.set_gate(NAVIGATION, True, 0.0, "RB")
    # No live navigation command yet (it lapsed, or none came): still the cruise speed.
    assert stack.commanded_speed(0.0) == cfg.follower.speed


def test_safety_caps_navigation_and_its_stop_holds_the_wheels() -> None:
    from control.messages import Drive, LaserScan
    from firmware_host.arbiter import NAVIGATION, SAFETY

    cfg = default_sim_config()
    stack = ControlStack(cfg)
    stack.arbiter.set_gate(NAVIGATION, True, 0.0, "RB")
    n = 720
    inc = 2 * math.pi / n
    angles = -math.pi + inc * np.arange(n)

    def post(x: float, t: float) -> LaserScan:
        # A wall across the path x m ahead of the robot origin, nothing else.
        with np.errstate(divide="ignore"):
            r = np.where(np.abs(angles) < 0.6, x / np.cos(angles), np.inf)
        return LaserScan(-math.pi, inc, r, t, t, t, range_min=0.1, range_max=30.0)

    nav = Drive(2.0, 0.05)
    stack.arbiter.submit(NAVIGATION, nav, 0.0)
    stack.on_cone_scan(post(20.0, 0.0), 0.0, 0.0, True)
    assert stack.output(0.0)[0].requested == nav  # nothing near: no cap
    t = 0.02
    stack.arbiter.submit(NAVIGATION, nav, t)
    status = stack.on_cone_scan(post(2.2, t), t, 0.5, True)
    out, _ = stack.output(t)
    assert status.state.value == "capped"
    assert out.active == NAVIGATION and out.requested.speed == status.speed_cap < nav.speed
    assert out.requested.steering == nav.steering
    # Within the stop distance: safety's zero wins, unsmoothed, the wheels held where they are.
    t = 0.04
    stack.arbiter.submit(NAVIGATION, Drive(2.0, 0.3), t)
    held = stack.arbiter.last_output.steering
    status = stack.on_cone_scan(post(0.9, t), t, 1.5, True)
    out, _ = stack.output(t)
    assert status.is_stop and out.active == SAFETY and out.urgent
    assert out.requested == Drive(0.0, held) and held != 0.3


def test_the_followers_steering_reach_comes_from_the_servo_clamp() -> None:
    # The shipped gains: servo = 0.5304 - 1.2135 delta, clamped to [0.15, 0.85].
    p = follower_params(default_sim_config())
    assert p.reach_left == pytest.approx((0.5304 - 0.15) / 1.2135)
    assert p.reach_right == pytest.approx((0.85 - 0.5304) / 1.2135)
