"""The follower: both laws' signs on each side, the report PD's timing and options,
pursuit's geometry (corners, gaps, holes), no estimate."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from control.follower import (
    FollowerParams,
    WallFollower,
    approach_angle,
    approach_length,
    drivable,
    fitting_approach,
    level_radius,
    lookahead,
    path_length,
    scheduled_speed,
    sector_angles,
)
from control.messages import Drive
from control.road import RoadParams, followed_pieces
from control.scan_filter import side_sector_angles
from control.wall_fit import WallLine

from .synth import Segment, box, corner, make_scan, rotated_wall, scan_from_ranges, wall

SIDES = [("left", 1.0), ("right", -1.0)]


def _steer(side: str, segments: list[Segment], **kw: float | str) -> float:
    kw.setdefault("law", "report")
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
def test_report_law_turns_away_from_the_followed_side_at_a_corner(
    fit: str, side: str, y: float
) -> None:
    s = 1.0 if side == "left" else -1.0
    st = _steer(side, corner(side, 1.0), fit=fit)
    assert st * s < -0.1


def test_formula_and_error_rate_from_stamps() -> None:
    p = FollowerParams(side="right", law="report", max_steering=10.0)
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
    left = WallFollower(FollowerParams(side="left", law="report", max_steering=10.0))
    left.step(_line("left", 1.0, -0.2, stamp=0.0))
    d = left.step(_line("left", 1.1, -0.2, stamp=0.1))
    assert d.steering == pytest.approx(2.9 * 0.1 + 2.0 * 1.0 - 0.02)


def test_a_gap_or_a_repeated_stamp_resets_the_derivative() -> None:
    f = WallFollower(FollowerParams(side="left", law="report", max_gap=0.5))
    f.step(_line("left", 1.0, stamp=0.0))
    f.step(_line("left", 1.2, stamp=1.0))  # 1 s later: too long to difference
    assert f.error_rate == 0.0
    f.step(_line("left", 1.3, stamp=1.0))  # same stamp: no rate
    assert f.error_rate == 0.0
    f.step(_line("left", 1.2, stamp=1.1))
    assert f.error_rate == pytest.approx(-1.0)


@pytest.mark.parametrize("law", ["pursuit", "report"])
def test_no_estimate_returns_none_and_counts(law: str) -> None:
    f = WallFollower(FollowerParams(side="right", law=law))
    garbage = scan_from_ranges(
        np.full(1440, np.inf), angle_min=-math.pi, angle_increment=2 * math.pi / 1440
    )
    assert f.update(garbage) is None
    assert f.update(make_scan([wall(-1.0)])) is not None
    assert f.update(garbage) is None
    assert f.no_estimate == 2
    assert f.estimates == 1
    if law == "report":
        assert f.sector == pytest.approx(side_sector_angles("right"))  # the report's sweep
    else:
        lo, hi = sector_angles(f.params)  # 45 deg behind abeam to 60 deg across the front
        assert lo == pytest.approx(-math.radians(135.0)) and hi == pytest.approx(math.radians(60.0))
        assert sector_angles(FollowerParams(side="left")) == pytest.approx((-hi, -lo))
        # The assembler is asked for 30 deg more each side (the LIDAR's parallax).
        assert f.sector == pytest.approx((lo - math.radians(30.0), hi + math.radians(30.0)))


@pytest.mark.parametrize("law", ["pursuit", "report"])
def test_steering_is_bounded(law: str) -> None:
    f = WallFollower(FollowerParams(side="left", law=law, max_steering=0.1))
    d = f.update(make_scan([wall(0.3)]))
    assert d is not None and d.steering == -0.1
    assert f.saturated == 1


def test_integral_winds_up_to_its_limit_only() -> None:
    p = FollowerParams(
        side="left", law="report", kp=0.0, kd=0.0, kslope=0.0, ki=1.0, integral_limit=0.3
    )
    f = WallFollower(p)
    for k in range(40):
        f.step(_line("left", 1.1, stamp=0.1 * k))
    assert f.integral == pytest.approx(0.3)
    d = f.step(_line("left", 1.1, stamp=4.0))
    assert d.steering == pytest.approx(0.3)
    # Saturated output: no further integration in that direction.
    g = WallFollower(FollowerParams(side="left", law="report", kp=10.0, ki=1.0, max_steering=0.1))
    for k in range(10):
        g.step(_line("left", 1.5, stamp=0.1 * k))
    assert g.integral == 0.0
    # Off by default.
    h = WallFollower(FollowerParams(side="left", law="report"))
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
    f = WallFollower(
        FollowerParams(side="left", law="report", speed=2.0, speed_schedule="steering")
    )
    d = f.update(make_scan([wall(0.5)]))
    assert isinstance(d, Drive) and 0.5 <= d.speed < 2.0


def test_params_are_validated() -> None:
    with pytest.raises(ValueError):
        FollowerParams(side="middle")
    with pytest.raises(ValueError):
        FollowerParams(fit="spline")
    with pytest.raises(ValueError):
        FollowerParams(speed_schedule="fast")
    with pytest.raises(ValueError):
        FollowerParams(law="pid")
    with pytest.raises(ValueError):
        FollowerParams(lookahead_min=2.0, lookahead_max=1.0)


# ---------------------------------------------------------------------- pursuit


def _pursue(side: str, segments: list[Segment], **kw: float | str) -> tuple[WallFollower, Drive]:
    f = WallFollower(FollowerParams(side=side, **kw))  # type: ignore[arg-type]
    d = f.update(make_scan(segments, noise=0.005, range_min=0.05))
    assert d is not None
    return f, d


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_pursuit_on_a_straight_wall(side: str, s: float) -> None:
    # On the offset line and parallel: straight, the goal on the line, the line beside.
    f, d = _pursue(side, [wall(s * 1.0)])
    assert d.steering == pytest.approx(0.0, abs=0.01)
    assert f.line is not None and f.line.distance == pytest.approx(1.0, abs=0.02)
    assert f.plan is not None and f.plan.goal[1] == pytest.approx(0.0, abs=0.02)
    # Too close: away; too far: toward, by the arc through the goal (2 y / L^2).
    _, near = _pursue(side, [wall(s * 0.7)])
    _, far = _pursue(side, [wall(s * 1.3)])
    assert near.steering * s < -0.05 and far.steering * s > 0.05
    f, _ = _pursue(side, [wall(s * 1.3)])
    assert f.plan is not None
    la = lookahead(1.0, f.params)
    assert f.plan.goal[1] == pytest.approx(-s * -0.3, abs=0.03)
    assert f.plan.curvature == pytest.approx(2 * f.plan.goal[1] / la**2, rel=1e-6)
    # Yawed toward the wall at the set distance: away (the heading is the damping).
    _, d = _pursue(side, [rotated_wall(s * 1.0, s * math.radians(15.0))])
    assert d.steering * s < -0.05


def test_pursuit_look_ahead_grows_with_speed() -> None:
    p = FollowerParams()
    assert lookahead(0.5, p) == p.lookahead_min
    assert lookahead(2.5, p) == pytest.approx(2.0)
    assert lookahead(10.0, p) == p.lookahead_max


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_pursuit_turns_away_early_at_an_inside_corner_and_slows(side: str, s: float) -> None:
    # The followed wall at 0.5 m meets a wall 1.8 m ahead: turn away from the followed
    # side, and slow so that a turn at lateral_accel ends 0.5 m from the front wall.
    _, d = _pursue(side, corner(side, 1.8, 0.5), distance=0.5, speed=3.0)
    assert d.steering * s < -0.15
    assert d.speed < 1.8  # the set speed is 3 m/s
    # The same wall 6 m ahead: straight at the set speed.
    _, d = _pursue(side, corner(side, 6.0, 0.5), distance=0.5, speed=2.0)
    assert d.steering == pytest.approx(0.0, abs=0.02) and d.speed == 2.0


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_pursuit_follows_round_an_outside_corner_and_a_t_junction(side: str, s: float) -> None:
    # The followed wall ends 0.3 m ahead (an outside corner): turn toward it, round its end.
    end = [((-10.0, s * 0.5), (0.3, s * 0.5))]
    _, d = _pursue(side, end, distance=0.5)
    assert d.steering * s > 0.1
    # A T-junction: the same end, a wall across 2.1 m ahead and the other side's wall
    # ending at the same place: follow round on the followed side, not into the far wall.
    tee = [*end, ((2.1, -6.0), (2.1, 6.0)), ((-10.0, -s * 1.1), (0.3, -s * 1.1))]
    _, d = _pursue(side, tee, distance=0.5)
    assert d.steering * s > 0.1


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_pursuit_bridges_a_doorway_but_not_a_side_corridor(side: str, s: float) -> None:
    d0 = 0.5

    def wall_with_gap(x0: float, x1: float, depth: float) -> list[Segment]:
        y, yb = s * d0, s * (d0 + depth)
        return [
            ((-10.0, y), (x0, y)),
            ((x0, y), (x0, yb)),
            ((x0, yb), (x1, yb)),
            ((x1, yb), (x1, y)),
            ((x1, y), (10.0, y)),
        ]

    # A 1.5 m x 0.5 m doorway starting 0.3 m ahead: bridged, the car goes straight on.
    f, d = _pursue(side, wall_with_gap(0.3, 1.8, 0.5), distance=d0)
    assert f.bridged >= 1
    assert d.steering == pytest.approx(0.0, abs=0.03)
    # A 0.3 x 1.0 m recess beside the car: also straight.
    _, d = _pursue(side, wall_with_gap(-0.5, 0.5, 0.3), distance=d0)
    assert d.steering == pytest.approx(0.0, abs=0.03)
    # A 2 m wide side corridor (3 m deep): not bridged, the car turns into it.
    _, d = _pursue(side, wall_with_gap(0.3, 2.3, 3.0), distance=d0)
    assert d.steering * s > 0.05


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_pursuit_ignores_the_opposite_wall_of_a_narrow_corridor(side: str, s: float) -> None:
    # 1.6 m corridor, following at 0.8 m (the centre line), yawed 0.1 rad toward the
    # opposite wall: the goal stays on the followed wall's offset line.
    walls = [rotated_wall(s * 0.8, -s * 0.1), rotated_wall(-s * 0.8, -s * 0.1)]
    f, d = _pursue(side, walls, distance=0.8, speed=1.0)
    assert f.line is not None and f.line.distance == pytest.approx(0.8, abs=0.03)
    assert d.steering * s > 0.0  # back toward the followed side (the heading error)


def test_pursuit_bridges_a_hole_of_missing_bins_never_a_wall_nor_a_way_through() -> None:
    f = WallFollower(FollowerParams(side="left", distance=0.5))
    scan = make_scan([wall(0.5)], noise=0.0, range_min=0.05)
    r = scan.ranges.copy()
    ang = scan.angles
    # No returns between 30 and 70 degrees left: a hole in the wall (0.6 m of it).
    r[(ang > math.radians(30.0)) & (ang < math.radians(70.0))] = np.inf
    holed = scan_from_ranges(r, angle_min=scan.angle_min, angle_increment=scan.angle_increment)
    d = f.update(holed)
    assert d is not None and d.steering == pytest.approx(0.0, abs=0.02)


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_pursuit_never_follows_an_opposite_wall_joined_to_the_wall_ahead(
    side: str, s: float
) -> None:
    # 1.6 m corridor, following at 0.8 m (the centre line), 0.3 m toward the opposite wall;
    # the followed wall ends 1.5 m ahead (an outside corner) and the wall ahead, 3 m
    # away, meets the opposite wall at a far corner: the opposite wall is still not
    # followed, so the car does not turn toward it.
    followed = ((-10.0, s * 1.1), (1.5, s * 1.1))
    ahead = ((3.1, s * 10.0), (3.1, -s * 0.5))
    opposite = ((-10.0, -s * 0.5), (3.1, -s * 0.5))
    _, d = _pursue(side, [followed, ahead, opposite], distance=0.8, speed=1.0)
    assert d.steering * s > 0.0  # toward the followed side (and round its end)


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_pursuit_leaves_a_compact_object_in_the_lane_to_safety(side: str, s: float) -> None:
    # A 6 cm post on the offset line 1.2 m ahead in a 3 m corridor: the road is the walls',
    # so the goal and the steering are those of the walls alone (the safety controller
    # stops for the post).
    walls = [wall(s * 1.0), wall(-s * 2.0)]
    _, clear = _pursue(side, walls)
    f, d = _pursue(side, [*walls, *box(1.17, 1.23, -0.03, 0.03)])
    assert d.steering == pytest.approx(clear.steering, abs=0.01)
    assert f.plan is not None and f.plan.goal[1] == pytest.approx(0.0, abs=0.03)


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_pursuit_does_not_follow_the_far_wall_round_a_narrow_corner(side: str, s: float) -> None:
    # A 1.6 m corridor turns 90 deg toward the followed side; the followed wall ended
    # 0.2 m behind the car, the new corridor's far wall is 1.4 m ahead. Following at
    # 0.8 m (the centre line): the far wall is the new corridor's opposite wall, not the
    # followed one, so a goal 0.8 m from the followed wall's end is found on the
    # look-ahead circle itself, round the end toward the followed side (with the far
    # wall followed too, no point of that circle was 0.8 m from both).
    walls = [
        ((-10.0, s * 0.8), (-0.2, s * 0.8)),
        ((-0.2, s * 0.8), (-0.2, s * 10.0)),
        ((1.4, -s * 0.8), (1.4, s * 10.0)),
        ((-10.0, -s * 0.8), (1.4, -s * 0.8)),
    ]
    f, d = _pursue(side, walls, distance=0.8, speed=1.0)
    assert f.plan is not None
    assert f.plan.lookahead == pytest.approx(lookahead(1.0, f.params))
    assert d.steering * s > 0.1


def test_the_approach_angle_is_what_the_car_can_level_out_of() -> None:
    p = FollowerParams(approach_max_deg=60.0)
    lo, hi = math.radians(p.approach_deg), math.radians(p.approach_max_deg)
    # Near the line no angle fits: the small-error floor. Far off at walking pace: the cap.
    assert approach_angle(0.05, 1.0, 0.13, p) == pytest.approx(lo)
    assert approach_angle(3.0, 0.5, 0.13, p) == pytest.approx(hi)
    # In between the level-out (radius R(v), after v tau of delay) just fits the room.
    v, tau, e = 2.0, 0.135, 1.0
    t = approach_angle(e, v, tau, p)
    assert lo < t < hi
    radius = max(p.wheelbase / math.tan(p.max_steering), v * v / p.lateral_accel)
    used = radius * (1.0 - math.cos(t)) + v * tau * math.sin(t)
    assert used == pytest.approx(e - p.approach_margin, abs=1e-9)
    # Steeper the farther off, shallower the faster and the longer the delay; either sign.
    assert approach_angle(1.2, v, tau, p) > t > approach_angle(1.0, 2.5, tau, p)
    assert approach_angle(e, v, 0.3, p) < t
    assert approach_angle(-e, v, tau, p) == t


def test_the_wall_followed_a_scan_ago_stays_followed() -> None:
    # Left side: a short wall beside (9 points, 1 m away) and, 0.6 m deeper, a longer one
    # (24 points, ending ahead of the window). The longer holds more of the window: it is
    # the wall beside, and the short one behind it stays followed too.
    xs = np.concatenate([np.linspace(-1.5, -0.7, 9), np.linspace(-0.6, 0.5, 24)])
    ys = np.concatenate([np.full(9, 1.0), np.full(24, 1.6)])
    cut = np.zeros(xs.size, dtype=bool)
    cut[8] = True
    p = RoadParams(side="left", distance=0.5)
    assert followed_pieces(xs, ys, cut, p).all()
    # Followed a scan ago, the short wall stays the wall beside; past its end the chain
    # steps deeper than bridge_depth, so the longer one is the way on, not followed.
    keep = followed_pieces(xs, ys, cut, p, route=(0.0, 1.0, 1.0))
    assert keep[:9].all() and not keep[9:].any()
    # A route no piece is near any more (the wall left the window): chosen afresh.
    assert followed_pieces(xs, ys, cut, p, route=(0.0, 1.0, 3.0)).all()


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_headed_at_the_wall_the_goal_is_where_the_path_goes_on(side: str, s: float) -> None:
    # 2.3 m from the wall (1.3 m off the path at 1 m), headed 35 deg toward it, with the
    # steep approach on: the look-ahead circle crosses the path twice in front of the
    # car. The goal is the crossing ahead along the path, not the one behind (which is
    # nearly abeam: steering for it turns the car across the path at full lock).
    f, d = _pursue(side, [rotated_wall(s * 2.3, s * math.radians(35.0))], approach_max_deg=60.0)
    assert f.plan is not None
    la = f.plan.lookahead
    bearing = math.degrees(math.atan2(s * f.plan.goal[1], f.plan.goal[0]))
    ahead = 55.0 - math.degrees(math.acos(1.3 / la))
    assert bearing == pytest.approx(ahead, abs=3.0)
    assert abs(d.steering) < f.params.max_steering


@pytest.mark.parametrize(("side", "s"), [("left", 1.0), ("right", -1.0)])
def test_a_wall_behind_the_car_is_not_the_wall_beside(side: str, s: float) -> None:
    # Started 1.4 m in front of a wall, headed away from it, nothing else near: the wall
    # behind is in the window (its end toward the followed side) but not beside the car.
    f, _ = _pursue(side, [((-1.4, -6.0), (-1.4, 6.0))])
    assert f.line is None
    # Headed 45 deg away from the wall beside, it is still the wall beside.
    f, _ = _pursue(side, [rotated_wall(s * 1.0, -s * math.radians(45.0))])
    assert f.line is not None and f.line.distance == pytest.approx(1.0, abs=0.03)


def test_the_level_out_radius_is_the_servos_reach_away_from_the_wall() -> None:
    # Following the left wall the car levels out turning right: a servo that reaches
    # less right than max_steering gives a larger radius, so a shallower approach.
    both = FollowerParams(side="left", approach_max_deg=60.0)
    short = FollowerParams(side="left", approach_max_deg=60.0, reach_right=0.263)
    assert short.away_steering == pytest.approx(0.263)
    assert FollowerParams(side="right", reach_right=0.263).away_steering == both.max_steering
    assert approach_angle(0.6, 1.0, 0.13, short) < approach_angle(0.6, 1.0, 0.13, both)


@pytest.mark.parametrize(("side", "s"), SIDES)
def test_the_path_runs_to_where_a_wall_ahead_blocks_it(side: str, s: float) -> None:
    # A wall 1.5 m beside (the set line 0.5 m off it) and a wall across at x = 4: the set
    # line's first point nearer than distance - ON_LINE (0.85 m) to that wall is 4 - 0.85.
    p = FollowerParams(side=side, distance=1.0)
    line = _line(side, 1.5)
    ys = s * np.linspace(-3.0, 1.5, 200)
    xs = np.full(ys.size, 4.0)
    assert path_length(xs, ys, line, p) == pytest.approx(3.15, abs=0.01)
    # The followed wall itself (1 m from the set line) and what lies behind do not block.
    bx = np.linspace(-5.0, 8.0, 300)
    wall_pts = (bx, np.full(bx.size, s * 1.5))
    assert math.isinf(path_length(*wall_pts, line, p))
    assert math.isinf(path_length(np.full(50, -3.0), s * np.linspace(-3, 1, 50), line, p))
    # Headed 30 deg at the wall, the length is still measured along the line.
    tilted = _line(side, 1.5, m=s * math.tan(math.radians(-30.0)))
    rx, ry = np.full(200, 4.0), s * np.linspace(-3.0, 3.0, 200)
    c = tilted.nx * rx + tilted.ny * ry - 0.5
    along = s * tilted.ny * rx - s * tilted.nx * ry
    expect = float(np.min((along - np.sqrt(np.maximum(0.85**2 - c * c, 0.0)))[np.abs(c) < 0.85]))
    assert path_length(rx, ry, tilted, p) == pytest.approx(expect, abs=1e-9)


def test_the_steep_approach_is_only_as_steep_as_the_road_ahead_has_room_for() -> None:
    p = FollowerParams(side="left", approach_max_deg=60.0)
    lo = math.radians(p.approach_deg)
    e, v, tau = 1.5, 1.0, 0.135
    steep = approach_angle(e, v, tau, p)
    assert steep > lo
    # Nothing ahead: the steepest the car can level out of.
    assert fitting_approach(e, v, tau, math.inf, p) == steep
    turn = v * tau + level_radius(v, p) + 0.15
    # Room for exactly the steepest approach, its level-out and the turn after it.
    room = approach_length(steep, e, v, tau, p) + turn
    assert fitting_approach(e, v, tau, room + 1e-6, p) == pytest.approx(steep)
    # A little less: a shallower angle that fits, if one does; none: the floor.
    mid = fitting_approach(e, v, tau, room - 0.05, p)
    assert lo <= mid < steep
    assert mid == lo or approach_length(mid, e, v, tau, p) + turn <= room - 0.05
    assert fitting_approach(e, v, tau, 0.5, p) == lo


@pytest.mark.parametrize(("side", "s"), SIDES)
def test_a_wall_ahead_holds_the_approach_at_the_floor(side: str, s: float) -> None:
    # 2.5 m from the wall (1.5 m off the line at 1 m), parallel, at 1 m/s: the steep
    # approach. With a wall across 3 m ahead the approach, its level-out and the corner's
    # turn do not fit before the set line meets it: the floor.
    lo = math.radians(30.0)
    f, _ = _pursue(side, [wall(s * 2.5)], approach_max_deg=60.0)
    assert f.plan is not None and f.plan.approach > lo + math.radians(10.0)
    ahead = [wall(s * 2.5, x0=-10.0, x1=3.0), ((3.0, s * 2.5), (3.0, -s * 3.0))]
    f, _ = _pursue(side, ahead, approach_max_deg=60.0)
    assert f.plan is not None and f.plan.approach == pytest.approx(lo)


def _seen_from(
    pose: tuple[float, float, float], polylines: list[list[tuple[float, float]]]
) -> list[Segment]:
    """World polylines as segments in the frame of a car at ``pose`` (x, y, yaw)."""
    x0, y0, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)

    def rel(px: float, py: float) -> tuple[float, float]:
        dx, dy = px - x0, py - y0
        return (c * dx + s * dy, -s * dx + c * dy)

    return [(rel(*a), rel(*b)) for line in polylines for a, b in itertools.pairwise(line)]


# A hairpin's corridor (``hairpin`` world): the car 1.5 m below a divider whose face runs
# ``face`` m east of x = 0, headed 45 deg at it; 2.5 m behind on the followed side the box's
# west end wall, headed 45 deg away from it. The car frame's window (1.5 m behind to 0.5 m
# ahead) holds only the end wall: the face's nearest point is 0.7 m ahead.
def _corridor(s: float, face: float) -> list[Segment]:
    divider = [(0.0, -0.75), (face, -0.75), (face, 0.75), (0.0, 0.75), (0.0, -0.75)]
    outer = [(-2.0, -2.75), (14.0, -2.75), (14.0, 2.75), (-2.0, 2.75), (-2.0, -2.75)]
    mirror = [[(x, s * y) for x, y in pl] for pl in (divider, outer)]
    return _seen_from((0.5, -s * 2.25, s * math.radians(45.0)), mirror)


def _facing(line: WallLine, s: float) -> float:
    """The angle (deg) of ``line``'s normal ahead of the followed side's perpendicular."""
    return math.degrees(math.atan2(line.nx, s * line.ny))


def test_a_route_is_drivable_when_its_approach_and_a_turn_fit_its_free_length() -> None:
    p = FollowerParams(side="left", distance=0.5, speed=2.0)
    tau = 0.085
    theta = approach_angle(1.0, 2.0, tau, p)
    need = approach_length(theta, 1.0, 2.0, tau, p) + 2.0 * tau + level_radius(2.0, p) + 0.15
    assert drivable(1.0, 2.0, tau, need + 0.01, p)
    assert not drivable(1.0, 2.0, tau, need - 0.01, p)
    # A 1 m face, whatever the error, is shorter than the level-out and one turn at the
    # servo's reach: not a route at 1 m/s either.
    assert not drivable(0.2, 1.0, tau, 1.0, p)
    assert drivable(1.0, 2.0, tau, math.inf, p)


@pytest.mark.parametrize(("side", "s"), SIDES)
def test_the_long_face_level_with_the_car_is_the_route(side: str, s: float) -> None:
    # The 12 m face is level with the car (the foot of its perpendicular lies on it) and
    # drivable, and nearer than the end wall: it is the wall beside.
    f, _ = _pursue(side, _corridor(s, 12.0), distance=0.5, speed=2.0)
    assert f.line is not None
    assert f.line.distance == pytest.approx(1.5, abs=0.05)
    assert _facing(f.line, s) == pytest.approx(45.0, abs=3.0)


@pytest.mark.parametrize(("side", "s"), SIDES)
def test_a_short_block_face_is_not_a_route(side: str, s: float) -> None:
    # The same corridor with a 1 m block for the divider: its face is level with the car
    # and nearer, but its offset path ends before the car could level out onto it and
    # turn: the car frame's wall (the end wall, 2.5 m off, 45 deg behind) stays the route.
    f, _ = _pursue(side, _corridor(s, 1.0), distance=0.5, speed=2.0)
    assert f.line is not None
    assert f.line.distance == pytest.approx(2.5, abs=0.05)
    assert _facing(f.line, s) == pytest.approx(-45.0, abs=3.0)


@pytest.mark.parametrize(("side", "s"), SIDES)
def test_the_level_route_is_kept_by_the_rule_that_chose_it(side: str, s: float) -> None:
    # A scan later (the car still), the face's line extended west meets the end wall
    # inside the car frame's window: the window's points near that line are the end
    # wall's. The route chosen as level with the car is held by the level points: the face.
    segs = _corridor(s, 12.0)
    f, _ = _pursue(side, segs, distance=0.5, speed=2.0)
    f.last_drive = Drive(speed=0.0, steering=0.0)
    for k in (1, 2):
        assert f.update(make_scan(segs, stamp=0.05 * k, noise=0.005, range_min=0.05)) is not None
        assert f.line is not None and f.line.distance == pytest.approx(1.5, abs=0.05)
