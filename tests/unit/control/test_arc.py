"""The bicycle's arc (control.arc), the follower's model of where a command takes the car."""

from __future__ import annotations

import math

import pytest

from control.arc import arc_move


def test_a_straight_move() -> None:
    assert arc_move(1.5, 0.0) == (1.5, 0.0, 0.0)


@pytest.mark.parametrize("kappa", [2.0, -2.0])
def test_a_quarter_circle_ends_one_radius_ahead_and_aside(kappa: float) -> None:
    r = 1.0 / abs(kappa)
    dx, dy, dyaw = arc_move(0.5 * math.pi * r, kappa)
    assert dx == pytest.approx(r)
    assert dy == pytest.approx(math.copysign(r, kappa))
    assert dyaw == pytest.approx(math.copysign(0.5 * math.pi, kappa))


def test_a_tiny_curvature_is_the_straight_line_limit() -> None:
    dx, dy, _ = arc_move(2.0, 1e-12)
    assert dx == pytest.approx(2.0) and dy == pytest.approx(0.0, abs=1e-9)
