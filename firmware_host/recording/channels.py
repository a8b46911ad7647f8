"""Recording the run to MCAP, and the channels the recording and the live view share.

One :class:`Channels` object owns a ``foxglove.Context`` and every channel on it. Its
methods (``packet``, ``scan``, ``wall``, ``safety``, ``command``, ``output``,
``telemetry``, ``joystick``, ``health``) are what the runtime calls from its hot path.
Sinks attach to the context: a :class:`Recorder` (which *is* a ``Channels``) adds an MCAP
file, and :class:`firmware_host.recording.live_view.LiveView` adds Foxglove's WebSocket server. A
message is built only when some sink wants its channel, so a channel nobody records or
watches costs one ``has_sinks()`` call.

Channels (frame ``base_link`` = the robot frame, REP 103):

===========================  ==========================  ===================================
topic                        schema                      content
===========================  ==========================  ===================================
``/velodyne/packets``        ``racecar.VelodynePacket``  each UDP payload, its arrival time
                             (protobuf, below)           (process clock, s) and a sequence
``/scan``                    ``foxglove.LaserScan``      the 2-D scans
``/wall``                    ``foxglove.SceneUpdate``    fitted wall line + its kept points
``/safety/cone``             ``foxglove.SceneUpdate``    the cone, stop zone, kept points
``/safety/state``            JSON                        state, reason, closest range/angle
``/arbiter/input/<name>``    JSON                        each input's commands
``/arbiter/output``          JSON                        the output command, active input,
                                                         the step number and its cause
``/control/steps``           JSON                        each control-stack step, numbered:
                                                         what replay needs besides packets
``/vesc/telemetry``          JSON                        VESC telemetry dict
``/joystick``                JSON                        axes, buttons, connected, gates;
                                                         re-sent unchanged every 0.5 s
``/health``                  JSON                        the per-second health summary
===========================  ==========================  ===================================

Time. Callers pass process-clock seconds (monotonic, ``anyio.current_time()``). A wall
clock anchor is taken once, when the channels are created; an MCAP ``log_time`` is
``anchor_wall_ns + (t - anchor_mono) * 1e9``, so the file's timestamps read as wall time in
Foxglove while intervals stay monotonic. Every JSON message also carries ``t`` itself, the
packet message carries it as a double (bit-exact for replay), and each file's
``racecar.recording`` metadata record holds the anchor.

Cost on the event loop. The MCAP writer (Rust, in the foxglove SDK) keeps the current
chunk in memory and compresses it (LZ4 by default) when it is full; the chunk bytes are
handed to a background thread that does the disk writes, so a slow SD card never blocks
the loop. See ``docs/recording.md`` for the measured cost per packet and per scan.

foxglove-sdk is an optional dependency (the ``viz`` extra): this module imports it only
when channels are created, and raises :class:`VizUnavailableError` naming the extra when
it is missing.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import json
import math
import os
import queue
import re
import struct
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from enum import Enum
from pathlib import Path
from types import ModuleType, TracebackType
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np
import numpy.typing as npt
import structlog

from control.messages import LaserScan
from firmware_host.steps import Step, step_schema, step_to_json

if TYPE_CHECKING:
    from firmware_host.config import RecordingConfig

log = structlog.get_logger(__name__)

# --------------------------------------------------------------------------- topics

TOPIC_PACKETS = "/velodyne/packets"
TOPIC_SCAN = "/scan"
TOPIC_WALL = "/wall"
TOPIC_CONE = "/safety/cone"
TOPIC_SAFETY_STATE = "/safety/state"
TOPIC_INPUT_PREFIX = "/arbiter/input/"
TOPIC_OUTPUT = "/arbiter/output"
TOPIC_STEPS = "/control/steps"
TOPIC_TELEMETRY = "/vesc/telemetry"
TOPIC_JOYSTICK = "/joystick"
TOPIC_HEALTH = "/health"

FRAME_ID = "base_link"
RECORDING_METADATA = "racecar.recording"
CONFIG_METADATA = "racecar.config"  # {"toml": the runtime's whole config}
FILE_PREFIX = "racecar"
VIZ_INSTALL_HINT = "pip install 'racecar-runtime[viz]'"

PACKET_SCHEMA_NAME = "racecar.VelodynePacket"


class VizUnavailableError(RuntimeError):
    """Recording or the live view was asked for, but the ``viz`` extra is not installed."""


def import_foxglove() -> ModuleType:
    """Import foxglove-sdk (the ``viz`` extra) or raise :class:`VizUnavailableError`."""
    try:
        import foxglove
        import foxglove.channels
        import foxglove.mcap
        import foxglove.messages
    except ImportError as exc:
        raise VizUnavailableError(
            f"recording and the live view (--viz) need the 'viz' extra: {VIZ_INSTALL_HINT}"
            f" (could not import {exc.name or 'foxglove'})"
        ) from exc
    return foxglove


# --------------------------------------------------------------------------- protobuf
# The packet channel is protobuf, like the foxglove schemas in the same file, so Foxglove
# shows its fields. The message has three fields and the descriptor is built here by hand:
# the runtime must not need the protobuf package. The tests check both against protobuf.
#
#   syntax = "proto3"; package racecar;
#   message VelodynePacket { double receive_time = 1; fixed64 seq = 2; bytes data = 3; }


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low = value & 0x7F
        value >>= 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def _pb_bytes(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _pb_varint(number: int, value: int) -> bytes:
    return _varint(number << 3) + _varint(value)


def _pb_field(name: str, number: int, pb_type: int) -> bytes:
    # FieldDescriptorProto: name=1, number=3, label=4 (1 = optional), type=5, json_name=10
    json_name = re.sub(r"_([a-z])", lambda m: m.group(1).upper(), name)
    return (
        _pb_bytes(1, name.encode())
        + _pb_varint(3, number)
        + _pb_varint(4, 1)
        + _pb_varint(5, pb_type)
        + _pb_bytes(10, json_name.encode())
    )


_TYPE_DOUBLE, _TYPE_FIXED64, _TYPE_BYTES = 1, 6, 12

PACKET_DESCRIPTOR: bytes = _pb_bytes(  # FileDescriptorSet.file
    1,
    _pb_bytes(1, b"racecar/velodyne_packet.proto")  # FileDescriptorProto.name
    + _pb_bytes(2, b"racecar")  # .package
    + _pb_bytes(  # .message_type (DescriptorProto)
        4,
        _pb_bytes(1, b"VelodynePacket")
        + _pb_bytes(2, _pb_field("receive_time", 1, _TYPE_DOUBLE))
        + _pb_bytes(2, _pb_field("seq", 2, _TYPE_FIXED64))
        + _pb_bytes(2, _pb_field("data", 3, _TYPE_BYTES)),
    )
    + _pb_bytes(12, b"proto3"),  # .syntax
)

# tag(1, fixed64) double, tag(2, fixed64) uint64, tag(3, length-delimited)
_PACKET_HEAD = struct.Struct("<BdBQB")


def encode_packet(t: float, seq: int, payload: bytes) -> bytes:
    """Encode one ``racecar.VelodynePacket`` (protobuf wire format)."""
    n = len(payload)
    length = bytes((n & 0x7F | 0x80, n >> 7)) if 128 <= n < 16384 else _varint(n)
    return b"".join(
        (_PACKET_HEAD.pack(0x09, t, 0x11, seq & 0xFFFFFFFFFFFFFFFF, 0x1A), length, payload)
    )


# --------------------------------------------------------------------------- JSON schemas


def _object_schema(
    title: str, properties: Mapping[str, Any], required: Sequence[str]
) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": dict(properties),
        "required": list(required),
        "additionalProperties": True,
    }


_T_PROP = {"type": "number", "description": "process clock (monotonic), s"}
_NUM_OR_NULL = {"type": ["number", "null"]}

COMMAND_SCHEMA = _object_schema(
    "racecar.DriveCommand",
    {
        "t": _T_PROP,
        "speed": {"type": "number", "description": "m/s"},
        "steering": {"type": "number", "description": "rad, positive left"},
    },
    ["t", "speed", "steering"],
)
OUTPUT_SCHEMA = _object_schema(
    "racecar.ArbiterOutput",
    {
        **COMMAND_SCHEMA["properties"],
        "active": {"type": ["string", "null"], "description": "the winning input, or null"},
    },
    ["t", "speed", "steering", "active"],
)
SAFETY_STATE_SCHEMA = _object_schema(
    "racecar.SafetyState",
    {
        "t": _T_PROP,
        "state": {"type": "string"},
        "reason": {"type": "string"},
        "closest_range": {**_NUM_OR_NULL, "description": "m from the LIDAR"},
        "closest_angle": {**_NUM_OR_NULL, "description": "rad, robot frame"},
    },
    ["t", "state", "reason"],
)
STEP_SCHEMA = step_schema()  # generated from the step classes
TELEMETRY_SCHEMA = _object_schema("racecar.VescTelemetry", {"t": _T_PROP}, ["t"])
JOYSTICK_SCHEMA = _object_schema(
    "racecar.Joystick",
    {
        "t": _T_PROP,
        "axes": {"type": "object", "additionalProperties": {"type": "number"}},
        "buttons": {"type": "object", "additionalProperties": {"type": "boolean"}},
        "connected": {"type": "boolean"},
        "teleop_gate": {"type": "boolean"},
        "navigation_gate": {"type": "boolean"},
        "estop": {"type": "boolean"},
        "repeat": {"type": "boolean", "description": "an unchanged state sent again"},
    },
    ["t"],
)
HEALTH_SCHEMA = _object_schema("racecar.Health", {"t": _T_PROP}, ["t"])


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot record {type(obj).__name__} as JSON")


def _finite(obj: Any) -> Any:
    # JSON has no inf/nan; Foxglove's parser rejects them. None is the honest stand-in.
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, np.floating):
        return _finite(float(obj))
    return obj


def dumps_json(obj: Any) -> bytes:
    """Compact JSON with non-finite floats as ``null`` (numpy and enums allowed)."""
    try:
        return json.dumps(
            obj, allow_nan=False, separators=(",", ":"), default=_json_default
        ).encode()
    except ValueError:
        return json.dumps(
            _finite(obj), allow_nan=False, separators=(",", ":"), default=_json_default
        ).encode()


def _enum_str(value: Any) -> str:
    return str(value.value) if isinstance(value, Enum) else str(value)


def _opt_float(value: float | None) -> float | None:
    if value is None:
        return None
    f = float(value)
    return f if math.isfinite(f) else None


# --------------------------------------------------------------------------- channels


@dataclass(frozen=True)
class TimeAnchor:
    """Maps process-clock seconds to the file's wall-clock nanoseconds."""

    wall_ns: int
    mono: float

    def to_ns(self, t: float) -> int:
        """The ``log_time`` (ns since the Unix epoch) of process-clock time ``t``."""
        return max(0, self.wall_ns + round((t - self.mono) * 1e9))


