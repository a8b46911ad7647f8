"""The runtime's configuration: one TOML file parsed into frozen dataclasses.

Every setting is declared once, here, with its default, its allowed values and a
one-line description. The same declarations drive validation (``load_config``),
the documented default file (``default_toml``) and ``racecar config check``.

Units are SI unless the key's name carries the unit (``mount_yaw_deg``).
Validation collects every error before failing, and each message names the
dotted key and what is allowed, so a user fixes a file in one pass.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 (JetPack 6)
    import tomli as tomllib


class ConfigError(Exception):
    """A config file that cannot be used. ``errors`` lists every problem found."""

    def __init__(self, errors: Sequence[str], source: str = "config") -> None:
        self.errors = list(errors)
        self.source = source
        super().__init__(f"{source}: " + "; ".join(self.errors))


def setting(
    default: Any,
    doc: str,
    *,
    min: float | None = None,
    max: float | None = None,
    choices: Sequence[Any] | None = None,
    min_exclusive: bool = False,
    kind: str | None = None,
) -> Any:
    """Declare one config key: its default, description and allowed values.

    A string without ``choices`` has a ``kind`` (see ``STRING_KINDS``) that says what
    it must look like, so nothing ``config check`` accepts fails later at start.
    """
    meta = {
        "doc": doc,
        "min": min,
        "max": max,
        "choices": choices,
        "min_exclusive": min_exclusive,
        "kind": kind,
    }
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class LidarConfig:
    """The Velodyne: UDP input, model, mount pose and scan assembly."""

    model: str = setting(
        "VLP-16",
        "sensor model; overrides the packet's factory byte ('auto' trusts the byte)",
        choices=("auto", "VLP-16", "VLP-32C", "HDL-32E"),
    )
    host: str = setting("0.0.0.0", "local address the data port binds to", kind="ip")
    port: int = setting(2368, "UDP data port", min=1, max=65535)
    position_port: int = setting(
        8308, "UDP position (GPS/PPS) port; 0 disables it", min=0, max=65535
    )
    sensor_ip: str = setting(
        "", "only accept packets from this source IP ('' accepts any)", kind="ip_or_empty"
    )
    sensor_port: int = setting(
        0,
        "only accept packets sent from this UDP port (0 accepts any; a Velodyne sends "
        "from its data port)",
        min=0,
        max=65535,
    )
    rcvbuf_bytes: int = setting(
        1 << 20, "SO_RCVBUF requested for the data socket", min=212992, max=1 << 28
    )
    timeout: float = setting(
        0.25, "s without a scan before safety stops the car", min=0.05, max=5.0
    )
    rotation_timeout: float = setting(
        0.3, "s after which a rotation with lost packets is closed", min=0.05, max=5.0
    )
    cut_angle_deg: float = setting(
        0.0,
        "sensor azimuth (deg, clockwise from the sensor's front) where rotations are cut",
        min=0.0,
        max=360.0,
    )
    scan_mode: str = setting(
        "band",
        "2-D scan from the ring nearest horizontal ('ring') or a z band ('band')",
        choices=("ring", "band"),
    )
    bin_width_deg: float = setting(0.25, "angular bin width of the 2-D scan", min=0.05, max=5.0)
    range_min: float = setting(0.4, "m; nearer returns are dropped", min=0.0, max=10.0)
    range_max: float = setting(30.0, "m; farther returns are dropped", min=1.0, max=200.0)
    z_min: float = setting(
        0.05,
        "m above the ground, robot frame; lower bound of the 'band' scan (above the floor)",
        min=-5.0,
        max=5.0,
    )
    z_max: float = setting(0.5, "m, robot frame; upper bound of the 'band' scan", min=-5.0, max=5.0)
    mount_x: float = setting(
        0.275, "m; sensor position ahead of the robot origin (rear axle)", min=-2.0, max=2.0
    )
    mount_y: float = setting(0.0, "m; sensor position left of the robot origin", min=-2.0, max=2.0)
    mount_z: float = setting(
        0.15,
        "m; sensor height above the ground (the robot origin is on the ground)",
        min=-1.0,
        max=3.0,
    )
    mount_yaw_deg: float = setting(
        0.0, "deg; sensor yaw in the robot frame (the lab report's car: 60)", min=-180.0, max=180.0
    )
    mount_roll_deg: float = setting(0.0, "deg; sensor roll", min=-90.0, max=90.0)
    mount_pitch_deg: float = setting(0.0, "deg; sensor pitch", min=-90.0, max=90.0)
    trigger: str = setting(
        "sector",
        "run control when its sector is complete ('sector') or at the end of the rotation",
        choices=("sector", "rotation"),
    )


@dataclass(frozen=True)
class VescConfig:
    """The VESC: transport, polling and the Ackermann conversion."""

    transport: str = setting("serial", "how the VESC is reached", choices=("serial", "can"))
    port: str = setting("/dev/vesc", "serial device (udev rule gives /dev/vesc)", kind="path")
    baudrate: int = setting(
        115200, "serial baud rate (USB CDC ignores it)", min=9600, max=4_000_000
    )
    can_interface: str = setting("socketcan", "python-can interface name", kind="name")
    can_channel: str = setting("can0", "python-can channel", kind="name")
    can_bitrate: int = setting(500000, "CAN bit rate", min=10000, max=1000000)
    controller_id: int = setting(0, "the VESC's CAN controller id", min=0, max=254)
    poll_hz: float = setting(
        20.0,
        "GET_VALUES poll rate; safety reads the measured speed once per cone scan (10 a "
        "second at 600 RPM), so 20 Hz gives each scan a sample at most 50 ms old",
        min=1.0,
        max=500.0,
    )
    reply_timeout: float = setting(0.1, "s to wait for a GET_VALUES reply", min=0.005, max=2.0)
    telemetry_stale: float = setting(
        0.2,
        "s after which telemetry is stale and safety uses the commanded speed",
        min=0.01,
        max=5.0,
    )
    reconnect_max: float = setting(
        0.5, "s; the longest wait between reconnect tries", min=0.05, max=5.0
    )
    speed_to_erpm_gain: float = setting(
        4614.0, "ERPM per m/s (MIT racecar-v2); not 0", min=-100000.0, max=100000.0
    )
    speed_to_erpm_offset: float = setting(0.0, "ERPM at zero speed", min=-100000.0, max=100000.0)
    steering_to_servo_gain: float = setting(
        -1.2135, "servo fraction per rad; not 0", min=-10.0, max=10.0
    )
    steering_to_servo_offset: float = setting(
        0.5304, "servo fraction at zero steering", min=0.0, max=1.0
    )
    servo_min: float = setting(0.15, "servo clamp, low", min=0.0, max=1.0)
    servo_max: float = setting(0.85, "servo clamp, high", min=0.0, max=1.0)
    erpm_min: float = setting(
        -23250.0, "ERPM clamp, low (F1TENTH, about -5 m/s)", min=-100000.0, max=0.0
    )
    erpm_max: float = setting(
        23250.0, "ERPM clamp, high (F1TENTH, about 5 m/s)", min=0.0, max=100000.0
    )
    firmware_timeout: float = setting(
        1.0,
        "s; the VESC's own command timeout as set in VESC Tool (App Settings, General, "
        "Timeout; 0 = disabled). The runtime cannot change it; it logs it at start",
        min=0.0,
        max=10.0,
    )
    resend_interval: float = setting(
        0.1,
        "s; a command equal to the last one written goes out again after this long (the "
        "VESC's timeout stays fed); a changed command or a stop goes out at once, every time",
        min=0.01,
        max=1.0,
    )
    stop_mode: str = setting(
        "rpm",
        "how a zero command stops the motor: SET_RPM 0 or a brake current",
        choices=("rpm", "brake"),
    )
    brake_current: float = setting(
        20.0, "A, brake current when stop_mode = 'brake'", min=0.0, max=200.0
    )


@dataclass(frozen=True)
class JoystickConfig:
    """The Linux joystick (Logitech F710 in XInput mode) and the teleop mapping."""

    device: str = setting(
        "/dev/input/js0", "joystick device (udev rule gives /dev/input/joypad)", kind="path"
    )
    reopen_interval: float = setting(
        0.5, "s between reopen attempts after an unplug", min=0.05, max=10.0
    )
    teleop_button: int = setting(4, "teleop dead-man (LB)", min=0, max=31)
    autonomy_button: int = setting(5, "autonomy dead-man (RB)", min=0, max=31)
    estop_button: int = setting(1, "latched emergency stop (B)", min=0, max=31)
    reset_button: int = setting(
        7, "releases the e-stop when no dead-man is held (START)", min=0, max=31
    )
    speed_axis: int = setting(1, "axis for speed (left stick Y)", min=0, max=31)
    speed_invert: bool = setting(True, "stick up is negative on joydev, so invert")
    speed_scale: float = setting(2.0, "m/s at full stick", min=0.0, max=10.0)
    steering_axis: int = setting(3, "axis for steering (right stick X)", min=0, max=31)
    steering_invert: bool = setting(
        True, "stick right is positive on joydev; REP 103 steers left positive"
    )
    steering_scale: float = setting(0.34, "rad at full stick", min=0.0, max=1.0)
    deadzone: float = setting(0.05, "stick fraction treated as zero", min=0.0, max=0.5)
    repeat_hz: float = setting(50.0, "teleop re-submit rate while LB is held", min=10.0, max=500.0)
    state_directory: str = setting(
        "",
        "where the e-stop latch is kept across restarts ('' = $STATE_DIRECTORY, which "
        "systemd's StateDirectory= sets; with neither it is not kept)",
        kind="directory",
    )


@dataclass(frozen=True)
class FollowerConfig:
    """The wall follower: side, set points, the law and its geometry (docs/control.md)."""

    side: str = setting("right", "wall to follow", choices=("left", "right"))
    distance: float = setting(1.0, "m, desired distance to the wall", min=0.1, max=5.0)
    speed: float = setting(1.0, "m/s, the top speed (the road may ask for less)", min=0.0, max=10.0)
    law: str = setting(
        "pursuit",
        "'pursuit' on the offset path, or the lab report's PD ('report')",
        choices=("pursuit", "report"),
    )
    lookahead_time: float = setting(
        0.8, "s; pursuit look-ahead = this * speed (sets the loop's bandwidth)", min=0.2, max=5.0
    )
    lookahead_min: float = setting(
        1.5, "m; shortest pursuit look-ahead (> the tightest turn radius)", min=0.2, max=10.0
    )
    lookahead_max: float = setting(3.0, "m; longest pursuit look-ahead", min=0.2, max=10.0)
    clearance: float = setting(
        0.3, "m the path keeps from every return (half width + margin)", min=0.0, max=2.0
    )
    bridge_length: float = setting(
        1.5, "m; a gap in the followed wall up to this long is bridged", min=0.0, max=5.0
    )
    bridge_depth: float = setting(
        0.5, "m; ... and up to this deep (a recess, a doorway)", min=0.0, max=5.0
    )
    sector_deg: float = setting(
        150.0, "deg, pursuit sector from the side's perpendicular forward", min=30.0, max=180.0
    )
    rear_deg: float = setting(
        45.0, "deg, pursuit sector behind the side's perpendicular", min=0.0, max=90.0
    )
    outlier_k: float = setting(
        3.0, "drop range spikes beyond k*MAD from their neighbours' median", min=0.5, max=20.0
    )
    min_points: int = setting(8, "fewer kept points than this is 'no estimate'", min=2, max=1000)
    fit: str = setting("huber", "line fit", choices=("lsq", "huber", "ransac"))
    kp: float = setting(2.9, "report law: P gain on the distance error (p1)", min=0.0, max=100.0)
    kd: float = setting(2.0, "report law: D gain on the error rate (p2)", min=0.0, max=100.0)
    kslope: float = setting(0.1, "report law: gain on the wall's slope m (p3)", min=0.0, max=100.0)
    ki: float = setting(0.0, "report law: I gain (0 disables it)", min=0.0, max=100.0)
    integral_limit: float = setting(
        0.5, "m*s, report law: anti-windup clamp of the integral", min=0.0, max=100.0
    )
    speed_schedule: str = setting(
        "none",
        "report law: slow down with |steering| or its curvature",
        choices=("none", "steering", "curvature"),
    )
    min_speed: float = setting(0.5, "m/s, the slowest the road slows the car to", min=0.0, max=10.0)
    wheelbase: float = setting(
        0.325, "m, the bicycle model's wheelbase (kappa = tan(steer)/L)", min=0.05, max=2.0
    )
    lateral_accel: float = setting(
        2.0, "m/s^2 allowed in turns (sets the speed in corners)", min=0.1, max=20.0
    )


@dataclass(frozen=True)
class SafetyConfig:
    """The safety controller: front cone, footprint and the DRIVE/STOP rules."""

    cone_deg: float = setting(
        180.0,
        "deg, full width of the sector ahead that safety watches; the swept path is "
        "judged inside it (at full lock the path leaves a 40-degree cone within 1 m)",
        min=5.0,
        max=180.0,
    )
    wall_tolerance: float = setting(
        0.15, "m; points this near the followed wall are ignored", min=0.0, max=2.0
    )
    front_offset: float = setting(0.25, "m from the LIDAR to the front bumper", min=0.0, max=2.0)
    rear_offset: float = setting(
        0.12, "m from the rear axle back to the car's rear edge", min=0.0, max=2.0
    )
    half_width: float = setting(0.15, "m, half the car's width", min=0.0, max=1.0)
    corridor_margin: float = setting(
        0.05, "m added to half_width for the swept corridor", min=0.0, max=1.0
    )
    brake_decel: float = setting(4.0, "m/s^2 the car can brake at", min=0.5, max=20.0)
    cap_decel: float = setting(
        2.0,
        "m/s^2 the speed cap is planned with (below brake_decel and limits.max_decel)",
        min=0.1,
        max=20.0,
    )
    response_time: float = setting(
        0.3,
        "s the drive takes to follow a lower speed (a scan period and the speed loop's lag), "
        "added to latency when planning the speed cap",
        min=0.0,
        max=2.0,
    )
    creep_speed: float = setting(
        0.3, "m/s; below this the path is blocked and safety stops the car", min=0.05, max=2.0
    )
    latency: float = setting(0.1, "s from a scan to braking", min=0.0, max=2.0)
    margin: float = setting(0.25, "m kept free in front of the bumper", min=0.0, max=5.0)
    ttc_threshold: float = setting(0.4, "s; time-to-collision below this stops", min=0.0, max=5.0)
    hold_time: float = setting(
        0.5, "s the path must stay clear before STOP -> DRIVE", min=0.0, max=10.0
    )
    hold_max: float = setting(
        4.0, "s; the hold time doubles up to this on repeated stops", min=0.0, max=60.0
    )
    restop_window: float = setting(
        2.0, "s; a stop this soon after a release doubles the hold time", min=0.0, max=60.0
    )
    stale_age: float = setting(0.25, "s; an older scan means STOP", min=0.02, max=5.0)
    moving_margin: float = setting(
        0.5, "m the path is widened by while something moves near it", min=0.0, max=3.0
    )
    moving_memory: float = setting(
        2.0,
        "s the widening lasts after a thing that may move (one that stopped the car, or "
        "was seen moving) was last seen",
        min=0.0,
        max=30.0,
    )


@dataclass(frozen=True)
class ArbiterConfig:
    """The priority arbiter's inputs and its output loop."""

    teleop_priority: int = setting(100, "teleop input priority (higher wins)", min=0, max=1000)
    teleop_timeout: float = setting(0.2, "s before a teleop command expires", min=0.01, max=5.0)
    safety_priority: int = setting(50, "safety input priority", min=0, max=1000)
    safety_timeout: float = setting(0.2, "s before a safety command expires", min=0.01, max=5.0)
    navigation_priority: int = setting(10, "navigation input priority", min=0, max=1000)
    navigation_timeout: float = setting(
        0.2, "s before a navigation command expires", min=0.01, max=5.0
    )
    rate_hz: float = setting(50.0, "output loop rate (re-send, expiry, zero)", min=5.0, max=500.0)


