"""The kinematic bicycle's arc: where a constant command takes the rear axle.

A leaf module (``math`` only), like ``control.messages``: the follower moves its last
wall along the car's last arc, and the simulated car predicts its pose the same way, so
the arc is written once.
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
