"""The control path without I/O: scans in, the arbiter's output out.

The runtime's tasks, the lockstep scenario runner and replay all drive this one
object, so the same code decides the commands in every mode. Nothing here
reads a clock or touches a device: every method takes ``now``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import structlog

from control.follower import FollowerParams, WallFollower
from control.messages import Drive, LaserScan
from control.safety import SafetyController, SafetyParams, SafetyState, SafetyStatus
from drivers.vesc.ackermann import AckermannConversion, VescCommand
from firmware_host.arbiter import NAVIGATION, SAFETY, Arbiter, ArbiterOutput, Limits, Transition
from firmware_host.config import Config

log = structlog.get_logger(__name__)

FOLLOWER_SECTOR = "follower"
SAFETY_SECTOR = "safety"


def _pick(cls: type[Any], section: object, **extra: Any) -> Any:
    """Build ``cls`` from the same-named keys of a config section."""
    names = {f.name for f in dataclasses.fields(cls)}
    values = {k: v for k, v in dataclasses.asdict(section).items() if k in names}  # type: ignore[call-overload]
    values.update(extra)
    return cls(**values)


def follower_params(cfg: Config) -> FollowerParams:
    """``[follower]`` (and ``limits.max_steering``) as the follower's parameters, with
    the wheels' reach each way where ``[vesc]``'s servo clamp stops them short of it."""
    v = cfg.vesc
    ends = sorted(
        (s - v.steering_to_servo_offset) / v.steering_to_servo_gain
        for s in (v.servo_min, v.servo_max)
    )
    p: FollowerParams = _pick(
        FollowerParams,
        cfg.follower,
        max_steering=cfg.limits.max_steering,
        reach_left=max(ends[1], 0.0),
        reach_right=max(-ends[0], 0.0),
    )
    return p


def safety_params(cfg: Config) -> SafetyParams:
    """``[safety]`` as the safety controller's parameters.

    ``lidar.timeout`` ("s without a scan before safety stops the car") and
    ``safety.stale_age`` state the same rule; the stricter of the two applies.
    """
    p: SafetyParams = _pick(
        SafetyParams,
        cfg.safety,
        stale_age=min(cfg.safety.stale_age, cfg.lidar.timeout),
        lidar_x=cfg.lidar.mount_x,
        lidar_y=cfg.lidar.mount_y,
        wheelbase=cfg.follower.wheelbase,
        max_steering=cfg.limits.max_steering,
        steering_rate=cfg.limits.max_steering_rate,
    )
    return p


def limits(cfg: Config) -> Limits:
    """``[limits]`` as the arbiter's output limits."""
    lim: Limits = _pick(Limits, cfg.limits)
    return lim


def conversion(cfg: Config) -> AckermannConversion:
    """``[vesc]``'s Ackermann gains and clamps."""
    conv: AckermannConversion = _pick(AckermannConversion, cfg.vesc)
    return conv


def make_arbiter(cfg: Config, on_transition: Any = None) -> Arbiter:
    """The three-input arbiter configured from ``[arbiter]`` and ``[limits]``."""
    a = cfg.arbiter
    return Arbiter.with_defaults(
        limits(cfg),
        priorities=(a.teleop_priority, a.safety_priority, a.navigation_priority),
        timeouts=(a.teleop_timeout, a.safety_timeout, a.navigation_timeout),
        on_transition=on_transition,
    )


def has_returns(scan: LaserScan) -> bool:
    """Whether ``scan`` holds at least one real return (a finite range above zero)."""
    r = scan.ranges
    return bool(np.any(np.isfinite(r) & (r > 0.0)))


