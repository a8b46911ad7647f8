"""The safety controller: cone, wall filter, footprint, criteria, hysteresis, staleness."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from control.follower import FollowerParams, WallFollower
from control.messages import ZERO_DRIVE, Drive, LaserScan
from control.safety import (
    SafetyController,
    SafetyParams,
    SafetyReason,
    SafetyState,
    bumper_x,
    cap_distance,
    compact_objects,
    path_poses,
    speed_for,
    stop_distance,
    wall_line_usable,
)
from control.wall_fit import WallLine

from .synth import Segment, box, make_scan, rotated_wall, wall

P = SafetyParams()  # front_offset 0.25, half_width 0.15, margin 0.25, a 4, latency 0.1
DT = 0.05


def _driving(params: SafetyParams = P, t0: float = 0.0) -> tuple[SafetyController, float]:
    """A controller already in DRIVE (clear scans for hold_time), and the time reached."""
    sc = SafetyController(params)
    t = t0
    clear = make_scan([wall(3.0), wall(-3.0)], stamp=t)
    while sc.state is not SafetyState.DRIVE:
        sc.update(_at(clear, t), None, t, 1.0, True, 1.0)
        t += DT
        assert t < t0 + 5.0
    return sc, t


def _at(scan: LaserScan, t: float) -> LaserScan:
    return LaserScan(
        scan.angle_min, scan.angle_increment, scan.ranges, t, t, t, scan.range_min, scan.range_max
    )


def _obstacle(
    x: float, t: float, *, y: float = 0.0, extra: list[Segment] | None = None
) -> LaserScan:
    return make_scan(
        [wall(3.0), wall(-3.0), *box(x, x + 0.2, y - 0.1, y + 0.1), *(extra or [])],
        stamp=t,
        range_min=0.4,
    )


def test_stop_distance_grows_with_speed() -> None:
    assert stop_distance(0.0, P) == pytest.approx(0.25)
    assert stop_distance(2.0, P) == pytest.approx(4 / 8 + 0.2 + 0.25)
    speeds = np.linspace(0, 5, 30)
    d = [stop_distance(float(v), P) for v in speeds]
    assert all(b > a for a, b in itertools.pairwise(d))
    assert stop_distance(-1.0, P) == stop_distance(0.0, P)


def test_starts_in_stop_and_needs_hold_time_to_drive_again() -> None:
    sc = SafetyController(P)
    assert sc.state is SafetyState.STOP
    assert sc.command() == ZERO_DRIVE
    clear = make_scan([wall(3.0), wall(-3.0)])
    # The first clear scan releases the start-up STOP: nothing was seen that could flicker.
    s = sc.update(_at(clear, 0.0), None, 0.0, 0.0, True, 0.0)
    assert s.state is SafetyState.DRIVE and s.reason is SafetyReason.CLEAR
    assert sc.command() is None
    # After an obstacle, the path must stay clear for the hold time.
    sc.update(_obstacle(0.6, 0.05), None, 0.05, 0.0, True, 1.0)
    s = sc.update(_at(clear, 0.1), None, 0.1, 0.0, True, 0.0)
    assert s.state is SafetyState.STOP and s.reason is SafetyReason.HOLD
    s = sc.update(_at(clear, 0.55), None, 0.55, 0.0, True, 0.0)
    assert s.reason is SafetyReason.HOLD
    s = sc.update(_at(clear, 0.6), None, 0.6, 0.0, True, 0.0)
    assert s.state is SafetyState.DRIVE and s.reason is SafetyReason.CLEAR


def test_stops_for_a_point_in_the_cone() -> None:
    sc, t = _driving()
    s = sc.update(_obstacle(0.6, t), None, t, 1.0, True, 1.0)
    assert s.state is SafetyState.STOP and s.reason is SafetyReason.OBSTACLE
    assert s.closest_range == pytest.approx(0.6, abs=0.01)
    assert s.closest_angle == pytest.approx(0.0, abs=math.radians(1))
    # Travel along the path before contact, conservative by at most one path step.
    assert 0.35 - P.path_step - 1e-9 <= s.closest_clearance <= 0.35 + 1e-9
    assert s.free_length == s.closest_clearance
    assert s.kept_x.size > 0 and np.all(np.abs(s.kept_y) <= 0.2 + 1e-9)
    assert sc.stops == 1


def test_ignores_a_far_object_and_one_beside_the_path() -> None:
    sc, t = _driving()
    assert sc.update(_obstacle(2.0, t), None, t, 1.0, True, 1.0).state is SafetyState.DRIVE
    # In the cone (atan(0.45/1.2) < 20 deg) but outside the swept corridor.
    s = sc.update(_obstacle(1.2, t + DT, y=0.45), None, t + DT, 1.0, True, 1.0)
    assert s.state is SafetyState.DRIVE
    assert s.n_cone > 0 and s.kept_x.size == 0


def _wall_crossing(t: float, d: float = 0.4, yaw_deg: float = 30.0) -> LaserScan:
    # Following a right wall d m away while yawed yaw_deg toward it: the wall crosses
    # the corridor ahead (0.45 m ahead of the bumper for 0.4 m and 30 deg).
    return make_scan([rotated_wall(-d, math.radians(-yaw_deg))], stamp=t, range_min=0.4)


def _fitted(scan: LaserScan) -> WallLine:
    follower = WallFollower(FollowerParams(side="right", fit="lsq"))
    assert follower.update(scan) is not None
    assert follower.line is not None
    return follower.line


def test_ignores_points_on_the_followed_wall_beyond_the_stop_distance() -> None:
    sc, t = _driving()
    # 0.6 m away, yawed 20 deg: the wall enters the path ~0.96 m ahead of the bumper, past
    # the stop distance at 2 m/s (0.95 m) but within the cap's horizon.
    scan = _wall_crossing(t, 0.6, 20.0)
    line = _fitted(scan)
    assert wall_line_usable(line, t, P)
    with_line = sc.update(scan, line, t, 2.0, True, 2.0)
    assert with_line.state is SafetyState.DRIVE and math.isinf(with_line.speed_cap)
    assert with_line.n_wall_dropped > 0
    bare = SafetyController(P)
    bare.state = SafetyState.DRIVE
    s = bare.update(scan, None, t, 2.0, True, 2.0)
    # Without the line the same wall caps the speed: the path reaches it.
    assert s.state is SafetyState.CAPPED and s.speed_cap < 2.0
    assert s.kept_x.size == with_line.kept_x.size > 0
    # A line from long ago is not trusted.
    old = SafetyController(P)
    old.state = SafetyState.DRIVE
    scan2 = _at(scan, t + 1.0)
    old.update(scan2, line, t + 1.0, 1.0, True, 1.0)
    assert old.status.n_wall_dropped == 0


def test_never_drops_the_followed_wall_inside_the_stop_distance() -> None:
    # The seed suite's principle: a wall in the path within the stop distance stops the
    # car whatever the follower's line says. 0.4 m away and yawed 30 deg toward it, the
    # wall crosses the corridor 0.45 m ahead of the bumper (stop distance 0.475 m).
    for d, yaw in ((0.4, 30.0), (0.35, 25.0)):
        sc, t = _driving()
        scan = _wall_crossing(t, d, yaw)
        line = _fitted(scan)
        s = sc.update(scan, line, t, 1.0, True, 1.0)
        assert s.state is SafetyState.STOP and s.reason is SafetyReason.OBSTACLE, (d, yaw)
        assert s.closest_clearance is not None and s.closest_clearance < s.stop_distance


def _front_wall_line(x: float, stamp: float) -> WallLine:
    # The follower's line rotated onto a wall straight ahead (normal form nx=1).
    return WallLine(
        100.0, -x * math.sqrt(1 + 100.0**2), x, 1.0, 0.0, 200, 200, 0.005, "huber", stamp
    )


def test_stops_for_a_wall_head_on_with_the_followers_line_on_it() -> None:
    # wall_head_on: approaching the corridor's closed end, the follower's [-90, +30] deg
    # sector fitted the end wall, and eq. 2.3 dropped every cone point as "the followed
    # wall": the car drove into it. A steep line is an obstacle, never the wall beside.
    sc, t = _driving()
    segs = [((0.7, -1.2), (0.7, 1.2)), wall(-1.0), wall(1.2)]
    scan = make_scan(segs, stamp=t, range_min=0.4)
    # The report's sweep fits the end wall; pursuit's line is the wall beside.
    follower = WallFollower(FollowerParams(side="right", distance=1.0, law="report"))
    follower.update(scan)
    pursuit = WallFollower(FollowerParams(side="right", distance=1.0))
    pursuit.update(scan)
    assert pursuit.line is not None and pursuit.line.ny < -0.95
    for line in (follower.line, _front_wall_line(0.7, t)):
        assert line is not None
        fresh = SafetyController(P)
        fresh.state = SafetyState.DRIVE
        s = fresh.update(scan, line, t, 1.0, True, 1.0)
        assert s.state is SafetyState.STOP and s.reason is SafetyReason.OBSTACLE
        assert s.n_wall_dropped == 0
    # Beyond the stop distance a steep line is not used either.
    far = make_scan([((3.0, -1.2), (3.0, 1.2)), wall(-1.0)], stamp=t, range_min=0.4)
    assert not wall_line_usable(_front_wall_line(3.0, t), t, P)
    s = sc.update(far, _front_wall_line(3.0, t), t, 3.0, True, 3.0)
    assert s.state is SafetyState.CAPPED and s.n_wall_dropped == 0 and s.kept_x.size > 0


def test_clearance_counts_from_the_bumper_ahead_of_the_lidar() -> None:
    # The scan is in the robot frame (rear axle); the bumper is lidar_x + front_offset
    # ahead. Without lidar_x the simulated car's clearance read 0.275 m long and it hit
    # the water bottle (seed suite).
    mounted = dataclasses.replace(P, lidar_x=0.275)
    assert bumper_x(mounted) == pytest.approx(0.525)
    x = 0.525 + 0.3  # 0.3 m ahead of the bumper: inside the 0.475 m stop distance
    sc, t = _driving(mounted)
    s = sc.update(_obstacle(x, t), None, t, 1.0, True, 1.0)
    assert s.state is SafetyState.STOP
    assert s.closest_clearance == pytest.approx(0.3, abs=P.path_step)
    naive, t2 = _driving(P)
    assert not naive.update(_obstacle(x, t2), None, t2, 1.0, True, 1.0).is_stop


def test_blind_zone_uses_the_range_from_the_lidar() -> None:
    mounted = dataclasses.replace(P, lidar_x=0.275)
    sc, t = _driving(mounted)
    # 0.45 m from the LIDAR (0.725 m from the robot origin): within range_min + blind_band.
    s = sc.update(_obstacle(0.275 + 0.45, t), None, t, 0.3, True, 0.3)
    assert s.state is SafetyState.STOP and s.blind_latched
    # It goes below range_min and vanishes: nothing seen past it, so stay in STOP.
    empty = make_scan([wall(3.0), wall(-3.0)], stamp=t, range_min=0.4, range_max=2.0)
    for k in range(1, 15):
        s = sc.update(_at(empty, t + k * DT), None, t + k * DT, 0.0, True, 0.3)
        assert s.state is SafetyState.STOP
    assert s.reason is SafetyReason.BLIND_ZONE


def test_still_stops_for_an_object_in_front_of_the_followed_wall() -> None:
    sc, t = _driving()
    segs = [wall(-0.5), *box(0.6, 0.8, -0.1, 0.1)]
    scan = make_scan(segs, stamp=t, range_min=0.4)
    follower = WallFollower(FollowerParams(side="right"))
    follower.update(scan)
    s = sc.update(scan, follower.line, t, 1.0, True, 1.0)
    assert s.state is SafetyState.STOP


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_does_not_stop_for_a_wall_beside_it_during_a_turn(side: float) -> None:
    sc, t = _driving()
    # 0.3 m from a wall and turning away from it, fast, with no wall line at all.
    for k in range(10):
        yaw = -side * math.radians(3.0 * k)
        scan = make_scan([rotated_wall(side * 0.3, yaw)], stamp=t, range_min=0.4)
        s = sc.update(scan, None, t, 3.0, True, 3.0)
        assert s.state is SafetyState.DRIVE, (k, s.reason)
        t += DT


def test_stays_stopped_while_an_object_flickers() -> None:
    sc, t = _driving()
    clear = make_scan([wall(3.0), wall(-3.0)])
    states = []
    for k in range(20):  # in for one scan, out for 0.3 s, ...
        scan = _obstacle(0.6, t) if k % 7 == 0 else _at(clear, t)
        states.append(sc.update(scan, None, t, 1.0, True, 1.0).state)
        t += DT
    assert all(s is SafetyState.STOP for s in states)
    # Clear for hold_time: DRIVE again.
    for _ in range(11):
        s = sc.update(_at(clear, t), None, t, 0.0, True, 1.0)
        t += DT
    assert s.state is SafetyState.DRIVE


def _clear_until_drive(sc: SafetyController, t: float) -> tuple[float, float]:
    """Clear scans until DRIVE; (the time it took, the time reached)."""
    clear = make_scan([wall(3.0), wall(-3.0)])
    start = t
    while sc.update(_at(clear, t), None, t, 0.0, True, 1.0).state is not SafetyState.DRIVE:
        t += DT
        assert t < start + 30.0
    return t - start, t + DT


def test_the_hold_time_doubles_when_an_obstacle_stops_it_again_soon() -> None:
    # Something keeps coming back into the path (a person dancing beside it): each
    # release that is followed by another stop within restop_window waits twice as long.
    p = SafetyParams(hold_time=0.5, hold_max=2.0, restop_window=2.0)
    sc, t = _driving(p)
    waits = []
    for _ in range(4):
        assert sc.update(_obstacle(0.6, t), None, t, 1.0, True, 1.0).is_stop
        wait, t = _clear_until_drive(sc, t + DT)
        waits.append(round(wait, 2))
        assert sc.hold == pytest.approx(waits[-1], abs=1.5 * DT)
    assert waits == pytest.approx([0.5, 1.0, 2.0, 2.0], abs=1.5 * DT)  # capped at hold_max
    # Driving clear for restop_window: the next stop waits hold_time again.
    clear = make_scan([wall(3.0), wall(-3.0)])
    for _ in range(int(p.restop_window / DT) + 1):
        assert sc.update(_at(clear, t), None, t, 1.0, True, 1.0).state is SafetyState.DRIVE
        t += DT
    assert sc.hold == p.hold_time
    assert sc.update(_obstacle(0.6, t), None, t, 1.0, True, 1.0).is_stop
    wait, t = _clear_until_drive(sc, t + DT)
    assert wait == pytest.approx(0.5, abs=1.5 * DT)


def test_a_stale_data_stop_does_not_lengthen_the_hold() -> None:
    sc, t = _driving()
    for _ in range(3):
        assert sc.check_stale(t + 1.0).reason is SafetyReason.STALE_SCAN
        t += 1.0
        wait, t = _clear_until_drive(sc, t)
        assert wait == pytest.approx(P.hold_time, abs=1.5 * DT)


def test_speed_decides_whether_a_point_is_too_close() -> None:
    # Clearance 0.75 m: fine at 0.5 m/s (0.33 m), a stop at 2 m/s (0.95 m).
    for v, expect in ((0.5, SafetyState.DRIVE), (2.0, SafetyState.STOP)):
        sc, t = _driving()
        s = sc.update(_obstacle(1.0, t), None, t, v, True, v)
        assert s.state is expect
        assert s.stop_distance == pytest.approx(stop_distance(v, P))


def test_which_speed_is_used() -> None:
    sc, t = _driving()
    s = sc.update(_obstacle(1.0, t), None, t, 2.0, True, 0.5)  # fresh telemetry, braking
    assert s.speed == 2.0 and s.is_stop
    sc, t = _driving()
    s = sc.update(_obstacle(1.0, t), None, t, 0.0, False, 2.0)  # stale telemetry
    assert s.speed == 2.0 and s.is_stop
    sc, t = _driving()
    s = sc.update(_obstacle(1.0, t), None, t, 0.0, True, 2.0)  # speeding up: the max
    assert s.speed == 2.0
    lit = SafetyParams(speed_policy="measured")
    sc, t = _driving(lit)
    s = sc.update(_obstacle(1.0, t), None, t, 0.5, True, 2.0)
    # Not a stop at the measured 0.5 m/s; navigation's 2 m/s is capped instead.
    assert s.speed == 0.5 and s.state is SafetyState.CAPPED and s.speed_cap < 2.0
    sc, t = _driving()
    s = sc.update(_obstacle(3.0, t), None, t, math.nan, False, math.nan)
    assert s.is_stop and s.reason is SafetyReason.BAD_SPEED


def test_ttc_criterion() -> None:
    p = SafetyParams(margin=0.0, latency=0.0, brake_decel=20.0, ttc_threshold=0.4)
    # Clearance 1.0 m: 3 m/s stops only 0.225 m out, but reaches the object in 0.33 s.
    sc, t = _driving(p)
    s = sc.update(_obstacle(1.25, t), None, t, 3.0, True, 3.0)
    assert s.state is SafetyState.STOP and s.reason is SafetyReason.TTC
    assert s.min_ttc == pytest.approx(1.0 / 3.0, abs=p.path_step / 3.0)
    sc, t = _driving(p)
    s = sc.update(_obstacle(1.25, t), None, t, 2.0, True, 2.0)
    assert not s.is_stop
    assert s.min_ttc == pytest.approx(0.5, abs=p.path_step / 2.0)


def test_stale_or_missing_scan_means_stop() -> None:
    sc, t = _driving()
    clear = make_scan([wall(3.0), wall(-3.0)])
    s = sc.update(_at(clear, t), None, t + 0.3, 1.0, True, 1.0)  # 0.3 s old
    assert s.state is SafetyState.STOP and s.reason is SafetyReason.STALE_SCAN
    sc, t = _driving()
    assert sc.check_stale(t + 0.1).state is SafetyState.DRIVE
    s = sc.check_stale(t + 0.5)
    assert s.state is SafetyState.STOP and s.reason is SafetyReason.STALE_SCAN
    sc, t = _driving()
    s = sc.update(None, None, t, 1.0, True, 1.0)
    assert s.is_stop
    fresh = SafetyController(P)
    assert fresh.check_stale(0.0).reason is SafetyReason.NO_SCAN
    assert fresh.update(None, None, 0.0, 0.0, True, 0.0).reason is SafetyReason.NO_SCAN


def test_incomplete_scan_means_stop() -> None:
    sc, t = _driving()
    clear = make_scan([wall(3.0), wall(-3.0)])
    s = sc.update(dataclasses.replace(_at(clear, t), complete=False), None, t, 1.0, True, 1.0)
    assert s.state is SafetyState.STOP and s.reason is SafetyReason.INCOMPLETE_SCAN


def test_recovers_from_stale_only_after_hold_time() -> None:
    sc, t = _driving()
    sc.check_stale(t + 1.0)
    clear = make_scan([wall(3.0), wall(-3.0)])
    t += 1.0
    assert sc.update(_at(clear, t), None, t, 0.0, True, 0.0).reason is SafetyReason.HOLD
    assert sc.update(_at(clear, t + 0.5), None, t + 0.5, 0.0, True, 0.0).state is SafetyState.DRIVE


def test_an_object_that_vanishes_into_the_blind_zone_keeps_stop() -> None:
    sc, t = _driving()
    open_space = make_scan([], stamp=t, range_min=0.4)
    s = sc.update(_obstacle(0.45, t), None, t, 0.5, True, 0.5)
    assert s.is_stop and s.blind_latched
    for _ in range(20):  # 1 s of nothing at all in the cone
        t += DT
        s = sc.update(_at(open_space, t), None, t, 0.0, True, 0.5)
        assert s.is_stop and s.reason is SafetyReason.BLIND_ZONE
    far = make_scan([((5.0, -5.0), (5.0, 5.0))], range_min=0.4)
    for _ in range(12):  # the beams see past where it was: clear, then hold, then DRIVE
        t += DT
        s = sc.update(_at(far, t), None, t, 0.0, True, 0.5)
    assert s.state is SafetyState.DRIVE and not s.blind_latched


# --------------------------------------------------------------------------- the swept path

MOUNTED = dataclasses.replace(P, lidar_x=0.275)  # the simulated car: bumper 0.525 m ahead


def _post(x: float, y: float, t: float, r: float = 0.1, **kw: object) -> LaserScan:
    """A square post of half-size ``r`` at (x, y), in an open room."""
    return make_scan([*box(x - r, x + r, y - r, y + r)], stamp=t, range_min=0.4, **kw)  # type: ignore[arg-type]


def test_path_poses_follow_the_bicycle_arc() -> None:
    # Full lock from the start: a circle of radius wheelbase / tan(max_steering).
    path = path_poses(1.0, P.max_steering, P.max_steering, 1.0, P)
    radius = P.wheelbase / math.tan(P.max_steering)
    assert np.allclose(np.hypot(path.x, path.y - radius), radius, atol=1e-3)
    assert path.yaw[-1] == pytest.approx(path.s[-1] / radius, rel=1e-3)
    # From straight wheels the servo needs max_steering / steering_rate to reach lock.
    ramp = path_poses(1.0, 0.0, P.max_steering, 1.0, P)
    assert ramp.yaw[-1] < path.yaw[-1]
    assert ramp.y[3] == pytest.approx(0.0, abs=0.01)


def test_a_post_beside_the_straight_corridor_is_on_a_turning_arc() -> None:
    # 0.8 m ahead, 0.45 m left: clear straight ahead, on the path of a left turn.
    sc, t = _driving(MOUNTED)
    straight = sc.update(_post(1.0, 0.45, t), None, t, 1.0, True, 1.0, steering=0.0)
    assert straight.state is SafetyState.DRIVE
    left = sc.update(_post(1.0, 0.45, t + DT), None, t + DT, 1.0, True, 1.0, steering=0.34)
    assert left.is_stop and left.reason is SafetyReason.OBSTACLE
    # Turning right, away from it: the post, 0.45 m beside the path, may be a person who
    # moves; it is within the berth the car gives such things, so the car waits (a wall
    # there would not hold it: test_no_path_stops_and_a_free_steering_resumes_at_the_cap).
    t2 = t + DT
    for _ in range(int(2 * MOUNTED.moving_memory / DT)):
        t2 += DT
        s = sc.update(
            _post(1.0, 0.45, t2), None, t2, 0.0, True, 1.0, steering=-0.34, sent_speed=0.0
        )
        assert s.is_stop and s.moving
    # Once it is gone the car goes.
    while sc.state is SafetyState.STOP:
        t2 += DT
        empty = make_scan([wall(3.0)], stamp=t2, range_min=0.4)
        sc.update(empty, None, t2, 0.0, True, 1.0, steering=-0.34, sent_speed=0.0)
        assert t2 < t + 3 * MOUNTED.moving_memory + 2 * MOUNTED.hold_max


def test_a_person_on_the_arc_outside_the_old_cone_stops_the_car() -> None:
    # Turning left at full lock at 2 m/s: a post 55 degrees left of the LIDAR, 0.9 m away,
    # is outside the report's 40-degree cone but on the arc within the stop distance.
    sc, t = _driving(MOUNTED)
    bearing = math.radians(55.0)
    x, y = 0.275 + 0.9 * math.cos(bearing), 0.9 * math.sin(bearing)
    s = sc.update(_post(x, y, t), None, t, 2.0, True, 2.0, steering=0.34)
    assert s.is_stop
    assert s.closest_angle is not None and abs(s.closest_angle) > math.radians(20.0)


def test_a_person_beside_the_arc_does_not_stop_the_car() -> None:
    # The same post while the car turns right, away from it.
    sc, t = _driving(MOUNTED)
    bearing = math.radians(55.0)
    x, y = 0.275 + 0.9 * math.cos(bearing), 0.9 * math.sin(bearing)
    s = sc.update(_post(x, y, t), None, t, 2.0, True, 2.0, steering=-0.34)
    assert s.state is SafetyState.DRIVE and s.kept_x.size == 0


def test_the_speed_cap_is_the_fastest_speed_the_free_length_allows() -> None:
    sc, t = _driving(MOUNTED)
    s = sc.update(_post(2.0, 0.0, t), None, t, 2.0, True, 3.0, sent_speed=2.0)
    assert s.state is SafetyState.CAPPED and s.reason is SafetyReason.CAPPED
    assert s.speed_cap == pytest.approx(speed_for(s.free_length, MOUNTED))
    assert cap_distance(s.speed_cap, MOUNTED) == pytest.approx(s.free_length)
    # The cap's curve lies outside the stop curve: capped is never yet a stop.
    for v in np.linspace(0.1, 4.0, 40):
        assert cap_distance(float(v), MOUNTED) > stop_distance(float(v), MOUNTED)
    assert sc.speed_cap == s.speed_cap
    # Far enough, no cap at all.
    s = sc.update(_post(9.0, 0.0, t + DT), None, t + DT, 2.0, True, 2.0)
    assert s.state is SafetyState.DRIVE and math.isinf(s.speed_cap)


def test_no_path_stops_and_a_free_steering_resumes_at_the_cap() -> None:
    # Standing 0.3 m from a wall that crosses ahead at 45 degrees (right wall, headed
    # into it): straight on, not even a creep fits; steering away, the path is free.
    wall_in = rotated_wall(-0.75, math.radians(-45.0))
    scan = lambda t: make_scan([wall_in], stamp=t, range_min=0.4)  # noqa: E731
    sc, t0 = _driving(MOUNTED)
    s = sc.update(scan(t0), None, t0, 0.0, True, 1.0, steering=0.0, sent_speed=0.0)
    assert s.is_stop and s.reason in (SafetyReason.NO_PATH, SafetyReason.OBSTACLE)
    t = t0
    while sc.state is SafetyState.STOP:
        t += DT
        s = sc.update(scan(t), None, t, 0.0, True, 1.0, steering=0.34, sent_speed=0.0)
        assert t < t0 + 2.0, s.reason
    assert not s.is_stop and s.speed_cap >= MOUNTED.creep_speed
    assert t - t0 == pytest.approx(MOUNTED.hold_time + DT, abs=1.5 * DT)


def test_boxed_in_stays_stopped_and_says_why() -> None:
    box_in = [wall(0.5), wall(-0.5), ((0.9, -1.0), (0.9, 1.0))]
    sc = SafetyController(MOUNTED)
    for k in range(40):
        t = k * DT
        for steer in (-0.34, 0.0, 0.34):
            s = sc.update(
                make_scan(box_in, stamp=t, range_min=0.4),
                None,
                t,
                0.0,
                True,
                1.0,
                steering=steer,
                sent_speed=0.0,
            )
            assert s.is_stop and s.reason in (SafetyReason.NO_PATH, SafetyReason.OBSTACLE)
    assert sc.command(0.2) == Drive(0.0, 0.2)


def test_uncovered_bins_on_the_path_are_obstacles_not_free_space() -> None:
    sc, t = _driving(MOUNTED)
    clear = make_scan([wall(3.0), wall(-3.0)], stamp=t, range_min=0.4)
    ahead = np.abs(clear.angles) < math.radians(3.0)
    holed = dataclasses.replace(clear, covered=~ahead)
    s = sc.update(holed, None, t, 1.0, True, 1.0)
    assert s.is_stop and s.n_uncovered > 0
    # A hole abeam, off the path, limits nothing.
    sc, t = _driving(MOUNTED)
    abeam = np.abs(clear.angles + math.radians(85.0)) < math.radians(3.0)
    s = sc.update(dataclasses.replace(clear, stamp=t, covered=~abeam), None, t, 1.0, True, 1.0)
    assert s.state is SafetyState.DRIVE


def test_something_moving_beside_the_path_holds_the_stop() -> None:
    # Standing in front of a gap; a post swings between the path (y = 0) and 0.5 m beside
    # it. Where it rests beside the path it is off the footprint, yet the car must not be
    # released into its swing at speed: it may only creep up to where the swing reaches.
    def at(t: float, y: float) -> LaserScan:
        return make_scan(
            [wall(3.0), wall(-3.0), *box(1.2, 1.4, y - 0.1, y + 0.1)], stamp=t, range_min=0.4
        )

    sc = SafetyController(MOUNTED)
    t = 0.0
    for k in range(20):  # it swings for a second: in the path, then out
        t = k * DT
        sc.update(at(t, 0.5 * (k % 10 >= 5)), None, t, 0.0, True, 1.0, sent_speed=0.0)
    for _ in range(int(MOUNTED.moving_memory / DT) - 4):  # then rests beside the path
        t += DT
        s = sc.update(at(t, 0.5), None, t, 0.0, True, 1.0, sent_speed=0.0)
        assert s.moving and s.state is not SafetyState.DRIVE
        assert s.free_length < 1.2 - bumper_x(MOUNTED) + 1e-9
        assert s.speed_cap <= speed_for(s.free_length, MOUNTED)
    # A post that stood there all along does not hold the car.
    still = SafetyController(MOUNTED)
    for k in range(30):
        s = still.update(at(k * DT, 0.5), None, k * DT, 0.0, True, 1.0, sent_speed=0.0)
    assert s.state is SafetyState.DRIVE and not s.moving


def _by_bearing(x: np.ndarray, y: np.ndarray, *masks: np.ndarray) -> list[np.ndarray]:
    order = np.argsort(np.arctan2(y, x))
    return [x[order], y[order], *(m[order] for m in masks)]


def test_a_wall_cut_by_filled_points_is_no_compact_object() -> None:
    # A wall 1 m to the left from 0.5 to 3 m ahead; the bins of a lost packet (0.78-1.1 m)
    # hold the scan before's returns, 0.3 m farther (the car turned since). The 0.25 m
    # piece between them and the sector's edge stands "free" by range, but next to held
    # points nothing says so: no object, and no held point is part of one.
    phi = np.linspace(math.atan2(1.0, 3.0), math.atan2(1.0, 0.5), 200)
    r = 1.0 / np.sin(phi)
    h = (r * np.cos(phi) > 0.76) & (r * np.cos(phi) < 1.11)
    r = np.where(h, r + 0.3, r)
    x, y = r * np.cos(phi), r * np.sin(phi)
    assert compact_objects(x, y).any()  # read without knowing what was held
    assert not compact_objects(x, y, h).any()


def test_a_straight_piece_on_its_neighbours_line_is_wall_a_body_is_not() -> None:
    # A wall 1 m to the left, seen only at -0.15..0.15 m and beyond 0.6 m (no returns
    # between): the middle piece is nearer than both neighbours, person-sized, but on
    # their line.
    xs = np.concatenate([np.arange(-2.0, -0.6, 0.03), np.arange(-0.15, 0.16, 0.03)])
    xs = np.concatenate([xs, np.arange(0.6, 2.0, 0.03)])
    x, y = _by_bearing(xs, np.ones_like(xs))
    assert not compact_objects(x, y).any()
    # A person (0.3 m across) 1.5 m ahead with the wall 1 m behind them: compact, also
    # with held points elsewhere in the scan.
    a = np.linspace(math.pi / 2, 3 * math.pi / 2, 15)
    px, py = 1.5 + 0.15 * np.cos(a), 0.15 * np.sin(a)
    wy = np.linspace(-1.5, 1.5, 60)
    wy = wy[np.abs(np.arctan2(wy, 2.5)) > 0.12]  # the wall behind the person is hidden
    wx = np.full(wy.size, 2.5)
    x, y, h = _by_bearing(
        np.concatenate([px, wx]),
        np.concatenate([py, wy]),
        np.concatenate([np.zeros(15, dtype=bool), np.abs(wy) > 1.2]),
    )
    person = np.hypot(x - 1.5, y) < 0.2
    assert compact_objects(x, y, h)[person].all()
    assert not compact_objects(x, y, h)[~person].any()
