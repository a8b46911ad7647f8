"""Ackermann drive (m/s, rad) <-> VESC units (ERPM, servo fraction), pure.

Commands (the ROS vesc_ackermann convention)::

    erpm  = speed_to_erpm_gain * v + speed_to_erpm_offset,   clamped to [erpm_min, erpm_max]
    servo = steering_to_servo_gain * delta + steering_to_servo_offset,
                                                             clamped to [servo_min, servo_max]

The defaults are MIT racecar-v2's vesc.yaml (4614 ERPM per m/s, offset 0, -1.2135 servo
per rad, 0.5304 at zero steering, servo 0.15..0.85) and F1TENTH's ERPM limits +-23250
(about 5 m/s).

Sign convention of the inverse: the measured speed uses the *same* convention as the
command, ``v = (erpm - offset) / gain``, so a VESC that follows ``SET_RPM e`` reports
``e`` back and the car reads back the speed it was asked for; positive is forward
(REP 103 x). (F1TENTH's ROS 2 ``vesc_to_odom`` negates the ERPM because of its wiring;
if a motor reports the opposite sign, flip the sign of the gain instead.)

Tachometer: the VESC counts motor steps, six per electrical revolution (bldc:
"revolutions = steps / (3 x poles)"), signed like the ERPM. One metre is
``gain / 60`` electrical revolutions, so the distance per step is
``60 / (6 * gain) = 10 / gain`` m (0.002167 m at 4614). MIT racecar-v2 measured
0.00225 m per step on its car (``tachometer_ticks_to_meters_gain``); pass that (or
your own measurement) as ``tachometer_to_meters`` to use it. Odometry distance is
``(tachometer - tachometer_at_start) * tachometer_to_meters``, signed like the speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from control.messages import Drive

__all__ = ["AckermannConversion", "StopMode", "VescCommand"]

StopMode = Literal["rpm", "brake"]


@dataclass(frozen=True)
class VescCommand:
    """One drive command in VESC units, what a transport puts on the wire.

    ``erpm`` is sent as SET_RPM unless ``brake_current`` is set, in which case
    SET_CURRENT_BRAKE with that current (A) is sent instead. ``servo`` is the servo
    position fraction (SET_SERVO_POS).
    """

    erpm: float
    servo: float
    brake_current: float | None = None

    @property
    def is_stop(self) -> bool:
        """True for a stop (SET_RPM 0 or a brake)."""
        return self.brake_current is not None or self.erpm == 0.0


@dataclass(frozen=True)
class AckermannConversion:
    """The linear maps between SI drive commands and VESC units, with their clamps.

    ``stop_mode`` says how a zero-speed command stops the motor: ``"rpm"`` sends
    ``SET_RPM 0`` (the speed controller holds zero), ``"brake"`` sends
    ``SET_CURRENT_BRAKE brake_current``.
    """

    speed_to_erpm_gain: float = 4614.0
    speed_to_erpm_offset: float = 0.0
    steering_to_servo_gain: float = -1.2135
    steering_to_servo_offset: float = 0.5304
    servo_min: float = 0.15
    servo_max: float = 0.85
    erpm_min: float = -23250.0
    erpm_max: float = 23250.0
    stop_mode: StopMode = "rpm"
    brake_current: float = 20.0
    tachometer_to_meters: float | None = None

    def __post_init__(self) -> None:
        for name in (
            "speed_to_erpm_gain",
            "speed_to_erpm_offset",
            "steering_to_servo_gain",
            "steering_to_servo_offset",
            "servo_min",
            "servo_max",
            "erpm_min",
            "erpm_max",
            "brake_current",
        ):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if self.speed_to_erpm_gain == 0.0:
            raise ValueError("speed_to_erpm_gain must not be 0")
        if self.steering_to_servo_gain == 0.0:
            raise ValueError("steering_to_servo_gain must not be 0")
        if not self.servo_min < self.servo_max:
            raise ValueError(
                f"servo_min ({self.servo_min}) must be below servo_max ({self.servo_max})"
            )
        if not self.erpm_min <= self.erpm_max:
            raise ValueError(
                f"erpm_min ({self.erpm_min}) must not exceed erpm_max ({self.erpm_max})"
            )
        if self.stop_mode not in ("rpm", "brake"):
            raise ValueError(f"stop_mode must be 'rpm' or 'brake', got {self.stop_mode!r}")
        if self.brake_current < 0:
            raise ValueError("brake_current must be >= 0")
        t = self.tachometer_to_meters
        if t is not None and (not math.isfinite(t) or t <= 0):
            raise ValueError("tachometer_to_meters must be a positive number")

    # -------------------------------------------------------------- forward

    def speed_to_erpm(self, speed: float) -> float:
        """ERPM for a speed (m/s), clamped to [erpm_min, erpm_max]. NaN raises."""
        if math.isnan(speed):
            raise ValueError("speed is NaN")
        erpm = self.speed_to_erpm_gain * speed + self.speed_to_erpm_offset
        return min(max(erpm, self.erpm_min), self.erpm_max)

    def steering_to_servo(self, steering: float) -> float:
        """Servo fraction for a steering angle (rad), clamped to [servo_min, servo_max]."""
        if math.isnan(steering):
            raise ValueError("steering is NaN")
        servo = self.steering_to_servo_gain * steering + self.steering_to_servo_offset
        return min(max(servo, self.servo_min), self.servo_max)

    def command(self, drive: Drive) -> VescCommand:
        """The VESC command for a drive command; zero speed becomes the configured stop."""
        servo = self.steering_to_servo(drive.steering)
        if drive.speed == 0.0:
            return self.stop(servo)
        return VescCommand(self.speed_to_erpm(drive.speed), servo)

    def stop(self, servo: float | None = None) -> VescCommand:
        """A stop command (SET_RPM 0 or a brake); the servo defaults to straight ahead."""
        if servo is None:
            servo = self.steering_to_servo(0.0)
        if self.stop_mode == "brake":
            return VescCommand(0.0, servo, self.brake_current)
        return VescCommand(0.0, servo)

    # -------------------------------------------------------------- inverse

    def erpm_to_speed(self, erpm: float) -> float:
        """Measured speed (m/s) from a reported ERPM; same sign convention as commands."""
        return (erpm - self.speed_to_erpm_offset) / self.speed_to_erpm_gain

    def servo_to_steering(self, servo: float) -> float:
        """The steering angle (rad) a servo fraction corresponds to."""
        return (servo - self.steering_to_servo_offset) / self.steering_to_servo_gain

    @property
    def meters_per_tachometer_step(self) -> float:
        """Metres per tachometer step: the configured value, else ``10 / |gain|``."""
        if self.tachometer_to_meters is not None:
            return self.tachometer_to_meters
        return 10.0 / abs(self.speed_to_erpm_gain)

    def tachometer_to_distance(self, tachometer: int, start: int = 0) -> float:
        """Signed distance (m) travelled since the tachometer read ``start``.

        The sign follows the ERPM (positive forward, for a positive gain).
        """
        sign = 1.0 if self.speed_to_erpm_gain > 0 else -1.0
        return sign * (tachometer - start) * self.meters_per_tachometer_step

    def distance_to_tachometer(self, distance: float) -> int:
        """The tachometer steps for a signed distance (m); used by the simulated VESC."""
        sign = 1.0 if self.speed_to_erpm_gain > 0 else -1.0
        return round(sign * distance / self.meters_per_tachometer_step)
