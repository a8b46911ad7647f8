"""Latency, data age and loop lateness: the runtime here, the simulated car in another process.

One run = the real :class:`~firmware_host.runtime.Runtime` in this process (its own event
loop, nothing else on it) with the shipped sim config, against
``python -m firmware_host.bench.simside`` (``racecar simcar`` with timing hooks) over
loopback UDP, a pty and a FIFO, holding the autonomy dead-man so the follower drives.
After a warm-up the runtime's histograms are replaced by empty ones and the run goes on
until ``min_scans`` scan-caused frames (and at least ``min_duration`` s), or
``max_duration``.

- ``latency``: ``runtime.stats.latency``: the scan's last packet received -> VESC frame
  written, for every frame a scan caused (follower and safety);
- ``data_age``: ``runtime.stats.data_age``: the scan's oldest point -> frame written;
- ``lateness``: ``runtime.output_loop.lateness`` of the 50 Hz output loop, under the
  full packet stream;
- ``hil``: the simulated lidar's ``send`` of a scan's last packet -> the simulated VESC
  reading the resulting frame. Method: a receiver here maps each datagram's arrival time
  to its sensor timestamp; a listener on the runtime's control cycle gives, per
  scan-caused frame, the scan (its ``received`` is that last packet's arrival), the time
  its output was computed (before the write) and its number among the commands the
  transport wrote; the sim side records every datagram's send time by sensor timestamp
  and the read time of every command frame it applied, in order (two per command: motor,
  then servo). The frame's HIL latency is the read time of the command with that number
  minus the send time of the packet with that timestamp. (Matching by time instead, the
  first read after the write returned, picks the next command whenever the simulated
  VESC reads a frame before the write call has returned, which is a command period late.)
  If a read comes out earlier than its output was computed, the numbering is off (a lost
  frame): then each frame takes the first read after its output was computed, and a note
  says so. Both processes read CLOCK_MONOTONIC.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio
import numpy as np

from control.messages import LaserScan
from drivers.velodyne.udp import VelodyneReceiver
from drivers.vesc.transport import TransportCounters
from firmware_host.config import Config, default_sim_config, replace, to_toml
from firmware_host.control_cycle import CycleListener
from firmware_host.sim_session import (
    CarProcess,
    free_udp_port,
    sim_config,
    simcar_command,
    simulated_car_session,
)
from firmware_host.stats import Histogram
from firmware_host.steps import OutputStep

_CAPACITY = 1 << 17  # every sample of a few minutes' run: no ring wrap-around


@dataclass
class LatencySpec:
    """One latency run: the trigger mode, recording, the loop, and how long."""

    name: str
    trigger: str = "sector"
    recording: bool = False
    uvloop: bool = False
    #: Pin the runtime (this thread, which runs its event loop) to this CPU once the
    #: simulated car has started (it stays unpinned), as the unit's ``CPUAffinity=``.
    cpu: int | None = None
    warmup: float = 2.0
    min_scans: int = 1000
    min_duration: float = 5.0
    max_duration: float = 90.0


@dataclass
class LatencyResult:
    """What one run measured (ms summaries; ``hil`` None when it could not be timed)."""

    latency: dict[str, float | int | None]
    data_age: dict[str, float | int | None]
    lateness: dict[str, float | int | None]
    hil: dict[str, float | int | None] | None
    duration_s: float
    packets_per_s: float
    notes: list[str] = field(default_factory=list)
    error: str | None = None


class StampingReceiver(VelodyneReceiver):
    """A ``VelodyneReceiver`` that remembers each recent datagram's sensor timestamp."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.stamps: dict[float, int] = {}

    def _stamp(self, payload: bytes, arrival: float) -> None:
        self.stamps[arrival] = int.from_bytes(payload[1200:1204], "little")

    async def receive(self) -> tuple[bytes, float]:
        """As ``VelodyneReceiver.receive``; also maps the arrival time to the timestamp."""
        payload, arrival = await super().receive()
        self._stamp(payload, arrival)
        return payload, arrival

    async def receive_batch(self, max_packets: int = 64) -> list[tuple[bytes, float]]:
        """As ``VelodyneReceiver.receive_batch`` (what the runtime calls), stamping each."""
        batch = await super().receive_batch(max_packets)
        for payload, arrival in batch:
            self._stamp(payload, arrival)
        if len(self.stamps) > 8192:
            # Oldest first (insertion order): a scan's last packet is far newer than these.
            for key in list(self.stamps)[:4096]:
                del self.stamps[key]
        return batch


