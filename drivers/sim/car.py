"""The simulated car as one real-time process: world, vehicle and devices.

The runtime reaches it only through real transports, as it reaches a car:

- the VLP-16 model's packets go as UDP datagrams to ``lidar_to``;
- the simulated VESC sits on the master end of a pty (``vesc_pty``, a
  symlink re-pointed like udev's ``/dev/vesc``) or on a python-can bus
  (``vesc_can``);
- the scripted joystick writes ``js_event`` bytes into a FIFO
  (``joystick_fifo``).

A physics task steps the kinematic bicycle at ``physics_hz`` on the shared
clock, feeds it the VESC's actuator state and reports the motion back, and
the ground truth goes to ``truth.csv`` / ``obstacles.csv``. Sim time is
seconds since start on the process's monotonic clock.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio
import structlog

from drivers.sim.can_udp import open_bus
from drivers.sim.joystick import ScriptedJoystick
from drivers.sim.lidar import SimLidarSender
from drivers.sim.lidar_model import LidarFlaws, MountPose, VLP16Model
from drivers.sim.raycast import RayCaster
from drivers.sim.truth import TruthWriter
from drivers.sim.vehicle import Vehicle, VehicleParams, command_from_vesc
from drivers.sim.vesc import SimVesc, SimVescCan, SimVescPty
from drivers.sim.world import Pose2D, World
from drivers.vesc.ackermann import AckermannConversion

log = structlog.get_logger(__name__)


@dataclass
class SimCarOptions:
    """Everything the simulated car needs; the CLI fills it from its flags."""

    world: World
    start: Pose2D | None = None
    lidar_to: tuple[str, int] = ("127.0.0.1", 2368)
    vesc_pty: str | None = None
    vesc_can: str | None = None
    can_interface: str = "virtual"
    controller_id: int = 0
    joystick_fifo: str | None = None
    script: Any = ()
    duration: float | None = None
    out_dir: str | None = None
    mount: MountPose = field(default_factory=MountPose)
    flaws: LidarFlaws = field(default_factory=LidarFlaws)
    rpm: float = 600.0  # the sensor's rotation: 600 RPM is a 10 Hz scan, 1200 20 Hz
    seed: int = 1
    conversion: AckermannConversion = field(default_factory=AckermannConversion)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    physics_hz: float = 500.0
    truth_hz: float = 100.0
    lidar_return_mode: str = "strongest"  # or "last", or "dual" (1508 packets/s)


class SimCar:
    """Runs the simulated car until ``duration`` (sim time) or cancellation."""

    def __init__(self, opts: SimCarOptions) -> None:
        self.opts = opts
        self.t0 = anyio.current_time()
        world = opts.world
        self.vehicle = Vehicle(world, opts.vehicle, start=opts.start or world.start, t=0.0)
        self.vesc = SimVesc(controller_id=opts.controller_id, conversion=opts.conversion)
        self.caster = RayCaster(world, max_range=opts.flaws.max_range)
        self.lidar = VLP16Model(
            self.caster,
            pose=self.vehicle.predicted_pose,
            mount=opts.mount,
            rpm=opts.rpm,
            flaws=opts.flaws,
            seed=opts.seed,
        )
        # Built here so a benchmark can hook its ``on_send`` before ``run``.
        self.sender = SimLidarSender(
            self.lidar,
            opts.lidar_to[0],
            opts.lidar_to[1],
            clock=self.now,
            return_mode=opts.lidar_return_mode,
        )
        self.collisions = 0

    def now(self) -> float:
        """Sim time: seconds since this car was built."""
        return anyio.current_time() - self.t0

    async def _physics(self, truth: TruthWriter | None) -> None:
        period = 1.0 / self.opts.physics_hz
        truth_every = max(1, round(self.opts.physics_hz / self.opts.truth_hz))
        deadline = anyio.current_time()
        n = 0
        was_collided = False
        while True:
            deadline += period
            await anyio.sleep_until(deadline)
            speed, steering, brake = command_from_vesc(self.vesc)
            self.vehicle.command(speed, steering, brake)
            state = self.vehicle.advance(self.now(), dt=min(period, 0.005))
            self.vesc.set_motion(state.speed, state.signed_distance)
            if state.collided and not was_collided:
                self.collisions += 1
                log.warning(
                    "sim.collision", t=round(state.t, 3), x=round(state.x, 3), y=round(state.y, 3)
                )
            was_collided = state.collided
            n += 1
            if truth is not None and n % truth_every == 0:
                truth.record(state)

    async def _vesc_can(self, channel: str) -> None:
        bus = open_bus(self.opts.can_interface, channel, receive_own_messages=False)
        try:
            await SimVescCan(self.vesc, bus).run()
        finally:
            bus.shutdown()

    def _prepare(self) -> TruthWriter | None:
        """Start-up file work (blocking, before the event loop's real-time part)."""
        o = self.opts
        if o.joystick_fifo is not None and not os.path.exists(o.joystick_fifo):
            os.mkfifo(o.joystick_fifo)
        if o.out_dir is None:
            return None
        Path(o.out_dir).mkdir(parents=True, exist_ok=True)
        return TruthWriter(o.out_dir, o.world.obstacles)

    async def run(self) -> None:
        """Run every device; return after ``duration`` or when cancelled (truth flushed either way)."""
        o = self.opts
        truth = self._prepare()
        try:
            async with anyio.create_task_group() as tg:
                tg.start_soon(self._physics, truth)
                tg.start_soon(self.sender.run)
                if o.vesc_pty is not None:
                    pty = SimVescPty(self.vesc, link=o.vesc_pty)
                    pty.open()
                    tg.start_soon(pty.run)
                if o.vesc_can is not None:
                    tg.start_soon(self._vesc_can, o.vesc_can)
                if o.joystick_fifo is not None:
                    pad = ScriptedJoystick(o.joystick_fifo, o.script)
                    tg.start_soon(pad.run)
                log.info(
                    "sim.car.ready",
                    t0=self.t0,  # sim time zero on the monotonic clock, for the runtime's side
                    world=o.world.name,
                    lidar_to=f"{o.lidar_to[0]}:{o.lidar_to[1]}",
                    vesc=o.vesc_pty or o.vesc_can,
                    joystick=o.joystick_fifo,
                )
                if o.duration is not None:
                    await anyio.sleep(o.duration)
                    tg.cancel_scope.cancel()
        finally:
            if truth is not None:
                truth.close()
            state = self.vehicle.state
            log.info(
                "sim.car.stopped",
                t=round(state.t, 3),
                distance_m=round(state.distance, 2),
                collisions=self.collisions,
                vesc_commands=self.vesc.counters.commands,
                vesc_garbage=self.vesc.unframer.counters(),
            )
