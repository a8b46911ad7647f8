"""The recording and the live view as a listener on the control cycle.

:class:`ChannelsListener` turns what the cycle does into messages on a
:class:`~firmware_host.recording.channels.Channels` (the MCAP recorder, the live view,
or both on one set of channels). The raw packets are logged at once, in arrival order;
everything else is queued and logged by :meth:`ChannelsListener.run`, a task that runs
once the control tasks have yielded, so recording never delays a VESC write. The
queued rest is flushed by :meth:`ChannelsListener.stop` on every exit path.

``/joystick`` is sent on every change; a viewer that subscribes later (or a seek in a
recording) would see no pad state until the next one, so the same task re-sends it,
unchanged (``"repeat": true``), after :data:`STATE_REPEAT_S` without a change.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import anyio
import structlog

from control.follower import WallFollower
from control.messages import Drive, LaserScan
from control.safety import SafetyStatus
from drivers.joystick import JoystickState
from drivers.vesc.transport import Telemetry
from firmware_host.arbiter import NAVIGATION, Transition
from firmware_host.config import Config, to_toml
from firmware_host.control_cycle import CycleListener
from firmware_host.recording.channels import CONFIG_METADATA, Channels
from firmware_host.steps import OutputStep, Step

log = structlog.get_logger(__name__)

STATE_REPEAT_S = 0.5
"""The joystick state is re-recorded (``"repeat": true``) after this long without a change."""


class ChannelsListener(CycleListener):
    """Logs the cycle's packets, scans, steps, verdicts and outputs on ``channels``.

    ``cfg`` is the run's config: it goes into the recording's metadata (replay uses the
    settings the run used) and gives the safety cone's geometry for the scene.
    """

    def __init__(self, channels: Channels, cfg: Config) -> None:
        self.channels = channels
        self._cone_half_angle = math.radians(cfg.safety.cone_deg) / 2
        self._zone_start = cfg.lidar.mount_x + cfg.safety.front_offset
        self._half_width = cfg.safety.half_width
        self._deferred: list[Callable[[], object]] = []
        self._wake = anyio.Event()
        # The pad's (live) state and the gates it left, as of its last change.
        self._joystick: tuple[JoystickState, dict[str, bool]] | None = None
        self._joystick_logged = -math.inf
        try:
            channels.add_metadata(CONFIG_METADATA, {"toml": to_toml(cfg)})
        except Exception as exc:  # a recorder problem never stops the car
            log.error("recording.metadata_failed", error=repr(exc))

    def _defer(self, record: Callable[..., object], *args: Any, **kwargs: Any) -> None:
        self._deferred.append(functools.partial(record, *args, **kwargs))
        self._wake.set()

    def _flush(self) -> None:
        deferred, self._deferred = self._deferred, []
        for record in deferred:
            record()

    async def run(self) -> None:
        async with anyio.create_task_group() as tg:
            tg.start_soon(self._write_queued)
            tg.start_soon(self._repeat_joystick)

    async def _write_queued(self) -> None:
        while True:
            await self._wake.wait()
            self._wake = anyio.Event()
            self._flush()

    async def _repeat_joystick(self) -> None:
        while True:
            await anyio.sleep(STATE_REPEAT_S)
            now = anyio.current_time()
            if self._joystick is not None and now - self._joystick_logged >= STATE_REPEAT_S:
                self._log_joystick(now, *self._joystick, repeat=True)

    def stop(self) -> None:
        self._flush()  # the last steps, before the recorder closes

    # ------------------------------------------------------------------ the cycle

    def on_packets(self, payloads: Sequence[bytes], times: Sequence[float]) -> None:
        packet = self.channels.packet
        for payload, arrival in zip(payloads, times, strict=True):
            packet(arrival, payload)

    def on_scans(self, scans: Sequence[LaserScan]) -> None:
        for scan in scans:
            if scan.sector is None:  # a whole rotation: the /scan view
                self._defer(self.channels.scan, scan.stamp, scan)

    def on_step(self, step: Step) -> None:
        self._defer(self.channels.step, step)

    def on_follower(self, now: float, drive: Drive | None, follower: WallFollower) -> None:
        line, pts = follower.line, follower.points
        kept = (pts.x, pts.y) if pts is not None else ((), ())
        if drive is not None and line is not None:
            self._defer(self.channels.wall, now, line.m, line.b, *kept)
            self._defer(self.channels.command, now, NAVIGATION, drive.speed, drive.steering)
        else:
            self._defer(self.channels.wall, now, None, None, *kept)

    def on_safety(self, now: float, status: SafetyStatus, scan: LaserScan | None) -> None:
        if scan is None:
            return  # the cone's scene follows the scans
        self._defer(
            self.channels.safety,
            now,
            status.state,
            status.reason,
            status.closest_range,
            status.closest_angle,
            status.kept_x,
            status.kept_y,
            cone_half_angle=self._cone_half_angle,
            zone=(self._zone_start, self._zone_start + status.stop_distance, self._half_width),
        )

    def on_output(self, output: OutputStep, scan: LaserScan | None, written: float | None) -> None:
        # Also when the frame was dropped: the arbiter's limits stage moved on anyway.
        body = {
            "op": output.op,
            "cause": output.cause,
            "seq": output.seq,
            "sent": output.sent,
            "held": output.held,
        }
        self._defer(
            self.channels.output, output.t, output.speed, output.steering, output.active, body
        )

    def on_transition(self, transition: Transition) -> None:
        t = transition
        body = {"transition": t.reason, "previous": t.previous, "active": t.active}
        self._defer(self.channels.health, t.time, body)

    def on_telemetry(self, now: float, telemetry: Telemetry, speed: float) -> None:
        d = dataclasses.asdict(telemetry)
        d["speed"] = speed
        self._defer(self.channels.telemetry, now, d)

    def on_joystick(self, now: float, state: JoystickState, gates: dict[str, bool]) -> None:
        self._joystick = (state, gates)
        self._log_joystick(now, state, gates, repeat=False)

    def _log_joystick(
        self, now: float, state: JoystickState, gates: dict[str, bool], *, repeat: bool
    ) -> None:
        self._joystick_logged = now
        body = {
            "repeat": repeat,
            "connected": state.connected,
            "axes": {str(k): v for k, v in state.axes.items()},
            "buttons": {str(k): v for k, v in state.buttons.items()},
            **gates,
        }
        self._defer(self.channels.joystick, now, body)

    def on_health(self, now: float, summary: dict[str, object]) -> None:
        self._defer(self.channels.health, now, summary)
