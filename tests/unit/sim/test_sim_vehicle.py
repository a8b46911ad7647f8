"""Vehicle kinematics and dynamics: arcs, servo delay and rate, lag, limits, collisions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.sim.obstacles import Obstacle
from drivers.sim.vehicle import Vehicle, VehicleParams, command_from_vesc
from drivers.sim.world import Pose2D, World, load_world

FAR = World("far", segments=np.array([[100.0, -100.0, 100.0, 100.0]]))

# Fast actuators, to test the kinematics alone.
INSTANT = VehicleParams(
    servo_delay=0.0, steering_rate=1e6, speed_tau=1e-6, max_accel=1e6, max_decel=1e6
)


def test_straight_line() -> None:
    car = Vehicle(FAR, INSTANT)
    car.command(1.5, 0.0)
    s = car.advance(2.0, 0.005)
    # The first step averages 0 and 1.5 m/s (trapezoidal speed): half a step is lost.
    assert s.x == pytest.approx(1.5 * (2.0 - 0.0025), abs=1e-9)
    assert s.y == pytest.approx(0.0, abs=1e-12)
    assert s.yaw == pytest.approx(0.0, abs=1e-12)
    assert s.distance == pytest.approx(s.x)
    assert s.speed == pytest.approx(1.5)


@pytest.mark.parametrize("delta", [0.1, 0.2, -0.34])
def test_constant_steering_drives_a_circle_of_radius_l_over_tan_delta(delta: float) -> None:
    car = Vehicle(FAR, INSTANT)
    car.command(1.0, delta)
    car.step(0.001)  # speed and steering settle in the first step
    xs, ys = [], []
    for _ in range(1000):
        s = car.step(0.004)
        xs.append(s.x)
        ys.append(s.y)
    x, y = np.array(xs), np.array(ys)
    radius = INSTANT.wheelbase / math.tan(abs(delta))
    # Centre of the circle: to the left (right) of the start for a left (right) turn.
    cy = math.copysign(radius, delta)
    r = np.hypot(x, y - cy)
    np.testing.assert_allclose(r, radius, rtol=1e-3)


def test_exact_arc_integration_is_step_size_independent() -> None:
    ends = []
    for dt in (0.002, 0.005, 0.05):
        car = Vehicle(FAR, INSTANT)
        car.command(2.0, 0.3)
        car.step(1e-4)
        s = car.advance(3.0, dt)
        ends.append((s.x, s.y, s.yaw))
    np.testing.assert_allclose(ends[0], ends[1], atol=1e-6)
    np.testing.assert_allclose(ends[0], ends[2], atol=1e-6)


def test_servo_delay_and_steering_rate_limit() -> None:
    p = VehicleParams()
    car = Vehicle(FAR, p)
    car.command(0.0, 0.34)
    steer = []
    for _ in range(100):
        steer.append(car.step(0.002).steering)
    t = 0.002 * np.arange(1, 101)
    expected = np.clip(p.steering_rate * (t - p.servo_delay), 0.0, 0.34)
    np.testing.assert_allclose(steer, expected, atol=1e-9)
    # Commands beyond the limit are clipped; None holds the servo.
    car.command(0.0, -2.0)
    car.advance(car.t + 1.0)
    assert car.state.steering == pytest.approx(-0.34)
    car.command(0.0, None)
    car.advance(car.t + 1.0)
    assert car.state.steering == pytest.approx(-0.34)


def test_speed_follows_a_first_order_lag() -> None:
    p = dataclasses.replace(INSTANT, speed_tau=0.2)
    car = Vehicle(FAR, p)
    car.command(1.0, 0.0)
    for t in (0.1, 0.2, 0.5, 1.0):
        s = car.advance(t, 0.002)
        assert s.speed == pytest.approx(1.0 - math.exp(-t / 0.2), rel=1e-6)


def test_acceleration_and_braking_limits() -> None:
    p = dataclasses.replace(VehicleParams(), speed_tau=0.01)
    car = Vehicle(FAR, p)
    car.command(3.0, 0.0)
    s = car.advance(0.5, 0.002)
    assert s.speed == pytest.approx(4.0 * 0.5, rel=1e-6)  # still accelerating at 4 m/s²
    s = car.advance(1.5, 0.002)
    assert s.speed == pytest.approx(3.0, rel=1e-3)
    car.command(0.0, 0.0)  # commanded zero: decelerate at most 6 m/s²
    s = car.advance(1.75, 0.002)
    assert s.speed == pytest.approx(3.0 - 6.0 * 0.25, rel=1e-3)
    s = car.advance(3.0, 0.002)
    assert s.speed == pytest.approx(0.0, abs=1e-6)


def test_brake_and_coast() -> None:
    car = Vehicle(FAR, dataclasses.replace(VehicleParams(), speed_tau=0.01))
    car.command(2.0, 0.0)
    car.advance(2.0)
    car.command(5.0, 0.0, brake=True)  # brake wins over the speed
    s = car.advance(2.2)
    assert s.speed == pytest.approx(2.0 - 6.0 * 0.2, abs=1e-6)
    s = car.advance(3.0)
    assert s.speed == 0.0
    car.command(2.0, 0.0)
    car.advance(5.0)
    car.command(None, 0.0)  # released motor: rolls down at coast_decel
    s = car.advance(6.0)
    assert s.speed == pytest.approx(2.0 - 0.5, abs=1e-3)


def test_reverse_counts_signed_distance() -> None:
    car = Vehicle(FAR, INSTANT)
    car.command(-1.0, 0.0)
    s = car.advance(1.0)
    assert s.x == pytest.approx(-(1.0 - 0.001), abs=1e-9)  # less half a 2 ms step
    assert s.signed_distance == pytest.approx(s.x)
    assert s.distance == pytest.approx(-s.x)


def test_driving_into_a_wall_stops_the_car_and_records_one_collision() -> None:
    world = load_world("open_room")  # start (1.5, 5.0) facing the wall at x = 14
    car = Vehicle(world)
    car.command(2.0, 0.0)
    s = car.advance(15.0)
    assert s.collided
    assert s.collisions == 1
    assert s.speed == 0.0
    front = s.x + car.params.length - car.params.rear_overhang
    assert 13.97 < front < 14.0  # stopped at the wall, not through it
    assert car.footprint()[:, 0].max() < 14.0
    # Backing away clears the contact.
    car.command(-1.0, 0.0)
    s = car.advance(s.t + 2.0)
    assert not s.collided
    assert s.x < 12.5
    assert s.collisions == 1


def test_steering_into_a_corridor_wall_collides_with_the_side() -> None:
    world = load_world("long_corridor")
    car = Vehicle(world)
    car.command(1.0, 0.34)
    s = car.advance(5.0)
    assert s.collided and s.collisions == 1
    assert car.footprint()[:, 1].max() <= 1.2 + 1e-9


def test_a_person_walking_into_the_lane_is_a_collision() -> None:
    person = Obstacle(radius=0.25, height=1.7, path=[(0.0, 4.0, -3.0), (2.0, 4.0, 0.0)])
    world = World("lane", segments=np.array([[50.0, -9.0, 50.0, 9.0]]), obstacles=(person,))
    car = Vehicle(world, start=Pose2D(0.0, 0.0, 0.0))
    car.command(1.5, 0.0)
    s = car.advance(5.0)
    assert s.collided and s.collisions == 1
    front = s.x + car.params.length - car.params.rear_overhang
    assert front == pytest.approx(4.0 - 0.25, abs=0.01)


def test_grid_map_collisions() -> None:
    occ = np.zeros((40, 100), dtype=bool)
    occ[:, 80:] = True  # a wall from x = 4.0 m
    from drivers.sim.world import OccupancyGrid

    world = World("grid", grid=OccupancyGrid(occ, 0.05))
    car = Vehicle(world, start=Pose2D(0.5, 1.0, 0.0))
    car.command(1.0, 0.0)
    s = car.advance(10.0)
    assert s.collided
    front = s.x + car.params.length - car.params.rear_overhang
    assert 3.97 < front < 4.0


class FakeVesc:
    def __init__(self, mode: str, brake_current: float = 0.0) -> None:
        self.mode = mode
        self.brake_current = brake_current
        self.commanded_speed = 1.25 if mode == "rpm" else 0.0
        self.commanded_steering = 0.1


@pytest.mark.parametrize(
    ("mode", "brake_current", "expected"),
    [
        ("rpm", 0.0, (1.25, 0.1, False)),
        ("brake", 10.0, (0.0, 0.1, True)),
        ("timeout", 0.0, (None, 0.1, False)),
        ("timeout", 5.0, (0.0, 0.1, True)),
        ("none", 0.0, (None, 0.1, False)),
        ("duty", 0.0, (None, 0.1, False)),
    ],
)
def test_command_from_vesc(mode: str, brake_current: float, expected: tuple[object, ...]) -> None:
    assert command_from_vesc(FakeVesc(mode, brake_current)) == expected
