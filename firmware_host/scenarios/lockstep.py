"""Lockstep mode: the runtime's control path and the simulated car on simulated time.

No sockets, no clock, no event loop: one loop advances sim time and, in order, runs
what the real runtime and the real simulated car would do at each instant. The data
path is the runtime's:

``VLP16Model.next_packet`` (with the scenario's flaws: noise, dropout, jitter, bursts,
loss) -> ``encode_packets`` (the 1206-byte datagrams) -> the runtime's
``ControlCycle`` through :class:`~firmware_host.control_cycle.ImmediateEdge`: ``feed``
(decode, rotation and sector assembly, the packets' send times as arrival times),
``route``, the follower and safety steps (telemetry-measured speed, as the safety task
has it), the 50 Hz tick (which also closes timed-out rotations) and ``output`` -> the VESC
frames (``SET_RPM`` or ``SET_CURRENT_BRAKE``, then ``SET_SERVO_POS``, byte for byte what
``VescSerialTransport`` writes) -> ``SimVesc.handle_bytes`` -> the vehicle. Telemetry
goes the other way at ``vesc.poll_hz``: a framed ``GET_VALUES`` request into the
simulated VESC, its reply decoded by the driver's protocol into ``Telemetry``. The
simulated joystick opens the navigation gate at ``run.enable_at`` (the HIL script is
``"<enable_at> hold RB"``).

Shortcuts, measured and chosen to reach >= 20x real time on a 2-core machine (the
whole budget for a packet is ~65 us):

- **All 16 rings are cast**, as the real sensor and HIL do, so both scan modes
  (``ring``, ``band``) see what the car sees. The simulated VLP-16 casts each firing
  sequence as one fan (one 2-D ray per sequence for the walls, see
  ``drivers.sim.raycast``), which makes the 16 rings cost little more than one.
- **Packets are made in groups:** :data:`PACKETS_PER_CAST` (16 packets, 21 ms) per
  ray-cast call (``VLP16Model.next_packets``), at the car's pose predicted (arc
  extrapolation of its state) for the group's mid time and the obstacles there (the
  edge packets are up to 10.6 ms off: 1 cm at 1 m/s); each firing sequence keeps its own
  azimuth at its own time. The flaws are ``next_packet``'s, drawn a group at a time
  (same distributions; the random streams differ from HIL's). :data:`PACKETS_PER_STEP`
  (32) packets go to the assembler per call.
- **Event order is exact:** the assembler returns each scan with the arrival time of
  its last packet, and the loop then runs, in time order, the scans (at that time),
  the output ticks, the telemetry polls, the truth samples and the dead-man press,
  stepping the car to each. Commands take effect when their scan completes (zero
  latency; HIL measures a few ms).
- The vehicle integrates with steps of at most 10 ms between those events (HIL's car
  uses 2 ms; exact arc integration either way); truth is written at the output loop's
  50 Hz (HIL: 100 Hz). The GET_VALUES round trip is done when the safety step reads
  the telemetry, with the motion the VESC had at the poll's time.

Measured (``racecar scenarios run quick`` and ``seed/long_right_v1_d1.toml``, band mode,
2 cores shared with other jobs): 19-24x sim time per CPU second (the wall-clock ratio
equals it when the run gets a core to itself: 20-22x at load ~1, half that at load 4);
before the fan casting, band mode ran at 5-10x per CPU second and ring mode (one ring
cast) at ~18x. The sensor model is now ~30% of a run; the rest is the assembler, the
codec, the vehicle and the control code. The building_31 occupancy grid: ~8x (the
sphere tracing's iterations, not the ray count, dominate there).
"""

from __future__ import annotations

import math
import time
from collections import deque
from pathlib import Path

import numpy as np
import numpy.typing as npt
import structlog

from control.messages import LaserScan
from drivers.sim.lidar_model import PacketBatch, VLP16Model
from drivers.sim.raycast import RayCaster
from drivers.sim.truth import TruthWriter
from drivers.sim.vehicle import Vehicle, command_from_vesc
from drivers.sim.vesc import SimVesc
from drivers.velodyne.codec import encode_packets
from drivers.velodyne.models import DATA_PACKET_SIZE
from drivers.vesc import protocol
from drivers.vesc.ackermann import VescCommand
from drivers.vesc.protocol import CommPacketId, Unframer, encode_command
from drivers.vesc.transport import Telemetry
from firmware_host.arbiter import NAVIGATION
from firmware_host.config import Config
from firmware_host.control_cycle import ControlCycle, ImmediateEdge, MeasuredSpeed
from firmware_host.scenarios.record import CommandLog, Progress, RunRecord
from firmware_host.scenarios.schema import Scenario
from firmware_host.scenarios.setup import (
    build_world,
    goal_reached,
    lidar_flaws,
    lidar_rpm,
    mount_pose,
    run_limit,
    start_pose,
)