def summary_ms(h: Histogram, *, mean: bool = False) -> dict[str, float | int | None]:
    """``{p50, p99, max, n}`` (and ``mean``) in ms; None where there are no samples."""
    s: dict[str, float | int | None] = dict(h.summary_ms())
    v = h.values()
    if mean:
        s["mean"] = round(float(np.mean(v)) * 1e3, 4) if v.size else None
    return {k: (None if isinstance(x, float) and not math.isfinite(x) else x) for k, x in s.items()}


def array_summary_ms(
    values: np.ndarray[Any, np.dtype[np.float64]],
) -> dict[str, float | int | None]:
    """``{p50, p99, max, n}`` in ms of seconds ``values``."""
    if values.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    p50, p99 = np.percentile(values, [50, 99])
    return {
        "p50": round(float(p50) * 1e3, 4),
        "p99": round(float(p99) * 1e3, 4),
        "max": round(float(values.max()) * 1e3, 4),
        "n": int(values.size),
    }


def bench_config(out: Path, port: int, spec: LatencySpec, base: Config | None = None) -> Config:
    """The runtime's config for a bench run in ``out`` (the sim config, loopback devices)."""
    cfg = sim_config(base or default_sim_config(), out, port)
    return replace(
        cfg,
        lidar={"trigger": spec.trigger},
        recording={"enabled": spec.recording, "directory": str(out / "recordings")},
    )


def simside_command(
    cfg: Config, config_path: Path, duration: float, timing: Path | None
) -> list[str]:
    """The command line of the simulated car (instrumented when ``timing`` is given)."""
    return simcar_command(
        cfg,
        config_path,
        world="hallway_loop",
        script="0.5 hold RB",
        duration=duration,
        module="firmware_host.bench.simside" if timing is not None else "firmware_host",
        extra=("--timing", str(timing)) if timing is not None else (),
    )


@dataclass
class _Collected:
    # (sensor ts, output computed, command number on the wire)
    frames: list[tuple[int, float, int]] = field(default_factory=list)
    latency: Histogram = field(default_factory=lambda: Histogram(_CAPACITY))
    data_age: Histogram = field(default_factory=lambda: Histogram(_CAPACITY))
    lateness: Histogram = field(default_factory=lambda: Histogram(_CAPACITY))
    duration: float = 0.0
    packets: int = 0
    error: str | None = None


class _FrameTimes(CycleListener):
    """Per scan-caused frame written: the scan's sensor timestamp, the time its output was
    computed and its number among the commands written (``commands_sent`` counts them)."""

    def __init__(self, rx: StampingReceiver, got: _Collected) -> None:
        self.collecting = False
        self.counters: TransportCounters | None = None
        self._stamps = rx.stamps
        self._frames = got.frames

    def on_output(self, output: OutputStep, scan: LaserScan | None, written: float | None) -> None:
        c = self.counters
        if self.collecting and scan is not None and written is not None and c is not None:
            ts = self._stamps.get(scan.received)
            if ts is not None:
                # Called right after the write: no other command went out in between.
                self._frames.append((ts, output.t, c.commands_sent - 1))


