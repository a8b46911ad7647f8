"""Ackermann conversion: the vesc.yaml maps, clamps, stop modes and the inverse."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.messages import Drive
from drivers.vesc.ackermann import AckermannConversion, VescCommand


def test_defaults_are_mit_racecar_v2_and_f1tenth_limits() -> None:
    c = AckermannConversion()
    assert (c.speed_to_erpm_gain, c.speed_to_erpm_offset) == (4614.0, 0.0)
    assert (c.steering_to_servo_gain, c.steering_to_servo_offset) == (-1.2135, 0.5304)
    assert (c.servo_min, c.servo_max, c.erpm_min, c.erpm_max) == (0.15, 0.85, -23250.0, 23250.0)


def test_forward_maps_and_clamps() -> None:
    c = AckermannConversion()
    assert c.speed_to_erpm(1.0) == 4614.0
    assert c.speed_to_erpm(-2.0) == -9228.0
    assert c.speed_to_erpm(10.0) == 23250.0
    assert c.speed_to_erpm(-10.0) == -23250.0
    assert c.steering_to_servo(0.0) == 0.5304
    assert c.steering_to_servo(0.1) == pytest.approx(0.5304 - 0.12135)
    # Left (positive) steering lowers the servo value; the clamp holds both ends.
    assert c.steering_to_servo(1.0) == 0.15
    assert c.steering_to_servo(-1.0) == 0.85
    with pytest.raises(ValueError):
        c.speed_to_erpm(math.nan)
    with pytest.raises(ValueError):
        c.steering_to_servo(math.nan)


def test_command_and_stop_modes() -> None:
    rpm = AckermannConversion()
    assert rpm.command(Drive(1.0, 0.0)) == VescCommand(4614.0, 0.5304)
    stop = rpm.command(Drive(0.0, 0.2))
    assert (stop.erpm, stop.brake_current) == (0.0, None)
    assert stop.servo == pytest.approx(0.5304 - 0.2427)
    assert stop.is_stop
    brake = AckermannConversion(stop_mode="brake", brake_current=15.0)
    b = brake.command(Drive(0.0, 0.0))
    assert b == VescCommand(0.0, 0.5304, 15.0) and b.is_stop
    assert not brake.command(Drive(0.5, 0.0)).is_stop


def test_inverse_and_sign_convention() -> None:
    c = AckermannConversion(speed_to_erpm_offset=100.0)
    assert c.erpm_to_speed(c.speed_to_erpm(1.5)) == pytest.approx(1.5)
    assert c.erpm_to_speed(-4514.0) == pytest.approx(-1.0)  # negative ERPM = reverse
    assert c.servo_to_steering(c.steering_to_servo(0.2)) == pytest.approx(0.2)


def test_tachometer_distance() -> None:
    c = AckermannConversion()
    # Six steps per electrical revolution: 10 / gain metres per step.
    assert c.meters_per_tachometer_step == pytest.approx(10.0 / 4614.0)
    assert c.tachometer_to_distance(4614, start=0) == pytest.approx(10.0)
    assert c.tachometer_to_distance(-461, start=0) == pytest.approx(-461 * 10 / 4614)
    mit = AckermannConversion(tachometer_to_meters=0.00225)
    assert mit.tachometer_to_distance(1000, start=200) == pytest.approx(1.8)
    assert mit.distance_to_tachometer(1.8) == 800
    flipped = AckermannConversion(speed_to_erpm_gain=-4614.0)
    assert flipped.tachometer_to_distance(-4614) == pytest.approx(10.0)


def test_validation() -> None:
    for kw in (
        {"speed_to_erpm_gain": 0.0},
        {"servo_min": 0.9},
        {"erpm_min": 1.0, "erpm_max": 0.0},
        {"stop_mode": "coast"},
        {"brake_current": -1.0},
        {"tachometer_to_meters": 0.0},
        {"speed_to_erpm_offset": math.inf},
    ):
        with pytest.raises(ValueError):
            AckermannConversion(**kw)


@given(st.floats(-100, 100), st.floats(-3, 3))
@settings(max_examples=200)
def test_command_always_within_limits(v: float, delta: float) -> None:
    c = AckermannConversion()
    cmd = c.command(Drive(v, delta))
    assert c.erpm_min <= cmd.erpm <= c.erpm_max
    assert c.servo_min <= cmd.servo <= c.servo_max
