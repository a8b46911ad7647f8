"""Lockstep mode: the runtime's control path and the simulated car on simulated time.

No sockets, no clock, no event loop: one loop advances sim time and, in order, runs
what the real runtime and the real simulated car would do at each instant. The data
path is the runtime's:

``VLP16Model.next_packet`` (with the scenario's flaws: noise, dropout, jitter, bursts,
loss) -> ``encode_packets`` (the 1206-byte datagrams) -> the runtime's
``make_assembler(cfg, stack.sectors)`` (decode, rotation and sector assembly, the
packets' send times as arrival times) -> ``ControlStack.on_side_scan`` /
``on_cone_scan`` (telemetry-measured speed, as the safety task does) / ``on_tick`` (the
50 Hz output loop, which also closes timed-out rotations) / ``output`` -> the VESC
frames (``SET_RPM`` or ``SET_CURRENT_BRAKE``, then ``SET_SERVO_POS``, byte for byte what
``VescSerialTransport`` writes) -> ``SimVesc.handle_bytes`` -> the vehicle. Telemetry
goes the other way at ``vesc.poll_hz``: a framed ``GET_VALUES`` request into the
simulated VESC, its reply decoded by the driver's protocol into ``Telemetry``. The
simulated joystick opens the navigation gate at ``run.enable_at`` (the HIL script is
``"<enable_at> hold RB"``).

Shortcuts, measured and chosen to reach >= 20x real time on a 2-core machine (casting
all 384 records of every packet costs ~135 us, the whole budget for a packet is ~65 us):

- **Only the rings the scan can use are cast.** In ``ring`` mode (the scenario default,
  see ``firmware_host.scenarios.setup``) that is the one ring the projector keeps; in
  ``band`` mode the rings whose beams can be inside ``[z_min, z_max]`` somewhere between
  ``range_min`` and ``range_max``. The other records are "no return", which the
  projector would have dropped anyway, so the scans are the same.
- **Packets are made in groups:** :data:`PACKETS_PER_CAST` (16 packets, 21 ms) per
  ray-cast call, at the car's pose predicted (arc extrapolation of its state) for the
  group's mid time and the obstacles there (the edge packets are up to 10.6 ms off: 1 cm
  at 1 m/s); each record keeps its own azimuth at its own firing time. The flaws are
  ``next_packet``'s, drawn a group at a time (same distributions; the random streams
  differ from HIL's). :data:`PACKETS_PER_STEP` (32) packets go to the assembler per call.
- **Event order is exact:** the assembler returns each scan with the arrival time of
  its last packet, and the loop then runs, in time order, the scans (at that time),
  the output ticks, the telemetry polls, the truth samples and the dead-man press,
  stepping the car to each. Commands take effect when their scan completes (zero
  latency; HIL measures a few ms).
- The vehicle integrates with steps of at most 10 ms between those events (HIL's car
  uses 2 ms; exact arc integration either way); truth is written at the output loop's
  50 Hz (HIL: 100 Hz). The GET_VALUES round trip is done when the safety step reads
  the telemetry, with the motion the VESC had at the poll's time.

Measured (``racecar scenarios run quick seed/long_right_v1_d1.toml``, machine load ~1):
22-27x real time on the vector worlds; ~11x on the building_31 occupancy grid.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import structlog

from control.messages import LaserScan
from drivers.sim.lidar_model import HOUR_US, LidarFlaws, MountPose, VLP16Model
from drivers.sim.raycast import RayCaster
from drivers.sim.truth import TruthWriter
from drivers.sim.vehicle import Vehicle, command_from_vesc
from drivers.sim.vesc import SimVesc
from drivers.velodyne.codec import encode_packets
from drivers.velodyne.models import BLOCKS_PER_PACKET, RECORDS_PER_BLOCK
from drivers.vesc import protocol
from drivers.vesc.ackermann import VescCommand
from drivers.vesc.protocol import CommPacketId, Unframer
from drivers.vesc.transport import Telemetry
from firmware_host.arbiter import NAVIGATION
from firmware_host.config import Config
from firmware_host.control_stack import FOLLOWER_SECTOR, SAFETY_SECTOR, ControlStack
from firmware_host.runtime import make_assembler
from firmware_host.scenarios.record import CommandLog, Progress, RunRecord
from firmware_host.scenarios.schema import Scenario
from firmware_host.scenarios.setup import (
    build_world,
    goal_reached,
    lidar_flaws,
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


def usable_rings(cfg: Config, elevations_rad: Sequence[float], horizontal_ring: int) -> list[int]:
    """The rings whose records can end up in the runtime's 2-D scan (see the module doc)."""
    c = cfg.lidar
    if c.scan_mode == "ring":
        return [horizontal_ring]
    if c.mount_roll_deg != 0.0 or c.mount_pitch_deg != 0.0:
        return list(range(len(elevations_rad)))  # tilted: any ring may cross the band
    out = []
    for ring, el in enumerate(elevations_rad):
        # Height at horizontal distance t: mount_z + t*tan(el); in band for some t in
        # [range_min*cos(el), range_max*cos(el)] (robot-frame range ~ horizontal range).
        t_lo, t_hi = c.range_min * math.cos(el), c.range_max * math.cos(el)
        z_a = c.mount_z + t_lo * math.tan(el)
        z_b = c.mount_z + t_hi * math.tan(el)
        if max(z_a, z_b) >= c.z_min and min(z_a, z_b) <= c.z_max:
            out.append(ring)
    return out