async def _drive(
    cfg: Config, spec: LatencySpec, car: CarProcess, on_progress: Callable[[str], None]
) -> _Collected:
    got = _Collected()
    rx = StampingReceiver(
        cfg.lidar.host,
        cfg.lidar.port,
        sensor_ip=cfg.lidar.sensor_ip or None,
        rcvbuf_bytes=cfg.lidar.rcvbuf_bytes,
        log_interval=cfg.logging.summary_interval,
    )
    listeners: list[CycleListener] = []
    on_exit: tuple[Callable[[], object], ...] = ()
    if spec.recording:
        from firmware_host.recording.channels import Recorder
        from firmware_host.recording.listener import ChannelsListener

        recorder = Recorder.from_config(cfg.recording)
        listeners.append(ChannelsListener(recorder, cfg))
        on_exit = (recorder.close,)
    frames = _FrameTimes(rx, got)
    listeners.append(frames)
    async with simulated_car_session(
        cfg,
        car,
        receiver=rx,
        listeners=listeners,
        on_exit=on_exit,
        startup_timeout=30.0,
    ) as session:
        runtime = session.runtime
        if not await session.ready(40.0):
            got.error = "the runtime did not start within 40 s (see the run's logs)"
            return got
        if spec.cpu is not None:
            os.sched_setaffinity(0, {spec.cpu})  # 0: the calling thread only
        await anyio.sleep(spec.warmup)
        # Fresh histograms: the warm-up (first rotation, dead-man, first fits) is left out.
        runtime.stats.latency = got.latency
        runtime.stats.data_age = got.data_age
        runtime.output_loop.lateness = got.lateness
        frames.counters = runtime.vesc.counters
        frames.collecting = True
        t0 = anyio.current_time()
        p0 = rx.accepted
        next_note = t0 + 10.0
        while True:
            await anyio.sleep(0.25)
            now = anyio.current_time()
            elapsed = now - t0
            if not session.car_running():
                got.error = f"the simulated car exited early (code {car.returncode})"
                break
            if now >= next_note:
                next_note = now + 10.0
                on_progress(f"  {spec.name}: {elapsed:.0f} s, {got.latency.count} scans")
            enough = got.latency.count >= spec.min_scans and elapsed >= spec.min_duration
            if enough or elapsed >= spec.max_duration:
                break
        frames.collecting = False
        got.duration = anyio.current_time() - t0
        got.packets = rx.accepted - p0
        session.request_stop("bench: done")
    return got


def hil_latency(
    frames: list[tuple[int, float, int]], timing: Path
) -> tuple[np.ndarray[Any, np.dtype[np.float64]], int, bool]:
    """HIL latencies (s) of ``frames`` from the sim side's timing file, how many frames were
    unmatched, and whether the command numbering held (False: matched by time instead)."""
    data = np.load(timing)
    send_ts, send_t, reads = data["send_ts"], data["send_t"], data["cmd_t"]
    sent = dict(zip(send_ts.tolist(), send_t.tolist(), strict=True))
    by_number = all(2 * k < reads.size and float(reads[2 * k]) >= began for _ts, began, k in frames)
    ordered = np.sort(reads)
    out: list[float] = []
    unmatched = 0
    for ts, began, k in frames:
        s = sent.get(ts)
        if by_number:
            read = float(reads[2 * k])
        else:
            i = int(np.searchsorted(ordered, began, side="left"))
            read = float(ordered[i]) if i < ordered.size else math.nan
        if s is None or not math.isfinite(read):
            unmatched += 1
            continue
        out.append(read - s)
    return np.asarray(out, dtype=np.float64), unmatched, by_number


def run_latency(
    spec: LatencySpec, workdir: Path, on_progress: Callable[[str], None] = print
) -> LatencyResult:
    """One latency run in ``workdir/spec.name``; see the module docstring."""
    out = workdir / spec.name
    out.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    cfg = bench_config(out, port, spec)
    config_path = out / "config.toml"
    config_path.write_text(to_toml(cfg))
    timing = out / "timing.npz"
    car = CarProcess(
        simside_command(cfg, config_path, spec.max_duration + 60.0, timing),
        out / "simside.jsonl",
    )
    backend_options = {"use_uvloop": True} if spec.uvloop else {}
    affinity = os.sched_getaffinity(0)
    try:
        got = anyio.run(_drive, cfg, spec, car, on_progress, backend_options=backend_options)
    finally:
        os.sched_setaffinity(0, affinity)
    notes: list[str] = []
    hil: dict[str, float | int | None] | None = None
    if timing.exists() and got.frames:
        values, unmatched, by_number = hil_latency(got.frames, timing)
        hil = array_summary_ms(values)
        if not by_number:
            notes.append(
                f"{spec.name}: HIL frames matched by time (a read came before its output: "
                "the command numbering did not hold)"
            )
        if unmatched:
            notes.append(f"{spec.name}: {unmatched} of {len(got.frames)} frames not matched")
    return LatencyResult(
        latency=summary_ms(got.latency),
        data_age=summary_ms(got.data_age, mean=True),
        lateness=summary_ms(got.lateness),
        hil=hil,
        duration_s=round(got.duration, 2),
        packets_per_s=round(got.packets / got.duration, 1) if got.duration > 0 else 0.0,
        notes=notes,
        error=got.error,
    )