@dataclass(frozen=True)
class LimitsConfig:
    """The output limits stage, applied after the arbiter."""

    max_speed: float = setting(4.0, "m/s forward", min=0.0, max=20.0)
    max_reverse: float = setting(1.0, "m/s reverse (a positive number)", min=0.0, max=20.0)
    max_steering: float = setting(0.34, "rad, |steering|", min=0.0, max=1.0)
    max_accel: float = setting(3.5, "m/s^2 when speeding up", min=0.1, max=50.0)
    max_decel: float = setting(
        3.5, "m/s^2 when slowing on command (safety zeros are not smoothed)", min=0.1, max=50.0
    )
    max_steering_rate: float = setting(3.2, "rad/s", min=0.1, max=50.0)


@dataclass(frozen=True)
class LoggingConfig:
    """structlog output."""

    level: str = setting("info", "log level", choices=("debug", "info", "warning", "error"))
    format: str = setting(
        "auto",
        "'json' lines (journald), 'console', or 'auto' (console on a TTY)",
        choices=("auto", "json", "console"),
    )
    summary_interval: float = setting(1.0, "s between health summary lines", min=0.1, max=60.0)


@dataclass(frozen=True)
class RecordingConfig:
    """MCAP recording of the run."""

    enabled: bool = setting(False, "record this run to MCAP")
    directory: str = setting(
        "recordings", "where recordings go (relative to the working directory)", kind="path"
    )
    max_file_mb: float = setting(256.0, "MB before the file rotates", min=1.0, max=100000.0)
    raw_packets: bool = setting(True, "record raw Velodyne packets (enough to replay bit-exactly)")


