"""Scripted obstacle motion: static, waypoints, oscillation."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sim.obstacles import Obstacle, obstacle_arrays


def test_static_obstacle_stays_put() -> None:
    ob = Obstacle(radius=0.04, height=0.25, x=1.0, y=-2.0)
    assert ob.position(0.0) == (1.0, -2.0)
    assert ob.position(123.4) == (1.0, -2.0)


def test_waypoints_interpolate_and_hold_at_the_ends() -> None:
    ob = Obstacle(radius=0.25, path=[(1.0, 0.0, -3.0), (3.0, 0.0, 1.0), (4.0, 2.0, 1.0)])
    assert ob.position(0.0) == (0.0, -3.0)  # before the first waypoint: waiting
    assert ob.position(2.0) == pytest.approx((0.0, -1.0))  # walking in at 2 m/s
    assert ob.position(3.5) == pytest.approx((1.0, 1.0))
    assert ob.position(10.0) == (2.0, 1.0)  # after the last: stays


def test_oscillation_dances_across_its_axis() -> None:
    ob = Obstacle(radius=0.3, x=5.0, y=0.0, oscillate=(0.8, 2.0, math.pi / 2))
    assert ob.position(0.0) == pytest.approx((5.0, 0.0))
    assert ob.position(0.5) == pytest.approx((5.0, 0.8))  # a quarter period: full left
    assert ob.position(1.5) == pytest.approx((5.0, -0.8))
    assert ob.position(2.0) == pytest.approx((5.0, 0.0), abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(t=st.floats(-10.0, 20.0), amp=st.floats(0.0, 2.0), period=st.floats(0.1, 5.0))
def test_oscillation_on_a_path_stays_within_amplitude(t: float, amp: float, period: float) -> None:
    plain = Obstacle(radius=0.2, path=[(0.0, 0.0, 0.0), (10.0, 10.0, 0.0)])
    dancing = Obstacle(
        radius=0.2, path=[(0.0, 0.0, 0.0), (10.0, 10.0, 0.0)], oscillate=(amp, period, 1.0)
    )
    px, py = plain.position(t)
    dx, dy = dancing.position(t)
    assert math.hypot(dx - px, dy - py) <= amp + 1e-9


@pytest.mark.parametrize(
    "kwargs",
    [
        {"radius": 0.0},
        {"radius": 0.1, "height": 0.0},
        {"radius": 0.1, "path": [(1.0, 0.0, 0.0), (1.0, 1.0, 1.0)]},
        {"radius": 0.1, "oscillate": (1.0, 0.0, 0.0)},
    ],
)
def test_invalid_obstacles_are_rejected(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        Obstacle(**kwargs)  # type: ignore[arg-type]


def test_obstacle_arrays() -> None:
    obs = [Obstacle(0.1, 0.5, x=1.0, y=2.0), Obstacle(0.2, 1.0, path=[(0, 0, 0), (1, 1, 0)])]
    centres, radii, heights = obstacle_arrays(obs, 0.5)
    assert centres.tolist() == [[1.0, 2.0], [0.5, 0.0]]
    assert radii.tolist() == [0.1, 0.2]
    assert heights.tolist() == [0.5, 1.0]
    assert obstacle_arrays([], 0.0)[0].shape == (0, 2)
