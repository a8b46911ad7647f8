"""ControlStack wiring: the sectors it asks the assembler for."""

from __future__ import annotations

import math

import numpy as np

from firmware_host.config import default_sim_config
from firmware_host.control_stack import SAFETY_SECTOR, ControlStack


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