log = structlog.get_logger(__name__)

FloatArray = npt.NDArray[np.float64]

PACKETS_PER_STEP = 32  # packets fed to the assembler per step (42.5 ms)
PACKETS_PER_CAST = 16  # packets per ray-cast call (21.2 ms), at one predicted pose
VEHICLE_DT = 0.01
_GET_VALUES_FRAME = protocol.frame(protocol.encode_get_values())


class LockstepSim:
    """One lockstep run of a scenario (see the module docstring). :meth:`run` drives it."""

    def __init__(
        self,
        scenario: Scenario,
        cfg: Config,
        *,
        seed: int,
        out_dir: Path,
        trial: int = 0,
        progress: Progress | None = None,
    ) -> None:
        self.scenario = scenario
        self.cfg = cfg
        self.trial = trial
        self.seed = seed
        self.out_dir = out_dir
        self.progress = progress
        self.world = build_world(scenario)
        self.cycle = ControlCycle(cfg)
        self.stack = self.cycle.stack
        self.edge = ImmediateEdge(self.cycle, write=self._write, speed=self._measured_speed)
        flaws = lidar_flaws(scenario)
        self.caster = RayCaster(self.world, max_range=flaws.max_range)
        self.lidar = VLP16Model(
            self.caster, mount=mount_pose(cfg), rpm=lidar_rpm(scenario), flaws=flaws, seed=seed
        )
        self.vehicle = Vehicle(self.world, start=start_pose(scenario, self.world), t=0.0)
        self.commands = CommandLog()
        conv = self.stack.conversion

        def on_command(v: SimVesc, now: float) -> None:
            self.commands.add(now, v.mode, v.commanded_speed, v.commanded_steering)

        # The serial link carries no CAN STATUS broadcasts (poll() would build them only
        # to be dropped: ~8% of a run's CPU), so both rates are off.
        self.vesc = SimVesc(
            controller_id=cfg.vesc.controller_id,
            conversion=conv,
            on_command=on_command,
            can_rate1_hz=0.0,
            can_rate2_hz=0.0,
        )
        self._unframer = Unframer()
        self.telemetry: Telemetry | None = None
        self._poll: tuple[float, float, float] | None = None
        self.t = 0.0
        self._held = PacketBatch.empty()
        self._vesc_mode: tuple[str, float, float] | None = None

    # ------------------------------------------------------------------ the car's side

    def _advance(self, until: float) -> None:
        """Move the car to ``until`` and report its motion to the VESC."""
        if until > self.vehicle.t:
            st = self.vehicle.advance(until, dt=VEHICLE_DT)
            self.vesc.set_motion(st.speed, st.signed_distance)
        self.vesc.poll(until)  # the firmware's command timeout
        self._apply_vesc()
        self.t = until

    def _apply_vesc(self) -> None:
        key = (self.vesc.mode, self.vesc.commanded_speed, self.vesc.commanded_steering)
        if key != self._vesc_mode:
            self._vesc_mode = key
            self.vehicle.command(*command_from_vesc(self.vesc))

    # ------------------------------------------------------------------ the runtime's side

    def _write(self, command: VescCommand, now: float) -> None:
        """``Runtime.send_output``'s write: the command as VESC frames into the simulated VESC."""
        self.vesc.handle_bytes(encode_command(command), now)
        self._apply_vesc()

    def poll_telemetry(self, now: float) -> None:
        """The serial transport's GET_VALUES poll at ``now``.

        The round trip (framed request into the simulated VESC, reply decoded by the
        driver's protocol) is deferred to the next safety scan, the only reader: the
        motion the VESC measured at ``now`` is kept and replayed into it then, so the
        telemetry is what the poll at ``now`` would have returned.
        """
        self._poll = (now, self.vesc.speed, self.vesc.distance)

    def _telemetry(self) -> Telemetry | None:
        poll = self._poll
        if poll is not None:
            self._poll = None
            t, speed, distance = poll
            cur = (self.vesc.speed, self.vesc.distance)
            self.vesc.set_motion(speed, distance)
            reply = self.vesc.handle_bytes(_GET_VALUES_FRAME, t)
            self.vesc.set_motion(*cur)
            for payload in self._unframer.feed(reply):
                if payload and payload[0] == CommPacketId.GET_VALUES:
                    self.telemetry = Telemetry.from_values(protocol.decode_values(payload), t)
        return self.telemetry

    def _measured_speed(self, now: float) -> MeasuredSpeed:
        return self.cycle.measured_speed(self._telemetry(), now)

    # ------------------------------------------------------------------ the loop

    def run(self) -> RunRecord:
        """Run until the goal, the timeout or the duration; write truth.csv and commands.csv."""
        sc = self.scenario
        limit = run_limit(sc)
        enable_at = sc.run.enable_at
        tick_period = 1.0 / self.cfg.arbiter.rate_hz
        poll_period = 1.0 / self.cfg.vesc.poll_hz
        # truth.csv at the output loop's rate (50 Hz; the simulated car writes 100 Hz):
        # its samples coincide with the ticks, so they cost no extra vehicle step.
        truth_period = tick_period
        n_tick, n_poll, n_truth = 1, 0, 0  # the next event of each kind is n * period
        enabled = False
        goal_time: float | None = None
        safety_states: list[tuple[float, str]] = []
        safety_stops: list[tuple[float, str]] = []
        safety = self.stack.safety
        n_stops = safety.stops
        self.out_dir.mkdir(parents=True, exist_ok=True)
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        next_progress = wall0
        lid = self.lidar
        with TruthWriter(self.out_dir, self.world.obstacles, min_interval=0.0) as truth:
            while self.t < limit and goal_time is None:
                first = lid.next_index
                t_end = lid.nominal_send_time(first + PACKETS_PER_STEP - 1)
                # The sensor first: the group's packets, the datagrams that have left by
                # t_end, and the scans they complete, each stamped with the arrival time
                # of its last packet.
                held = self._held
                for k in range(0, PACKETS_PER_STEP, PACKETS_PER_CAST):
                    a = lid.packet_time(first + k)
                    t_cast = 0.5 * (a + lid.nominal_send_time(first + k + PACKETS_PER_CAST - 1))
                    held = held.concat(
                        lid.next_packets(
                            PACKETS_PER_CAST, self.vehicle.predicted_pose(t_cast), t_cast
                        )
                    )
                ready, self._held = held.split(t_end)
                scans: deque[LaserScan] = deque()
                if len(ready):
                    payload = encode_packets(
                        ready.azimuth_deg,
                        ready.distance_m,
                        timestamp_us=ready.timestamp_us,
                        model=lid.spec,
                    )
                    packets = [
                        payload[i : i + DATA_PACKET_SIZE]
                        for i in range(0, len(payload), DATA_PACKET_SIZE)
                    ]
                    scans.extend(self.cycle.feed(packets, ready.t_send.tolist()))
                # Then everything in (t, t_end] in time order: scans at their arrival,
                # the output loop, the telemetry poll, the truth samples, the dead-man.
                while True:
                    t_scan = max(scans[0].received, self.t) if scans else math.inf
                    t_timer = min(
                        n_tick * tick_period,
                        n_poll * poll_period,
                        n_truth * truth_period,
                        math.inf if enabled else enable_at,
                    )
                    t_ev = min(t_scan, t_timer)
                    if t_ev > t_end:
                        break
                    self._advance(t_ev)
                    if safety.stops != n_stops:  # a STOP began at the last event
                        n_stops = safety.stops
                        safety_stops.append((self.t, safety.status.reason.value))
                    if t_scan <= t_timer:
                        self.edge.scans([scans.popleft()], t_ev)
                        continue
                    if not enabled and t_ev >= enable_at:
                        enabled = True
                        self.cycle.set_gate(NAVIGATION, True, t_ev, "scripted RB held")
                        self.edge.output(t_ev, "joystick")
                    if t_ev == n_truth * truth_period:
                        truth.record(self.vehicle.state)
                        safety_states.append((t_ev, self.stack.safety.state.value))
                        n_truth += 1
                    if t_ev == n_poll * poll_period:
                        self.poll_telemetry(t_ev)
                        n_poll += 1
                    if t_ev == n_tick * tick_period:
                        self.edge.tick(t_ev)
                        n_tick += 1
                self._advance(t_end)
                st = self.vehicle.state
                if goal_reached(sc, st.x, st.y):
                    goal_time = st.t
                if self.progress is not None:
                    now = time.perf_counter()
                    if now >= next_progress:
                        self.progress(sc.name, self.trial, self.t, now - wall0)
                        next_progress = now + 0.25
            truth.record(self.vehicle.state)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        if self.progress is not None:
            self.progress(sc.name, self.trial, self.t, wall)
        self.commands.write(self.out_dir / "commands.csv")
        return RunRecord(
            scenario=sc.name,
            trial=self.trial,
            seed=self.seed,
            mode="lockstep",
            out_dir=self.out_dir,
            commands=self.commands,
            enable_time=enable_at,
            sim_time=self.t,
            wall_time=wall,
            cpu_time=cpu,
            goal_time=goal_time,
            safety_states=safety_states,
            safety_stops=safety_stops,
        )


def run_lockstep(
    scenario: Scenario,
    cfg: Config,
    *,
    seed: int,
    out_dir: Path,
    trial: int = 0,
    progress: Progress | None = None,
) -> RunRecord:
    """Run one trial of ``scenario`` in lockstep; truth goes to ``out_dir``."""
    sim = LockstepSim(scenario, cfg, seed=seed, out_dir=out_dir, trial=trial, progress=progress)
    return sim.run()