@dataclass(frozen=True)
class Config:
    """The whole runtime configuration."""

    lidar: LidarConfig = field(default_factory=LidarConfig)
    vesc: VescConfig = field(default_factory=VescConfig)
    joystick: JoystickConfig = field(default_factory=JoystickConfig)
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    arbiter: ArbiterConfig = field(default_factory=ArbiterConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)


SECTIONS: dict[str, type[Any]] = {f.name: f.default_factory for f in dataclasses.fields(Config)}  # type: ignore[misc]

# --------------------------------------------------------------------------- validation

_T = TypeVar("_T")


def _ip(value: str) -> str | None:
    try:
        ipaddress.ip_address(value)
    except ValueError:
        return "is not an IP address (like 192.168.1.201; no host names)"
    return None


def _ip_or_empty(value: str) -> str | None:
    return None if value == "" else _ip(value)


def _path(value: str) -> str | None:
    if not value.strip():
        return "must not be empty"
    if "\0" in value:
        return "must not contain a NUL byte"
    return None


def _directory(value: str) -> str | None:
    return None if value == "" else _path(value)


def _name(value: str) -> str | None:
    if not value or value != value.strip():
        return "must be a non-empty name without surrounding spaces"
    return None


#: What a string key of each kind must look like: value -> the problem, or None.
STRING_KINDS: dict[str, Callable[[str], str | None]] = {
    "ip": _ip,
    "ip_or_empty": _ip_or_empty,
    "path": _path,
    "directory": _directory,
    "name": _name,
}


