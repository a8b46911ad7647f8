"""The real runtime against the simulated car, in one event loop, over real transports.

``run_sim`` builds a :class:`~drivers.sim.car.SimCar` (VLP-16 packets as UDP datagrams
on loopback, the VESC on a pty or on python-can's ``virtual`` bus) and a
:class:`~firmware_host.runtime.Runtime` configured like ``racecar sim`` does it, plays a
joystick script into a FIFO, lets the pair run for a while after the script's last step
and stops the runtime cleanly (its final zero reaches the car before the car stops). The
result carries the simulator's ground truth (``truth.csv``), samples of the runtime's
decisions taken alongside the truth, and the sim times at which the script's steps were
written to the FIFO.

Everything shares one clock: sim time is ``anyio.current_time() - car.t0``, the time
base of ``truth.csv`` and of the obstacles' scripted paths.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio
import numpy as np

from drivers.sim.car import SimCar, SimCarOptions
from drivers.sim.joystick import AXES, BUTTONS, ScriptedJoystick, Step
from drivers.sim.lidar_model import MountPose
from drivers.sim.obstacles import Obstacle
from drivers.sim.raycast import RayCaster
from drivers.sim.vehicle import VehicleParams
from drivers.sim.world import Pose2D, World, load_world
from firmware_host.commands.sim import free_udp_port, sim_config
from firmware_host.config import Config, default_sim_config, replace
from firmware_host.control_stack import conversion
from firmware_host.metrics import ErrorStats, Truth, error_stats, read_truth, true_wall_distance
from firmware_host.runtime import Runtime

MOVING = 0.05  # m/s: the truth's speed above which the car counts as moving


class TimedJoystick(ScriptedJoystick):
    """The scripted pad, noting the process time at which each step is written."""

    def __init__(self, path: str, script: str) -> None:
        super().__init__(path, script)
        self.applied: list[tuple[float, Step]] = []

    async def apply(self, step: Step) -> None:
        # Noted before the write: a reaction time measured from here is never flattered.
        self.applied.append((anyio.current_time(), step))
        await super().apply(step)


@dataclass(frozen=True)
class Sample:
    """The car's truth and the runtime's decision at one instant (sim time ``t``)."""

    t: float
    speed: float  # true wheel speed, m/s
    steering: float  # true wheel angle, rad
    active: str | None  # the arbiter's winning input
    out_speed: float  # the arbiter's limited output
    out_steering: float
    nav_speed: float | None  # the follower's live command (None when not live)
    safety: str  # "drive" / "stop"
    nav_error: float | None = None  # the follower's own distance error estimate, m
    teleop_speed: float | None = None  # teleop's live command (None when not live)
    teleop_steering: float | None = None
    safety_reason: str = ""


@dataclass
class SimRun:
    """What one run left behind."""

    out: Path
    cfg: Config
    world: World
    truth: Truth
    samples: list[Sample]
    steps: list[tuple[float, Step]]  # (sim time written, step)
    exit_code: int
    collisions: int
    safety_stops: int
    vesc_commands: int
    telemetry_seen: bool
    vehicle: VehicleParams
    extra: dict[str, Any] = field(default_factory=dict)

    def step_time(self, action: str, target: str | None = None) -> float:
        """The sim time the first step ``action`` (on ``target``, a button or axis name) went out."""
        want = None
        if target is not None:
            want = BUTTONS[target] if action in ("hold", "release") else AXES[target]
        for t, step in self.steps:
            if step.action == action and (want is None or step.target == want):
                return t
        raise AssertionError(f"the script never did {action} {target or ''}")

    def wall_error(self, t_min: float = -math.inf, t_max: float = math.inf) -> ErrorStats:
        """True distance error to the followed wall, while moving (and within the times)."""
        tr = self.truth
        f = self.cfg.follower
        e = true_wall_distance(RayCaster(self.world), tr.x, tr.y, tr.yaw, f.side) - f.distance
        keep = (tr.speed > MOVING) & (tr.t >= t_min) & (tr.t <= t_max)
        return error_stats(tr.t[keep], e[keep])

    def clearance(self, obstacle: Obstacle) -> np.ndarray[Any, np.dtype[np.float64]]:
        """Gap (m) between the car's footprint and ``obstacle`` at every truth row."""
        tr = self.truth
        centres = np.array([obstacle.position(float(t)) for t in tr.t]).reshape(-1, 2)
        return footprint_clearance(
            self.vehicle, tr.x, tr.y, tr.yaw, centres[:, 0], centres[:, 1], obstacle.radius
        )

    def window(self, t0: float, t1: float) -> list[Sample]:
        """The samples with ``t0 <= t <= t1``."""
        return [s for s in self.samples if t0 <= s.t <= t1]


def footprint_clearance(
    params: VehicleParams,
    x: np.ndarray[Any, np.dtype[np.float64]],
    y: np.ndarray[Any, np.dtype[np.float64]],
    yaw: np.ndarray[Any, np.dtype[np.float64]],
    cx: np.ndarray[Any, np.dtype[np.float64]],
    cy: np.ndarray[Any, np.dtype[np.float64]],
    radius: float,
) -> np.ndarray[Any, np.dtype[np.float64]]:
    """Gap (m) between the car's footprint box and a circle, per pose; <= 0 means contact."""
    xmin, xmax, ymin, ymax = params.footprint_local()
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = cx - x, cy - y
    # The circle's centre in the robot frame, then its distance to the box.
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    ox = np.maximum(np.maximum(xmin - lx, lx - xmax), 0.0)
    oy = np.maximum(np.maximum(ymin - ly, ly - ymax), 0.0)
    gap: np.ndarray[Any, np.dtype[np.float64]] = np.hypot(ox, oy) - radius
    return gap


