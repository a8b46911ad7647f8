"""The PD follower: signs on each side, timing from stamps, options, no estimate."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from control.follower import FollowerParams, WallFollower, scheduled_speed
from control.messages import Drive
from control.scan_filter import side_sector_angles
from control.wall_fit import WallLine

from .synth import Segment, corner, make_scan, rotated_wall, scan_from_ranges, wall

SIDES = [("left", 1.0), ("right", -1.0)]


def _steer(side: str, segments: list[Segment], **kw: float | str) -> float:
    f = WallFollower(FollowerParams(side=side, **kw))  # type: ignore[arg-type]
    d = f.update(make_scan(segments, noise=0.005))
    assert d is not None
    return d.steering


def _line(side: str, distance: float, m: float = 0.0, stamp: float = 0.0) -> WallLine:
    s = 1.0 if side == "left" else -1.0
    b = s * distance * math.sqrt(1 + m * m)
    nrm = math.hypot(m, 1.0)
    nx, ny = -m / nrm * s, 1 / nrm * s
    return WallLine(m, b, distance, nx, ny, 100, 100, 0.0, "lsq", stamp)


@pytest.mark.parametrize("fit", ["lsq", "huber", "ransac"])
def test_right_wall_too_close_steers_left(fit: str) -> None:
    assert _steer("right", [wall(-0.6)], fit=fit) > 0.1  # too close: left, away
    assert _steer("right", [wall(-1.5)], fit=fit) < -0.1  # too far: right, toward


@pytest.mark.parametrize("fit", ["lsq", "huber", "ransac"])
def test_left_wall_too_close_steers_right(fit: str) -> None:
    assert _steer("left", [wall(0.6)], fit=fit) < -0.1
    assert _steer("left", [wall(1.5)], fit=fit) > 0.1


@pytest.mark.parametrize(("side", "y"), SIDES)
def test_at_the_set_point_and_parallel_steers_straight(side: str, y: float) -> None:
    assert _steer(side, [wall(y)], fit="lsq") == pytest.approx(0.0, abs=0.02)


@pytest.mark.parametrize(("side", "y"), SIDES)
def test_angled_toward_the_wall_steers_away(side: str, y: float) -> None:
    s = 1.0 if side == "left" else -1.0
    toward = math.radians(15.0) * s  # yawed toward the followed wall
    # kslope alone (kp = kd = 0) isolates the slope term's sign.
    st = _steer(side, [rotated_wall(y, toward)], kp=0.0, kd=0.0)
    assert st * s < 0  # away from the wall
    st = _steer(side, [rotated_wall(y, -toward)], kp=0.0, kd=0.0)
    assert st * s > 0  # yawed away: back toward the wall
    # With the report's gains too (the distance is still at the set point).
    assert _steer(side, [rotated_wall(y, toward)]) * s < 0


@pytest.mark.parametrize("fit", ["lsq", "huber", "ransac"])
@pytest.mark.parametrize(("side", "y"), SIDES)
def test_turns_away_from_the_followed_side_at_a_corner(fit: str, side: str, y: float) -> None:
    s = 1.0 if side == "left" else -1.0
    st = _steer(side, corner(side, 1.0), fit=fit)
    assert st * s < -0.1


def test_formula_and_error_rate_from_stamps() -> None:
    p = FollowerParams(side="right", kp=2.9, kd=2.0, kslope=0.1, max_steering=10.0)
    f = WallFollower(p)
    d0 = f.step(_line("right", 1.0, 0.05, stamp=10.0))
    # sigma = -1 on the right: steering = -(kp e + kd e_dot) + kslope m.
    assert d0.steering == pytest.approx(0.1 * 0.05)
    d1 = f.step(_line("right", 1.1, 0.05, stamp=10.1))
    assert f.error_rate == pytest.approx(1.0)
    assert d1.steering == pytest.approx(-(2.9 * 0.1 + 2.0 * 1.0) + 0.005)
    # Same change of error over twice the time: half the rate.
    g = WallFollower(p)
    g.step(_line("right", 1.0, stamp=0.0))
    g.step(_line("right", 1.1, stamp=0.2))
    assert g.error_rate == pytest.approx(0.5)
    left = WallFollower(FollowerParams(side="left", max_steering=10.0))
    left.step(_line("left", 1.0, -0.2, stamp=0.0))
    d = left.step(_line("left", 1.1, -0.2, stamp=0.1))
    assert d.steering == pytest.approx(2.9 * 0.1 + 2.0 * 1.0 - 0.02)


def test_a_gap_or_a_repeated_stamp_resets_the_derivative() -> None:
    f = WallFollower(FollowerParams(side="left", max_gap=0.5))
    f.step(_line("left", 1.0, stamp=0.0))
    f.step(_line("left", 1.2, stamp=1.0))  # 1 s later: too long to difference
    assert f.error_rate == 0.0
    f.step(_line("left", 1.3, stamp=1.0))  # same stamp: no rate
    assert f.error_rate == 0.0
    f.step(_line("left", 1.2, stamp=1.1))
    assert f.error_rate == pytest.approx(-1.0)


def test_no_estimate_returns_none_and_counts() -> None:
    f = WallFollower(FollowerParams(side="right"))
    garbage = scan_from_ranges(
        np.full(1440, np.inf), angle_min=-math.pi, angle_increment=2 * math.pi / 1440
    )
    assert f.update(garbage) is None
    assert f.update(make_scan([wall(-1.0)])) is not None
    assert f.update(garbage) is None
    assert f.no_estimate == 2
    assert f.estimates == 1
    assert f.sector == side_sector_angles("right")


def test_steering_is_bounded() -> None:
    f = WallFollower(FollowerParams(side="left", max_steering=0.2))
    d = f.update(make_scan([wall(0.3)]))
    assert d is not None and d.steering == -0.2
    assert f.saturated == 1


def test_integral_winds_up_to_its_limit_only() -> None:
    p = FollowerParams(side="left", kp=0.0, kd=0.0, kslope=0.0, ki=1.0, integral_limit=0.3)
    f = WallFollower(p)
    for k in range(40):
        f.step(_line("left", 1.1, stamp=0.1 * k))
    assert f.integral == pytest.approx(0.3)
    d = f.step(_line("left", 1.1, stamp=4.0))
    assert d.steering == pytest.approx(0.3)
    # Saturated output: no further integration in that direction.
    g = WallFollower(FollowerParams(side="left", kp=10.0, ki=1.0, max_steering=0.1))
    for k in range(10):
        g.step(_line("left", 1.5, stamp=0.1 * k))
    assert g.integral == 0.0
    # Off by default.
    h = WallFollower(FollowerParams(side="left"))
    for k in range(10):
        h.step(_line("left", 1.1, stamp=0.1 * k))
    assert h.integral == 0.0


def test_speed_schedules() -> None:
    none = FollowerParams(speed=2.0, min_speed=0.5)
    assert scheduled_speed(0.3, none) == 2.0
    st = FollowerParams(speed=2.0, min_speed=0.5, speed_schedule="steering", max_steering=0.4)
    assert scheduled_speed(0.0, st) == 2.0
    assert scheduled_speed(0.2, st) == pytest.approx(1.25)
    assert scheduled_speed(-0.4, st) == pytest.approx(0.5)
    cv = FollowerParams(
        speed=3.0, min_speed=0.5, speed_schedule="curvature", wheelbase=0.325, lateral_accel=2.0
    )
    assert scheduled_speed(0.0, cv) == 3.0
    kappa = math.tan(0.1) / 0.325
    assert scheduled_speed(0.1, cv) == pytest.approx(math.sqrt(2.0 / kappa))
    assert scheduled_speed(0.34, cv) >= 0.5
    speeds = [scheduled_speed(s, cv) for s in np.linspace(0, 0.34, 20)]
    assert all(a >= b for a, b in itertools.pairwise(speeds))
    f = WallFollower(FollowerParams(side="left", speed=2.0, speed_schedule="steering"))
    d = f.update(make_scan([wall(0.5)]))
    assert isinstance(d, Drive) and 0.5 <= d.speed < 2.0


def test_params_are_validated() -> None:
    with pytest.raises(ValueError):
        FollowerParams(side="middle")
    with pytest.raises(ValueError):
        FollowerParams(fit="spline")
    with pytest.raises(ValueError):
        FollowerParams(speed_schedule="fast")


def _normal_line(nx: float, ny: float, c: float, stamp: float = 0.0, res: float = 0.0) -> WallLine:
    n = math.hypot(nx, ny)
    nx, ny = nx / n, ny / n
    m = -nx / ny if abs(ny) > 1e-9 else -math.copysign(100.0, nx)
    return WallLine(m, c / ny if abs(ny) > 1e-9 else 0.0, c, nx, ny, 100, 100, res, "huber", stamp)


def test_turns_away_from_a_front_wall_the_line_rotated_onto() -> None:
    # sharp_right_v0.5_d0.5 (seed suite): following the right (outer) wall at 0.5 m into
    # the hallway's left corner, the line rotated onto the front wall (slope 1.1 at
    # d = 1.38 m, then nx = 0.99, m = -8.4 at d = 1.89 m): the report's law read d as a
    # lateral distance, "too far", and turned hard RIGHT into the corner.
    p = FollowerParams(side="right", distance=0.5, speed=0.5)
    for nx, ny, c in ((0.746, -0.666, 1.377), (0.99, 0.12, 1.89), (0.97, -0.24, 1.2)):
        f = WallFollower(p)
        f.side_support = True  # the followed wall is beside the car (concave corner)
        d = f.step(_normal_line(nx, ny, c))
        assert d.steering > 0.1, (nx, ny, c, d.steering)  # left: away from the right wall
    # Mirror: the left follower turns right.
    f = WallFollower(FollowerParams(side="left", distance=0.5, speed=0.5))
    assert f.step(_normal_line(0.99, -0.12, 1.89)).steering < -0.1


def test_turns_into_a_corner_early_enough_from_a_scan() -> None:
    # The right wall at 0.5 m meets a front wall 1.5 m ahead of the robot origin: to end
    # up 0.5 m from it the car (tightest radius 0.325 / tan(0.34) = 0.92 m) must be
    # turning left at full lock by now (0.5 + 0.92 = 1.42 m). The report's law still
    # turned right here (the blended line's d is "too far").
    for speed in (0.5, 1.0):
        f = WallFollower(FollowerParams(side="right", distance=0.5, speed=speed))
        d = f.update(make_scan(corner("right", 1.5, 0.5), noise=0.005, range_min=0.4))
        assert d is not None and f.side_support
        assert d.steering == pytest.approx(f.params.max_steering), speed


def test_past_an_outside_corner_turns_toward_the_followed_side() -> None:
    # sharp_left_v0.5_d1: the followed (inner) wall turned away and only the next
    # corridor's far wall is seen, 2 m ahead: no wall beside the car, so the steep-line
    # rules are off and the car keeps turning toward the followed side.
    f = WallFollower(FollowerParams(side="left", distance=1.0, speed=0.5))
    far_wall = [((2.0, -0.5), (2.0, 4.0))]
    d = f.update(make_scan(far_wall, noise=0.005, range_min=0.4))
    assert d is not None and f.side_support is False
    assert d.steering > 0.1
    # A wall ahead whose foot is on the other side (chi beyond 110 deg): turn away from
    # it, toward the followed side, even with the wall beside the car.
    g = WallFollower(FollowerParams(side="left", distance=0.5, speed=1.0))
    g.side_support = True
    assert g.step(_normal_line(0.825, -0.566, 1.3)).steering > 0.1


def test_a_blended_line_holds_the_last_command_and_rates_are_bounded() -> None:
    f = WallFollower(FollowerParams(side="left", distance=0.5, speed=1.0))
    first = f.step(_normal_line(0.0, 1.0, 0.6, stamp=0.0))
    # RMS residual 1 m past an outside corner (no wall beside): two walls blended.
    f.side_support = False
    assert f.step(_normal_line(0.7, -0.7, 0.57, stamp=0.1, res=1.0)) is first
    assert f.held == 1
    # With the wall beside the car (a person by it spoils the fit) it is not held.
    f.side_support = True
    assert f.step(_normal_line(0.7, -0.7, 0.57, stamp=0.15, res=1.0)) is not first
    assert f.held == 1
    # A line jump of 1 m in 0.1 s is not motion: the rate is bounded by 1.5 v + 0.1.
    f.step(_normal_line(0.0, 1.0, 1.6, stamp=0.2))
    assert f.error_rate == pytest.approx(1.6)