def _type_name(tp: type[Any]) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}[tp]


def _check_value(
    path: str, value: Any, tp: type[Any], meta: Mapping[str, Any]
) -> tuple[Any, list[str]]:
    """Check one value against its declared type and range; return it coerced."""
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if tp is bool and not isinstance(value, bool):
        return value, [f"{path}: expected {_type_name(tp)}, got {value!r}"]
    if tp is not bool and (isinstance(value, bool) or not isinstance(value, tp)):
        return value, [f"{path}: expected {_type_name(tp)}, got {value!r}"]
    errors: list[str] = []
    kind = meta.get("kind")
    if kind is not None and isinstance(value, str):
        problem = STRING_KINDS[kind](value)
        if problem is not None:
            errors.append(f"{path}: {value!r} {problem}")
    if isinstance(value, float) and not math.isfinite(value):
        errors.append(f"{path}: must be finite, got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        allowed = ", ".join(repr(c) for c in choices)
        errors.append(f"{path}: {value!r} is not allowed; choose one of {allowed}")
    lo, hi = meta.get("min"), meta.get("max")
    if isinstance(value, (int, float)) and not isinstance(value, bool) and not errors:
        too_low = lo is not None and (value <= lo if meta.get("min_exclusive") else value < lo)
        too_high = hi is not None and value > hi
        if too_low or too_high:
            if lo is not None and hi is not None:
                allowed = f"from {lo:g} to {hi:g}"
            elif lo is not None:
                allowed = f"at least {lo:g}"
            else:
                allowed = f"at most {hi:g}"
            errors.append(f"{path}: {value!r} is out of range; allowed {allowed}")
    return value, errors


def _build_section(name: str, cls: type[_T], raw: Any) -> tuple[_T | None, list[str]]:
    if not isinstance(raw, Mapping):
        return None, [f"{name}: expected a table [{name}], got {raw!r}"]
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    errors: list[str] = []
    values: dict[str, Any] = {}
    for key, value in raw.items():
        path = f"{name}.{key}"
        if key not in fields:
            known = ", ".join(sorted(fields))
            errors.append(f"{path}: unknown key; known keys in [{name}] are: {known}")
            continue
        coerced, errs = _check_value(path, value, hints[key], fields[key].metadata)
        errors.extend(errs)
        values[key] = coerced
    if errors:
        return None, errors
    return cls(**values), []


def _cross_checks(cfg: Config) -> list[str]:
    """Rules that involve more than one key."""
    errors: list[str] = []
    a = cfg.arbiter
    prios = {
        "teleop": a.teleop_priority,
        "safety": a.safety_priority,
        "navigation": a.navigation_priority,
    }
    if len(set(prios.values())) != len(prios):
        errors.append(f"arbiter.*_priority: priorities must be unique, got {prios}")
    if not a.teleop_priority > a.safety_priority > a.navigation_priority:
        errors.append(
            "arbiter.*_priority: must order teleop > safety > navigation "
            f"(got {a.teleop_priority}, {a.safety_priority}, {a.navigation_priority})"
        )
    slowest = min(cfg.safety.brake_decel, cfg.limits.max_decel)
    if cfg.safety.cap_decel > slowest:
        # The car must be able to follow the cap's braking curve, or the cap is no
        # better than a late stop.
        errors.append(
            f"safety.cap_decel: must be at most safety.brake_decel and limits.max_decel "
            f"({cfg.safety.cap_decel} > {slowest})"
        )
    if cfg.vesc.servo_min >= cfg.vesc.servo_max:
        errors.append(
            f"vesc.servo_min: must be below vesc.servo_max ({cfg.vesc.servo_min} >= {cfg.vesc.servo_max})"
        )
    if cfg.vesc.telemetry_stale < 2.0 / cfg.vesc.poll_hz:
        errors.append(
            f"vesc.telemetry_stale: must be at least two GET_VALUES periods (2 / vesc.poll_hz "
            f"= {2.0 / cfg.vesc.poll_hz:g} s), or one late reply makes the speed stale"
        )
    timeout = cfg.vesc.firmware_timeout
    if timeout > 0.0 and cfg.vesc.resend_interval > 0.5 * timeout:
        errors.append(
            f"vesc.resend_interval: must be at most half of vesc.firmware_timeout, so one lost "
            f"frame does not let the VESC time out ({cfg.vesc.resend_interval} > {0.5 * timeout})"
        )
    if cfg.lidar.z_min >= cfg.lidar.z_max:
        errors.append(
            f"lidar.z_min: must be below lidar.z_max ({cfg.lidar.z_min} >= {cfg.lidar.z_max})"
        )
    if cfg.lidar.range_min >= cfg.lidar.range_max:
        errors.append("lidar.range_min: must be below lidar.range_max")
    if cfg.vesc.speed_to_erpm_gain == 0.0:
        errors.append("vesc.speed_to_erpm_gain: must not be 0")
    if cfg.vesc.steering_to_servo_gain == 0.0:
        errors.append("vesc.steering_to_servo_gain: must not be 0 (no steering at all)")
    buttons = {
        "teleop_button": cfg.joystick.teleop_button,
        "autonomy_button": cfg.joystick.autonomy_button,
        "estop_button": cfg.joystick.estop_button,
        "reset_button": cfg.joystick.reset_button,
    }
    if len(set(buttons.values())) != len(buttons):
        errors.append(f"joystick.*_button: buttons must be distinct, got {buttons}")
    if cfg.follower.speed > cfg.limits.max_speed:
        errors.append(
            f"follower.speed: {cfg.follower.speed} exceeds limits.max_speed {cfg.limits.max_speed}"
        )
    if cfg.follower.lookahead_min > cfg.follower.lookahead_max:
        errors.append(
            f"follower.lookahead_min: {cfg.follower.lookahead_min} exceeds "
            f"follower.lookahead_max {cfg.follower.lookahead_max}"
        )
    return errors


def config_from_dict(raw: Mapping[str, Any], source: str = "config") -> Config:
    """Build a validated ``Config`` from parsed TOML; raise ``ConfigError`` listing every problem."""
    errors: list[str] = []
    sections: dict[str, Any] = {}
    for name, value in raw.items():
        if name not in SECTIONS:
            errors.append(f"{name}: unknown section; known sections are: {', '.join(SECTIONS)}")
            continue
        section, errs = _build_section(name, SECTIONS[name], value)
        errors.extend(errs)
        if section is not None:
            sections[name] = section
    if errors:
        raise ConfigError(errors, source)
    cfg = Config(**sections)
    errors = _cross_checks(cfg)
    if errors:
        raise ConfigError(errors, source)
    return cfg


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML config file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"cannot read {p}: {exc.strerror or exc}"], str(p)) from exc
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"not valid TOML: {exc}"], str(p)) from exc
    return config_from_dict(raw, str(p))


