"""The kinematic bicycle's arc: where a constant command takes the rear axle.

The follower's model of the car: it moves its last wall along the last command's arc.
The simulated car integrates its own kinematics (``drivers.sim.vehicle``) and does not
use this: the plant and the controller's model of it stay independent, so an error in
the model shows in the simulation instead of agreeing with itself by construction.
"""

from __future__ import annotations

import math


def arc_move(distance: float, curvature: float) -> tuple[float, float, float]:
    """``(dx, dy, dyaw)``: the rear axle's move, in the frame it starts in (x forward,
    y left), after ``distance`` m along an arc of ``curvature`` (1/m, left positive)."""
    dyaw = distance * curvature
    if abs(dyaw) <= 1e-9:
        return distance, 0.0, dyaw
    return math.sin(dyaw) / curvature, (1.0 - math.cos(dyaw)) / curvature, dyaw


__all__ = ["arc_move"]