def harness_config(
    out: Path,
    *,
    vesc: str = "serial",
    can_channel: str | None = None,
    side: str | None = None,
    speed: float | None = None,
    distance: float | None = None,
    base: Config | None = None,
) -> Config:
    """The runtime's config for a run: ``racecar sim``'s, optionally with the VESC on CAN."""
    cfg = sim_config(base or default_sim_config(), out, free_udp_port(), side, speed, distance)
    if vesc == "can":
        assert can_channel is not None
        cfg = replace(
            cfg, vesc={"transport": "can", "can_interface": "virtual", "can_channel": can_channel}
        )
    return cfg


async def run_sim(
    out: Path,
    *,
    script: str,
    after_script: float,
    world: str | World = "hallway_loop",
    start: Pose2D | None = None,
    vesc: str = "serial",
    side: str | None = None,
    speed: float | None = None,
    distance: float | None = None,
    seed: int = 1,
    sample_hz: float = 100.0,
    limit: float = 90.0,
) -> SimRun:
    """Run the runtime and the simulated car until ``after_script`` s after the script's end.

    ``vesc`` is ``"serial"`` (the pty at ``out/vesc``) or ``"can"`` (a fresh
    ``sim-<uuid>`` channel on python-can's virtual bus). The joystick FIFO is
    ``out/joystick``, the truth goes to ``out/truth.csv``. Fails after ``limit`` s of
    wall time in all.
    """
    out.mkdir(parents=True, exist_ok=True)  # noqa: ASYNC240 - before anything runs
    w = load_world(world) if isinstance(world, str) else world
    channel = f"sim-{uuid.uuid4().hex}" if vesc == "can" else None
    cfg = harness_config(
        out, vesc=vesc, can_channel=channel, side=side, speed=speed, distance=distance
    )
    lid = cfg.lidar
    opts = SimCarOptions(
        world=w,
        start=start,
        lidar_to=(lid.host, lid.port),
        vesc_pty=str(out / "vesc") if vesc == "serial" else None,
        vesc_can=channel,
        can_interface="virtual",
        controller_id=cfg.vesc.controller_id,
        joystick_fifo=None,  # the harness plays the pad itself, to time its steps
        duration=None,
        out_dir=str(out),
        mount=MountPose(x=lid.mount_x, y=lid.mount_y, z=lid.mount_z, yaw_deg=lid.mount_yaw_deg),
        seed=seed,
        conversion=conversion(cfg),
    )
    samples: list[Sample] = []
    telemetry_seen = False
    with anyio.fail_after(limit):
        async with anyio.create_task_group() as car_tg:
            car = SimCar(opts)
            car_tg.start_soon(car.run)
            pad = TimedJoystick(str(out / "joystick"), script)
            await car_tg.start(pad.run)
            runtime = Runtime(cfg, startup_timeout=20.0)
            done = anyio.Event()
            code = -1

            async def drive() -> None:
                nonlocal code
                code = await runtime.run()
                done.set()

            async def monitor() -> None:
                nonlocal telemetry_seen
                period = 1.0 / sample_hz
                deadline = anyio.current_time()
                while not done.is_set():
                    now = anyio.current_time()
                    st = car.vehicle.state
                    arb = runtime.stack.arbiter
                    out_drive = arb.last_output
                    nav = arb.live_command("navigation", now)
                    tele = arb.live_command("teleop", now)
                    telemetry_seen = telemetry_seen or runtime.vesc.telemetry is not None
                    samples.append(
                        Sample(
                            t=now - car.t0,
                            speed=st.speed,
                            steering=st.steering,
                            active=arb.active,
                            out_speed=out_drive.speed,
                            out_steering=out_drive.steering,
                            nav_speed=nav.speed if nav is not None else None,
                            safety=runtime.stack.safety.state.value,
                            nav_error=runtime.stack.follower.error,
                            teleop_speed=tele.speed if tele is not None else None,
                            teleop_steering=tele.steering if tele is not None else None,
                            safety_reason=runtime.stack.safety.status.reason.value,
                        )
                    )
                    deadline = max(deadline + period, now)
                    await anyio.sleep_until(deadline)

            async with anyio.create_task_group() as tg:
                tg.start_soon(drive)
                tg.start_soon(monitor)
                with anyio.move_on_after(limit):
                    # A runtime that failed to start ends the run at once.
                    async with anyio.create_task_group() as wait:

                        async def script_end() -> None:
                            await pad.finished.wait()
                            await anyio.sleep(after_script)
                            wait.cancel_scope.cancel()

                        async def early_exit() -> None:
                            await done.wait()
                            wait.cancel_scope.cancel()

                        wait.start_soon(script_end)
                        wait.start_soon(early_exit)
                runtime.request_stop("test done")
            # The runtime's last zero is on the wire; give the car a moment to apply it.
            await anyio.sleep(0.2)
            car_tg.cancel_scope.cancel()
    return SimRun(
        out=out,
        cfg=cfg,
        world=w,
        truth=read_truth(out / "truth.csv"),
        samples=samples,
        steps=[(t - car.t0, s) for t, s in pad.applied],
        exit_code=code,
        collisions=car.collisions,
        safety_stops=runtime.stack.safety.stops,
        vesc_commands=car.vesc.counters.commands,
        telemetry_seen=telemetry_seen,
        vehicle=opts.vehicle,
        extra={"car": car, "runtime": runtime},
    )