def replace(cfg: Config, **sections: Mapping[str, Any]) -> Config:
    """A copy of ``cfg`` with some keys changed, validated like a file: ``replace(cfg, follower={"side": "left"})``."""
    raw = to_dict(cfg)
    for name, values in sections.items():
        raw.setdefault(name, {}).update(values)
    return config_from_dict(raw, "override")


def default_sim_config() -> Config:
    """The config shipped for the simulated car (``firmware_host/data/sim.toml``)."""
    text = resources.files("firmware_host").joinpath("data/sim.toml").read_text(encoding="utf-8")
    return config_from_dict(tomllib.loads(text), "firmware_host/data/sim.toml")


# --------------------------------------------------------------------------- TOML output


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The config as nested plain dicts (section -> key -> value)."""
    return {name: dataclasses.asdict(getattr(cfg, name)) for name in SECTIONS}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def to_toml(cfg: Config, *, documented: bool = False) -> str:
    """Render ``cfg`` as TOML; with ``documented``, every key carries its description and range."""
    lines: list[str] = []
    if documented:
        lines += [
            "# racecar runtime configuration. Every key is optional; these are the defaults.",
            "# Units are SI (m, s, rad, m/s) unless the key's name says otherwise.",
            "",
        ]
    for name, cls in SECTIONS.items():
        section = getattr(cfg, name)
        if documented and cls.__doc__:
            lines.append(f"# {cls.__doc__.strip().splitlines()[0]}")
        lines.append(f"[{name}]")
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            if documented:
                meta = f.metadata
                extra = ""
                if meta.get("choices") is not None:
                    extra = " (one of " + ", ".join(_toml_value(c) for c in meta["choices"]) + ")"
                elif meta.get("min") is not None or meta.get("max") is not None:
                    lo = "" if meta.get("min") is None else f"{meta['min']:g}"
                    hi = "" if meta.get("max") is None else f"{meta['max']:g}"
                    extra = f" [{lo}..{hi}]"
                lines.append(f"# {meta.get('doc', '')}{extra}")
            lines.append(f"{f.name} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)