class ControlStack:
    """Follower, safety controller, arbiter and Ackermann conversion, wired as the runtime runs them."""

    def __init__(self, cfg: Config, on_transition: Any = None) -> None:
        self.cfg = cfg
        self.arbiter = make_arbiter(cfg, on_transition)
        self.follower = WallFollower(follower_params(cfg))
        self.safety = SafetyController(safety_params(cfg))
        self.conversion = conversion(cfg)
        self.last_output: ArbiterOutput | None = None
        #: Cone scans with no return at all (ignored by safety; logged once per streak).
        self.empty_scans = 0
        self._empty_streak = False

    @property
    def sectors(self) -> dict[str, tuple[float, float]]:
        """The robot-frame sectors (rad) the follower and safety need from the assembler.

        The safety sector is the cone widened by the parallax of the LIDAR's offset
        from the robot origin: a point near the car inside the cone (robot frame) is
        seen at a larger sensor azimuth, and the sector must not close before the
        rotor reaches it. The widening covers every point the sensor can return
        (down to ``lidar.range_min``); safety still judges only its cone.
        """
        lo, hi = self.safety.cone
        offset = math.hypot(self.cfg.lidar.mount_x, self.cfg.lidar.mount_y)
        edge = max(abs(lo), abs(hi))
        near = max(self.cfg.lidar.range_min, 1e-3)
        widen = math.asin(min(1.0, offset * math.sin(edge) / near))
        return {FOLLOWER_SECTOR: self.follower.sector, SAFETY_SECTOR: (lo - widen, hi + widen)}

    def on_side_scan(self, scan: LaserScan, now: float) -> Drive | None:
        """Follower step: submit to navigation; None (counted) when there is no wall estimate."""
        drive = self.follower.update(scan)
        if drive is not None:
            # A command is only as fresh as the data behind it: it is stamped with the
            # scan's newest point, so one computed from old data (a sector closed by its
            # timeout after the LIDAR went silent) expires with that data, not 0.2 s later.
            stamp = scan.stamp if math.isfinite(scan.stamp) else now
            self.arbiter.submit(NAVIGATION, drive, min(now, stamp))
            # While safety is in STOP its zero must outrank this command before it can be
            # sent: a navigation command that revives (after a LIDAR outage, say) must not
            # reach the wire in the gap before safety's next scan or tick.
            self._apply_safety(now)
        return drive

    def commanded_speed(self, now: float) -> float:
        """The speed safety must plan for: what navigation asks for, or what was last sent.

        While autonomy is enabled that is at least the follower's cruise speed, even in
        a moment when its command has lapsed (a scan with no wall estimate): otherwise
        safety would judge the path at zero speed, release, and the follower's next
        command could go out before the next cone scan judged it at speed.
        """
        nav = self.arbiter.live_command(NAVIGATION, now)
        sent = self.arbiter.last_output.speed
        cruise = self.follower.params.speed if self.arbiter.gate(NAVIGATION) else 0.0
        return max(sent, nav.speed if nav is not None else 0.0, cruise)

    def on_cone_scan(
        self,
        scan: LaserScan,
        now: float,
        measured_speed: float = float("nan"),
        speed_fresh: bool = False,
    ) -> SafetyStatus:
        """Safety step on the front cone, using the follower's latest wall line."""
        if not has_returns(scan):
            # Every range inf or zero: the sensor saw nothing at all (blinded, or sending
            # empty packets), which is no data, not a clear path. The scan does not
            # refresh safety's freshness, so the stale rule stops the car if it persists.
            self.empty_scans += 1
            if not self._empty_streak:
                log.warning("safety.empty_scan", stamp=round(scan.stamp, 4), total=self.empty_scans)
            self._empty_streak = True
            return self.on_tick(now)
        self._empty_streak = False
        sent = self.arbiter.last_output
        status = self.safety.update(
            scan,
            self.follower.line,
            now,
            measured_speed,
            speed_fresh,
            self.commanded_speed(now),
            steering=self._path_steering(now),
            steering_now=sent.steering,
            sent_speed=sent.speed,
        )
        self._apply_safety(now)
        return status

    def _path_steering(self, now: float) -> float:
        """The steering the car will follow: navigation's, or what was last sent."""
        nav = self.arbiter.live_command(NAVIGATION, now)
        return nav.steering if nav is not None else self.arbiter.last_output.steering

    def on_tick(self, now: float) -> SafetyStatus:
        """The fixed-rate step: safety's stale-scan watchdog."""
        status = self.safety.check_stale(now)
        self._apply_safety(now)
        return status

    def _apply_safety(self, now: float) -> None:
        # Safety caps navigation's speed to what the path allows. In STOP it also outranks
        # navigation with a zero (unsmoothed) whenever navigation drives, holding the wheels
        # where they are: the stop safety judged brakes on that arc. Out of STOP it
        # withdraws that zero at once rather than letting it time out.
        self.arbiter.cap_speed(NAVIGATION, self.safety.speed_cap)
        if self.safety.state is SafetyState.STOP:
            nav = self.arbiter.live_command(NAVIGATION, now)
            if nav is not None and nav.speed != 0.0:
                stop = self.safety.command(self.arbiter.last_output.steering)
                assert stop is not None
                self.arbiter.submit(SAFETY, stop, now)
        else:
            self.arbiter.withdraw(SAFETY)

    def output(self, now: float) -> tuple[ArbiterOutput, VescCommand]:
        """The arbiter's limited output at ``now`` and its VESC command."""
        out = self.arbiter.output(now)
        self.last_output = out
        return out, self.conversion.command(out.drive)

    def zero_command(self) -> VescCommand:
        """The stop command sent on every exit path."""
        return self.conversion.stop()


__all__ = ["FOLLOWER_SECTOR", "SAFETY_SECTOR", "ControlStack", "Transition"]