ArrayLike = npt.ArrayLike


class Channels:
    """Every recorded and streamed channel, on one foxglove ``Context``.

    ``raw_packets=False`` leaves out ``/velodyne/packets`` (a file without it cannot be
    replayed). ``mono_now`` / ``wall_now_ns`` fix the time anchor (default: now).
    ``max_points`` caps the kept points drawn per scene update (evenly decimated; the
    true count is in the entity's metadata).

    Call the logging methods from one thread (the event loop): the recorder rotates and
    flushes inside them.
    """

    def __init__(
        self,
        *,
        raw_packets: bool = True,
        mono_now: float | None = None,
        wall_now_ns: int | None = None,
        max_points: int = 256,
    ) -> None:
        fg = import_foxglove()
        self._fg = fg
        self._msg = fg.messages
        self.context = fg.Context()
        self.raw_packets = raw_packets
        self.anchor = TimeAnchor(
            wall_ns=time.time_ns() if wall_now_ns is None else int(wall_now_ns),
            mono=time.monotonic() if mono_now is None else float(mono_now),
        )
        self.max_points = max(1, int(max_points))
        self.packet_seq = 0
        ctx = self.context
        chans = fg.channels
        self._packets = (
            fg.Channel(
                TOPIC_PACKETS,
                message_encoding="protobuf",
                schema=fg.Schema(
                    name=PACKET_SCHEMA_NAME, encoding="protobuf", data=PACKET_DESCRIPTOR
                ),
                context=ctx,
            ).base
            if raw_packets
            else None
        )
        self._scan = chans.LaserScanChannel(TOPIC_SCAN, context=ctx)
        self._wall = chans.SceneUpdateChannel(TOPIC_WALL, context=ctx)
        self._cone = chans.SceneUpdateChannel(TOPIC_CONE, context=ctx)
        self._safety = fg.Channel(TOPIC_SAFETY_STATE, schema=SAFETY_STATE_SCHEMA, context=ctx).base
        self._output = fg.Channel(TOPIC_OUTPUT, schema=OUTPUT_SCHEMA, context=ctx).base
        self._steps = fg.Channel(TOPIC_STEPS, schema=STEP_SCHEMA, context=ctx).base
        self._telemetry = fg.Channel(TOPIC_TELEMETRY, schema=TELEMETRY_SCHEMA, context=ctx).base
        self._joystick = fg.Channel(TOPIC_JOYSTICK, schema=JOYSTICK_SCHEMA, context=ctx).base
        self._health = fg.Channel(TOPIC_HEALTH, schema=HEALTH_SCHEMA, context=ctx).base
        self._inputs: dict[str, Any] = {}
        # Shared, immutable primitives: building them once keeps a scene update cheap.
        m = self._msg
        self._q_identity = m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        self._pose_identity = m.Pose(
            position=m.Vector3(x=0.0, y=0.0, z=0.0), orientation=self._q_identity
        )
        self._point_size = m.Vector3(x=0.05, y=0.05, z=0.05)
        self._colors = {
            "wall": m.Color(r=0.1, g=0.6, b=1.0, a=1.0),
            "wall_pts": m.Color(r=1.0, g=0.6, b=0.0, a=1.0),
            "drive": m.Color(r=0.2, g=0.85, b=0.3, a=1.0),
            "stop": m.Color(r=1.0, g=0.15, b=0.15, a=1.0),
            "capped": m.Color(r=1.0, g=0.65, b=0.1, a=1.0),
            "zone": m.Color(r=1.0, g=1.0, b=0.2, a=0.8),
            "cone_pts": m.Color(r=1.0, g=0.2, b=0.8, a=1.0),
        }

    # ----------------------------------------------------------------- helpers

    def _logged(self, t: float) -> None:
        """Called after every logged message; the recorder rotates and flushes here."""

    def _timestamp(self, ns: int) -> Any:
        return self._msg.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def _log_json(self, channel: Any, t: float, body: dict[str, Any]) -> None:
        channel.log(dumps_json(body), self.anchor.to_ns(t))
        self._logged(t)

    def _points(self, x: np.ndarray, y: np.ndarray, color: Any) -> list[Any]:
        n = min(x.size, y.size)
        if n == 0:
            return []
        if n > self.max_points:
            idx = np.linspace(0, n - 1, self.max_points).astype(np.intp)
            x, y = x[idx], y[idx]
        else:
            x, y = x[:n], y[:n]
        m = self._msg
        q, size = self._q_identity, self._point_size
        return [
            m.CubePrimitive(
                pose=m.Pose(position=m.Vector3(x=px, y=py, z=0.0), orientation=q),
                size=size,
                color=color,
            )
            for px, py in zip(x.tolist(), y.tolist(), strict=True)
        ]

    def _line(
        self, kind: str, xy: Sequence[tuple[float, float]], color: Any, thickness: float = 0.03
    ) -> Any:
        m = self._msg
        return m.LinePrimitive(
            type=getattr(m.LinePrimitiveLineType, kind),
            pose=self._pose_identity,
            thickness=thickness,
            points=[m.Point3(x=float(px), y=float(py), z=0.0) for px, py in xy],
            color=color,
        )

    def _kv(self, items: Mapping[str, Any]) -> list[Any]:
        return [self._msg.KeyValuePair(key=k, value=str(v)) for k, v in items.items()]

    # ----------------------------------------------------------------- hot path

    def packet(self, t: float, payload: bytes, seq: int | None = None) -> None:
        """One raw Velodyne UDP payload that arrived at process-clock time ``t``.

        ``seq`` defaults to a counter of the packets passed here.
        """
        s = self.packet_seq if seq is None else seq
        self.packet_seq += 1
        ch = self._packets
        if ch is None or not ch.has_sinks():
            return
        ch.log(encode_packet(t, s, payload), self.anchor.to_ns(t))
        self._logged(t)

    def scan(self, t: float, scan: LaserScan) -> None:
        """A 2-D scan (``foxglove.LaserScan``, stamped with ``scan.stamp``)."""
        ch = self._scan
        if not ch.has_sinks():
            return
        m = self._msg
        msg = m.LaserScan(
            timestamp=self._timestamp(self.anchor.to_ns(scan.stamp)),
            frame_id=FRAME_ID,
            pose=self._pose_identity,
            start_angle=float(scan.angle_min),
            end_angle=float(scan.angle_max),
            ranges=np.asarray(scan.ranges, dtype=np.float64).tolist(),
        )
        ch.log(msg, log_time=self.anchor.to_ns(t))
        self._logged(t)

    def wall(
        self, t: float, m: float | None, b: float | None, kept_x: ArrayLike, kept_y: ArrayLike
    ) -> None:
        """The fitted wall ``y = m x + b`` (robot frame) and the points the fit kept.

        ``m`` or ``b`` ``None`` means no fit: the line disappears, the points stay. The
        line spans the kept points' x range (0..2 m when there are none).
        """
        ch = self._wall
        if not ch.has_sinks():
            return
        x = np.asarray(kept_x, dtype=np.float64).ravel()
        y = np.asarray(kept_y, dtype=np.float64).ravel()
        ns = self.anchor.to_ns(t)
        lines = []
        if m is not None and b is not None and math.isfinite(m) and math.isfinite(b):
            x0, x1 = (float(x.min()), float(x.max())) if x.size else (0.0, 2.0)
            lines.append(
                self._line("LineStrip", [(x0, m * x0 + b), (x1, m * x1 + b)], self._colors["wall"])
            )
        entity = self._msg.SceneEntity(
            timestamp=self._timestamp(ns),
            frame_id=FRAME_ID,
            id="wall",
            frame_locked=True,
            metadata=self._kv({"t": repr(t), "m": m, "b": b, "kept": int(x.size)}),
            lines=lines,
            cubes=self._points(x, y, self._colors["wall_pts"]),
        )
        ch.log(self._msg.SceneUpdate(entities=[entity]), log_time=ns)
        self._logged(t)

    def safety(
        self,
        t: float,
        state: str | Enum,
        reason: str | Enum,
        closest_range: float | None,
        closest_angle: float | None,
        kept_x: ArrayLike = (),
        kept_y: ArrayLike = (),
        *,
        cone_half_angle: float,
        cone_range: float = 3.0,
        zone: tuple[float, float, float] | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        """The safety verdict: ``/safety/state`` (JSON) and ``/safety/cone`` (scene).

        ``cone_half_angle`` (rad) and ``cone_range`` (m) draw the cone's edges; ``zone`` =
        ``(x_start, x_end, half_width)`` (m, robot frame) draws the stop zone, e.g. the
        bumper to the stop distance across the swept corridor. ``extra`` (speed,
        stop_distance, min_ttc, ...) goes into the state message.
        """
        state_s, reason_s = _enum_str(state), _enum_str(reason)
        if self._safety.has_sinks():
            body: dict[str, Any] = {
                "t": t,
                "state": state_s,
                "reason": reason_s,
                "closest_range": _opt_float(closest_range),
                "closest_angle": _opt_float(closest_angle),
            }
            if extra:
                body.update(extra)
            self._log_json(self._safety, t, body)
        ch = self._cone
        if not ch.has_sinks():
            return
        x = np.asarray(kept_x, dtype=np.float64).ravel()
        y = np.asarray(kept_y, dtype=np.float64).ravel()
        ns = self.anchor.to_ns(t)
        color = self._colors.get(state_s.lower(), self._colors["drive"])
        ca, sa = math.cos(cone_half_angle) * cone_range, math.sin(cone_half_angle) * cone_range
        lines = [self._line("LineStrip", [(ca, sa), (0.0, 0.0), (ca, -sa)], color)]
        if zone is not None:
            x0, x1, w = (float(v) for v in zone)
            lines.append(
                self._line(
                    "LineLoop", [(x0, -w), (x1, -w), (x1, w), (x0, w)], self._colors["zone"], 0.02
                )
            )
        m = self._msg
        text = m.TextPrimitive(
            pose=m.Pose(position=m.Vector3(x=0.0, y=0.0, z=0.4), orientation=self._q_identity),
            billboard=True,
            font_size=14.0,
            scale_invariant=True,
            color=color,
            text=f"{state_s} ({reason_s})",
        )
        entity = m.SceneEntity(
            timestamp=self._timestamp(ns),
            frame_id=FRAME_ID,
            id="cone",
            frame_locked=True,
            metadata=self._kv(
                {"t": repr(t), "state": state_s, "reason": reason_s, "kept": int(x.size)}
            ),
            lines=lines,
            cubes=self._points(x, y, self._colors["cone_pts"]),
            texts=[text],
        )
        ch.log(m.SceneUpdate(entities=[entity]), log_time=ns)
        self._logged(t)

    def command(self, t: float, input_name: str, speed: float, steering: float) -> None:
        """A command submitted to the arbiter by input ``input_name``."""
        ch = self._inputs.get(input_name)
        if ch is None:
            ch = self._fg.Channel(
                TOPIC_INPUT_PREFIX + input_name, schema=COMMAND_SCHEMA, context=self.context
            ).base
            self._inputs[input_name] = ch
        if ch.has_sinks():
            self._log_json(ch, t, {"t": t, "speed": float(speed), "steering": float(steering)})

    def output(
        self,
        t: float,
        speed: float,
        steering: float,
        active: str | None,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        """The arbiter's output command and the input that won (``None``: no live input).

        ``extra`` goes into the message too: the runtime adds ``op`` (the step number),
        ``cause`` (``side``, ``cone``, ``tick``, ``joystick``), the causing scan's ``seq``
        ``sent`` (False when no frame was written) and ``held`` (True when that was
        because the VESC already had this command and its re-send was not due).
        """
        if self._output.has_sinks():
            body = {"t": t, "speed": float(speed), "steering": float(steering), "active": active}
            if extra:
                body.update(extra)
            self._log_json(self._output, t, body)

    def step(self, step: Step) -> None:
        """One numbered control-cycle step (``/control/steps``).

        With the raw packets these are every input of the control stack, so replay
        repeats the run's steps in the run's order; see ``docs/recording.md``.
        """
        if self._steps.has_sinks():
            self._log_json(self._steps, step.t, step_to_json(step))

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """A metadata record for the recording; the live view has nowhere to put it."""

    def telemetry(self, t: float, d: Mapping[str, Any]) -> None:
        """A VESC telemetry sample (any JSON-able dict)."""
        if self._telemetry.has_sinks():
            self._log_json(self._telemetry, t, {"t": t, **d})

    def joystick(self, t: float, d: Mapping[str, Any]) -> None:
        """The joystick state: ``axes``, ``buttons``, ``connected``."""
        if self._joystick.has_sinks():
            self._log_json(self._joystick, t, {"t": t, **d})

    def health(self, t: float, d: Mapping[str, Any]) -> None:
        """The per-second health summary."""
        if self._health.has_sinks():
            self._log_json(self._health, t, {"t": t, **d})


# --------------------------------------------------------------------------- file I/O


class _DiskWriter:
    """One thread that does the recorder's file writes, so a slow disk never blocks the loop.

    The loop thread only enqueues bytes. ``backlog`` is what is queued and not yet written;
    a write error is kept in ``error`` and every later write to that file is dropped.
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[tuple[str, BinaryIO, bytes | bool] | None] = queue.SimpleQueue()
        # Each counter has a single writer thread, so no lock is needed.
        self.enqueued = 0
        self.written = 0
        self.error: OSError | None = None
        self._thread = threading.Thread(target=self._run, name="racecar-recorder", daemon=True)
        # daemon: interpreter shutdown joins non-daemon threads *before* atexit hooks run,
        # so a non-daemon writer would hang an exit that forgot close(); the atexit hook
        # then drains it.
        self._thread.start()

    @property
    def backlog(self) -> int:
        """Bytes queued and not yet written."""
        return self.enqueued - self.written

    def write(self, fh: BinaryIO, data: bytes) -> None:
        self.enqueued += len(data)
        self._q.put(("w", fh, data))

    def flush(self, fh: BinaryIO) -> None:
        self._q.put(("f", fh, False))

    def close(self, fh: BinaryIO, fsync: bool) -> None:
        self._q.put(("c", fh, fsync))

    def stop(self, timeout: float = 30.0) -> bool:
        """Drain the queue and end the thread; False if it did not finish in time."""
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join(timeout)
        return not self._thread.is_alive()

    def _run(self) -> None:
        failed: set[int] = set()  # files that had a write error: later writes are dropped
        while True:
            item = self._q.get()
            if item is None:
                return
            op, fh, arg = item
            try:
                if id(fh) in failed:
                    if op == "c":
                        failed.discard(id(fh))
                        _close_quietly(fh)
                elif op == "w":
                    assert isinstance(arg, bytes)
                    fh.write(arg)
                elif op == "f":
                    fh.flush()
                else:
                    fh.flush()
                    if arg:
                        os.fsync(fh.fileno())
                    fh.close()
            except OSError as exc:
                self.error = exc
                if op == "c":
                    _close_quietly(fh)
                else:
                    failed.add(id(fh))
            finally:
                if op == "w" and isinstance(arg, bytes):
                    self.written += len(arg)


def _close_quietly(fh: BinaryIO) -> None:
    with contextlib.suppress(OSError):
        fh.close()


class _QueuedFile:
    """The file object the MCAP writer writes to: it counts and enqueues.

    The writer runs with ``disable_seeking``, so the only seeks it makes are to the
    current position, which this object tracks itself.
    """

    def __init__(self, disk: _DiskWriter, fh: BinaryIO, path: Path) -> None:
        self.disk = disk
        self.fh = fh
        self.path = path
        self.position = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        b = bytes(data)
        self.position += len(b)
        self.disk.write(self.fh, b)
        return len(b)

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        if (whence == io.SEEK_CUR and offset == 0) or (
            whence == io.SEEK_SET and offset == self.position
        ):
            return self.position
        raise io.UnsupportedOperation(
            f"the recorder's file only seeks to its end ({offset}, {whence})"
        )

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        self.disk.flush(self.fh)


# --------------------------------------------------------------------------- recorder

_COMPRESSIONS = ("lz4", "zstd", "none")
_FILE_RE = re.compile(r"^(?P<session>.+)-(?P<index>\d{3,})\.mcap$")


def session_of(path: Path) -> tuple[str, int] | None:
    """``(session, index)`` from a recorder file name, or None for another name."""
    m = _FILE_RE.match(path.name)
    return (m.group("session"), int(m.group("index"))) if m else None


class Recorder(Channels):
    """Records the channels to MCAP files that rotate by size.

    Use :meth:`open` (or :meth:`from_config`). Files are
    ``<directory>/racecar-<UTC start>-<NNN>.mcap``; a file is closed and the next one
    started once it reaches ``max_file_mb`` (within one chunk). ``close()`` finishes the
    current file (summary, index, fsync); it is idempotent, runs on ``with`` exit (also on
    an exception) and from an ``atexit`` hook as the last resort. A process killed with
    SIGKILL leaves a file without its summary: the reader still reads it up to the last
    complete chunk (at most ``flush_interval`` s or one chunk is lost).

    When the disk fails or cannot keep up (``max_backlog_mb`` queued), recording stops
    cleanly: the file is finished where it is, ``error`` says why, and the control path
    goes on.
    """

    def __init__(
        self,
        directory: Path,
        max_file_mb: float,
        *,
        raw_packets: bool,
        compression: str,
        flush_interval: float,
        max_backlog_mb: float,
        mono_now: float | None,
        wall_now_ns: int | None,
        prefix: str,
    ) -> None:
        if max_file_mb <= 0:
            raise ValueError(f"max_file_mb must be > 0, got {max_file_mb}")
        if compression not in _COMPRESSIONS:
            raise ValueError(
                f"compression must be one of {', '.join(_COMPRESSIONS)}, got {compression!r}"
            )
        super().__init__(raw_packets=raw_packets, mono_now=mono_now, wall_now_ns=wall_now_ns)
        self.directory = directory
        self.max_bytes = int(max_file_mb * 1024 * 1024)
        # Chunks of at most 256 KiB keep the compression step on the loop short (it runs
        # when a chunk fills) and bound what a hard kill loses.
        self.chunk_size = max(16 * 1024, min(256 * 1024, self.max_bytes // 8))
        self._rotate_at = max(self.max_bytes - self.chunk_size, self.max_bytes // 2)
        self.compression = compression
        self.flush_interval = flush_interval
        self.max_backlog = int(max_backlog_mb * 1024 * 1024)
        self.error: str | None = None
        self.messages = 0
        self.files: list[Path] = []
        self._closed = False
        self._writer: Any = None
        self._file: _QueuedFile | None = None
        self._last_flush = self.anchor.mono
        self._bytes_closed = 0
        self._metadata: dict[str, dict[str, str]] = {}
        directory.mkdir(parents=True, exist_ok=True)
        stamp = datetime.fromtimestamp(self.anchor.wall_ns / 1e9, tz=timezone.utc).strftime(
            "%Y%m%dT%H%M%SZ"
        )
        session = f"{prefix}-{stamp}"
        n = 1
        while any(directory.glob(f"{session}-[0-9][0-9][0-9]*.mcap")):
            n += 1  # another recording started in the same second
            session = f"{prefix}-{stamp}-{n}"
        self.session = session
        self._index = 0
        self._disk = _DiskWriter()
        try:
            self._open_file()
        except BaseException:
            self._disk.stop()
            raise
        atexit.register(self.close)
        log.info(
            "recording_started",
            file=str(self.files[-1]),
            max_file_mb=max_file_mb,
            raw_packets=raw_packets,
            compression=compression,
        )

    @classmethod
    def open(
        cls,
        directory: str | os.PathLike[str],
        max_file_mb: float = 256.0,
        raw_packets: bool = True,
        *,
        compression: str = "lz4",
        flush_interval: float = 1.0,
        max_backlog_mb: float = 64.0,
        mono_now: float | None = None,
        wall_now_ns: int | None = None,
        prefix: str = FILE_PREFIX,
    ) -> Recorder:
        """Start recording into ``directory`` (created if missing).

        ``compression``: ``lz4`` (default, cheapest on the loop), ``zstd`` (smaller,
        longer pauses when a chunk closes) or ``none``. ``flush_interval`` (s, process
        clock): the current chunk is finished at least this often, which bounds what a
        hard kill loses. Raises :class:`VizUnavailableError` without the ``viz`` extra
        and ``OSError`` when the directory is not writable.
        """
        return cls(
            Path(directory),
            max_file_mb,
            raw_packets=raw_packets,
            compression=compression,
            flush_interval=flush_interval,
            max_backlog_mb=max_backlog_mb,
            mono_now=mono_now,
            wall_now_ns=wall_now_ns,
            prefix=prefix,
        )

    @classmethod
    def from_config(cls, cfg: RecordingConfig, *, mono_now: float | None = None) -> Recorder:
        """:meth:`open` with the ``[recording]`` section's directory, size and packets."""
        return cls.open(cfg.directory, cfg.max_file_mb, cfg.raw_packets, mono_now=mono_now)

    # ----------------------------------------------------------------- files

    def _open_file(self) -> None:
        fg = self._fg
        path = self.directory / f"{self.session}-{self._index:03d}.mcap"
        fh = open(path, "xb")  # noqa: SIM115 - closed by the disk thread
        qf = _QueuedFile(self._disk, fh, path)
        compression = {
            "lz4": fg.mcap.MCAPCompression.Lz4,
            "zstd": fg.mcap.MCAPCompression.Zstd,
            "none": None,
        }[self.compression]
        options = fg.mcap.MCAPWriteOptions(
            compression=compression,
            profile="racecar",
            chunk_size=self.chunk_size,
            disable_seeking=True,
            compression_threads=0,  # compress in the calling thread, never a hidden pool
        )
        try:
            writer = fg.open_mcap(qf, context=self.context, writer_options=options)
            writer.write_metadata(
                RECORDING_METADATA,
                {
                    "session": self.session,
                    "index": str(self._index),
                    "anchor_wall_ns": str(self.anchor.wall_ns),
                    "anchor_mono": repr(self.anchor.mono),
                    "raw_packets": str(self.raw_packets).lower(),
                    "packet_seq": str(self.packet_seq),
                    "clock": "log_time = anchor_wall_ns + (t - anchor_mono) * 1e9",
                },
            )
            for name, values in self._metadata.items():
                writer.write_metadata(name, values)
        except BaseException:
            self._disk.close(fh, fsync=False)
            raise
        self._writer, self._file = writer, qf
        self.files.append(path)

    def _finish_file(self) -> None:
        writer, qf = self._writer, self._file
        self._writer = self._file = None
        if qf is None:
            return
        try:
            if writer is not None:
                writer.close()  # the summary and index go through the queue like the rest
        finally:
            self._bytes_closed += qf.position
            self._disk.close(qf.fh, fsync=True)

    def _rotate(self) -> None:
        old_writer, old_file = self._writer, self._file
        self._index += 1
        try:
            # The new sink joins the context before the old one leaves: nothing is logged
            # in between (one thread), so no message is lost or written twice.
            self._open_file()
        except OSError as exc:
            self._writer, self._file = old_writer, old_file
            self._stop_recording(f"cannot open the next file: {exc}")
            return
        try:
            old_writer.close()
        finally:
            assert old_file is not None
            self._bytes_closed += old_file.position
            self._disk.close(old_file.fh, fsync=True)
        log.info("recording_rotated", file=str(self.files[-1]), previous_bytes=old_file.position)

    def _stop_recording(self, reason: str) -> None:
        self.error = reason
        log.error(
            "recording_stopped", reason=reason, file=str(self.files[-1]) if self.files else None
        )
        try:
            self._finish_file()
        except Exception as exc:  # the car keeps driving; the file is what it is
            log.error("recording_close_failed", error=repr(exc))

    def _logged(self, t: float) -> None:
        qf = self._file
        if qf is None:
            return
        self.messages += 1
        if qf.position >= self._rotate_at:
            self._rotate()
        elif t - self._last_flush >= self.flush_interval:
            self._last_flush = t
            self._writer.flush()
        disk = self._disk
        if disk.error is not None:
            self._stop_recording(f"write failed: {disk.error}")
        elif disk.backlog > self.max_backlog:
            self._stop_recording(f"the disk is too slow: {disk.backlog} bytes queued")

    # ----------------------------------------------------------------- public

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """Write a metadata record now, and into every file the recording rotates to.

        The runtime stores its config this way (``racecar.config``), so replay uses the
        settings the run used.
        """
        record = {str(k): str(v) for k, v in values.items()}
        self._metadata[name] = record
        if self._writer is not None:
            self._writer.write_metadata(name, record)

    @property
    def active(self) -> bool:
        """True while messages are being written to a file."""
        return self._file is not None

    @property
    def current_file(self) -> Path | None:
        """The file being written, or None once stopped."""
        return self._file.path if self._file is not None else None

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the disk thread so far, over all files."""
        return self._bytes_closed + (self._file.position if self._file is not None else 0)

    def summary(self) -> dict[str, Any]:
        """A small status dict for the health summary."""
        return {
            "file": self.current_file.name if self.current_file else None,
            "files": len(self.files),
            "messages": self.messages,
            "bytes": self.bytes_written,
            "backlog_bytes": self._disk.backlog,
            "error": self.error,
        }

    def close(self) -> None:
        """Finish the current file and stop the disk thread. Idempotent."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        try:
            self._finish_file()
        finally:
            if not self._disk.stop():
                log.error("recording_disk_thread_stuck", backlog_bytes=self._disk.backlog)
            if self._disk.error is not None and self.error is None:
                self.error = f"write failed: {self._disk.error}"
            log.info(
                "recording_closed",
                files=[p.name for p in self.files],
                bytes=self.bytes_written,
                messages=self.messages,
                error=self.error,
            )

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