class GroupedLidar(VLP16Model):
    """The VLP-16 model, producing a group of packets per ray-cast call, casting only ``rings``.

    :meth:`packets` is ``next_packet`` vectorised over ``count`` packets: per packet, in
    the model's order, the send time (jitter, bursts, via the model's own ``_send_time``)
    and the loss draw; then one cast of the selected records of every kept packet at one
    pose and obstacle time, the range noise and the dropouts (drawn for the cast records:
    the others are no return). Counters (``sent``, ``lost``) and timestamps as the model's.
    """

    def __init__(
        self,
        caster: RayCaster,
        *,
        mount: MountPose,
        flaws: LidarFlaws,
        seed: int,
        rings: Sequence[int],
    ) -> None:
        super().__init__(caster, mount=mount, flaws=flaws, seed=seed)
        spec = self.spec
        slot_t = np.asarray(spec.slot_time_s[0], dtype=np.float64)
        self._sel = np.flatnonzero(np.isin(spec.slot_ring, list(rings)))
        self._sel_t = slot_t[self._sel]
        self._sel_el = np.asarray(spec.slot_elevation, dtype=np.float64)[self._sel]
        self._first_t = slot_t[::RECORDS_PER_BLOCK].copy()  # each block's first firing

    def _send_times(self, first: int, count: int) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Send times (jitter, bursts; monotonic) and the loss mask of ``count`` packets.

        The model's ``_send_time`` and loss draw, with the uniform and normal draws taken
        for the whole group at once (same distributions, a different random stream).
        """
        f = self.flaws
        rng = self.rng
        u_burst = rng.random(count) if f.burst_probability > 0.0 else np.ones(count)
        delay = np.abs(rng.normal(0.0, f.jitter, count)) if f.jitter > 0.0 else np.zeros(count)
        lost = (
            rng.random(count) < f.loss_probability
            if f.loss_probability > 0.0
            else np.zeros(count, dtype=np.bool_)
        )
        nominal = self.t0 + (np.arange(first, first + count) + 1) * self.period
        out = np.empty(count)
        last = self._last_send
        for k in range(count):
            if self._burst_left == 0 and u_burst[k] < f.burst_probability:
                lo, hi = f.burst_packets
                n = int(rng.integers(lo, hi + 1))
                self._burst_left = n
                self._burst_release = self.nominal_send_time(first + k + n - 1)
            t_send = nominal[k] + delay[k]
            if self._burst_left > 0:
                self._burst_left -= 1
                t_send = max(t_send, self._burst_release)
            last = max(t_send, last)
            out[k] = last
        self._last_send = last
        return out, lost

    def packets(self, count: int, pose: Sequence[float], t_obs: float) -> PacketBatch:
        """The next ``count`` packets (lost ones left out), the car at ``pose``, obstacles at ``t_obs``."""
        f = self.flaws
        rng = self.rng
        first = self.next_index
        t_send, lost = self._send_times(first, count)
        self._index = first + count
        keep = ~lost
        self.lost += int(lost.sum())
        idx = np.arange(first, first + count, dtype=np.float64)[keep]
        n = idx.size
        t_pkt = self.t0 + idx * self.period
        az = self.rotor_azimuth_deg(t_pkt[:, None] + self._sel_t[None, :])
        cx, cy, cyaw = (float(v) for v in pose)
        m = self.mount
        c, s = math.cos(cyaw), math.sin(cyaw)
        origin = (cx + c * m.x - s * m.y, cy + s * m.x + c * m.y, m.z)
        yaw = (cyaw + math.radians(m.yaw_deg)) - np.radians(az)
        elev = np.broadcast_to(self._sel_el, yaw.shape)
        r = self.caster.cast(origin, yaw.ravel(), elev.ravel(), t_obs).reshape(yaw.shape)
        if f.noise_sigma > 0.0:
            r = r + rng.normal(0.0, f.noise_sigma, r.shape)
        no_return = ~np.isfinite(r) | (r < f.min_range) | (r > f.max_range)
        if f.dropout > 0.0:
            no_return |= rng.random(r.shape) < f.dropout
        dist = np.zeros((n, BLOCKS_PER_PACKET * RECORDS_PER_BLOCK))
        dist[:, self._sel] = np.where(no_return, 0.0, r)
        block_az = self.rotor_azimuth_deg(t_pkt[:, None] + self._first_t[None, :])
        stamps = (
            self.timestamp_offset_us + np.round((t_pkt - self.t0) * 1e6).astype(np.int64)
        ) % HOUR_US
        self.sent += n
        return PacketBatch(
            t_send[keep], block_az, dist.reshape(n, BLOCKS_PER_PACKET, RECORDS_PER_BLOCK), stamps
        )


@dataclass
class PacketBatch:
    """Packets as arrays: send times (n,), block azimuths (n, 12), ranges (n, 12, 32), stamps."""

    t_send: FloatArray
    azimuth_deg: FloatArray
    distance_m: FloatArray
    timestamp_us: npt.NDArray[np.int64]

    @classmethod
    def empty(cls) -> PacketBatch:
        """No packets."""
        return cls(
            np.zeros(0),
            np.zeros((0, BLOCKS_PER_PACKET)),
            np.zeros((0, BLOCKS_PER_PACKET, RECORDS_PER_BLOCK)),
            np.zeros(0, dtype=np.int64),
        )

    def __len__(self) -> int:
        return int(self.t_send.size)

    def concat(self, other: PacketBatch) -> PacketBatch:
        """Both batches, in order."""
        return PacketBatch(
            np.concatenate([self.t_send, other.t_send]),
            np.concatenate([self.azimuth_deg, other.azimuth_deg]),
            np.concatenate([self.distance_m, other.distance_m]),
            np.concatenate([self.timestamp_us, other.timestamp_us]),
        )

    def split(self, t: float) -> tuple[PacketBatch, PacketBatch]:
        """(the packets sent by ``t``, the rest); send times are monotonic."""
        k = int(np.searchsorted(self.t_send, t, side="right"))
        return (
            PacketBatch(
                self.t_send[:k], self.azimuth_deg[:k], self.distance_m[:k], self.timestamp_us[:k]
            ),
            PacketBatch(
                self.t_send[k:], self.azimuth_deg[k:], self.distance_m[k:], self.timestamp_us[k:]
            ),
        )


def encode_command(command: VescCommand) -> bytes:
    """The frames ``VescSerialTransport`` writes for one command (motor, then servo)."""
    if command.brake_current is not None:
        motor = protocol.encode_set_current_brake(command.brake_current)
    else:
        motor = protocol.encode_set_rpm(command.erpm)
    return protocol.frame(motor) + protocol.frame(protocol.encode_set_servo_pos(command.servo))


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
        self.stack = ControlStack(cfg)
        self.assembler = make_assembler(cfg, self.stack.sectors)
        flaws = lidar_flaws(scenario)
        self.caster = RayCaster(self.world, max_range=flaws.max_range)
        spec_probe = VLP16Model(self.caster, seed=0)
        spec = spec_probe.spec
        elev = [
            math.radians(spec.elevation_deg[spec.laser_of_ring[r]]) for r in range(spec.n_lasers)
        ]
        self.rings = usable_rings(cfg, elev, spec.horizontal_ring)
        self.lidar = GroupedLidar(
            self.caster, mount=mount_pose(cfg), flaws=flaws, seed=seed, rings=self.rings
        )
        self.vehicle = Vehicle(self.world, start=start_pose(scenario, self.world), t=0.0)
        self.commands = CommandLog()
        conv = self.stack.conversion

        def on_command(v: SimVesc, now: float) -> None:
            self.commands.add(now, v.mode, v.commanded_speed, v.commanded_steering)

        self.vesc = SimVesc(
            controller_id=cfg.vesc.controller_id, conversion=conv, on_command=on_command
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

    def send_output(self, now: float) -> None:
        """``Runtime.send_output``: the arbiter's output as VESC frames into the simulated VESC."""
        _out, command = self.stack.output(now)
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

    def on_scans(self, scans: list[LaserScan], now: float) -> None:
        """``Runtime._route`` and the follower and safety tasks, for scans ready at ``now``."""
        rotation = self.cfg.lidar.trigger == "rotation"
        for scan in scans:
            side = scan.sector == FOLLOWER_SECTOR or (scan.sector is None and rotation)
            if side and self.stack.on_side_scan(scan, now) is not None:
                self.send_output(now)
            if scan.sector == SAFETY_SECTOR or (scan.sector is None and rotation):
                tel = self._telemetry()
                fresh = tel is not None and now - tel.received <= self.cfg.vesc.telemetry_stale
                measured = (
                    self.stack.conversion.erpm_to_speed(tel.erpm) if tel is not None else math.nan
                )
                self.stack.on_cone_scan(scan, now, measured, fresh)
                self.send_output(now)

    def output_tick(self, now: float) -> None:
        """``Runtime._output_tick``: rotation timeouts, the stale-scan watchdog, the re-send."""
        self.on_scans(self.assembler.poll(now), now)
        self.stack.on_tick(now)
        self.send_output(now)

    # ------------------------------------------------------------------ the loop

    def predict_pose(self, t: float) -> tuple[float, float, float]:
        """The car's pose at ``t`` (a few ms ahead), by arc extrapolation of its state."""
        st = self.vehicle.state
        dt = t - st.t
        ds = st.speed * dt
        dyaw = ds * math.tan(st.steering) / self.vehicle.params.wheelbase
        if abs(dyaw) > 1e-9:
            radius = ds / dyaw
            x = st.x + radius * (math.sin(st.yaw + dyaw) - math.sin(st.yaw))
            y = st.y - radius * (math.cos(st.yaw + dyaw) - math.cos(st.yaw))
        else:
            x = st.x + ds * math.cos(st.yaw)
            y = st.y + ds * math.sin(st.yaw)
        return (x, y, st.yaw + dyaw)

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
                        lid.packets(PACKETS_PER_CAST, self.predict_pose(t_cast), t_cast)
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
                    scans.extend(self.assembler.feed(payload, ready.t_send))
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
                    if t_scan <= t_timer:
                        self.on_scans([scans.popleft()], t_ev)
                        continue
                    if not enabled and t_ev >= enable_at:
                        enabled = True
                        self.stack.arbiter.set_gate(NAVIGATION, True, t_ev, "scripted RB held")
                        self.send_output(t_ev)
                    if t_ev == n_truth * truth_period:
                        truth.record(self.vehicle.state)
                        n_truth += 1
                    if t_ev == n_poll * poll_period:
                        self.poll_telemetry(t_ev)
                        n_poll += 1
                    if t_ev == n_tick * tick_period:
                        self.output_tick(t_ev)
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
