"""Replay: the control stack offline, on recorded sensor data.

Two ways to drive the stack, both without I/O and without a clock (every time comes
from the recording):

- :func:`replay_steps` repeats a recorded run. The runtime numbers every control-stack
  step (a follower scan, a safety scan, an output tick, a gate, e-stop or teleop
  command, an output) and records it on ``/control/steps`` and ``/arbiter/output``
  (see ``docs/recording.md``). Replay feeds the recorded packets to the assembler in the
  same calls (batches and timeout polls at the same places in the packet stream), and
  runs the steps in their recorded order at their recorded process times, with the
  measured speed the safety controller used. With the run's config the outputs are the
  recorded ones, bit for bit; with other gains they are what those gains would have
  commanded on the same scans.
- :func:`replay_clocked` runs on packets alone (a pcap of a real drive, or a recording
  made without the step log): a simulated clock given by the packet times; each scan is
  handled when its last packet arrives, the output loop ticks at ``arbiter.rate_hz``,
  the navigation gate follows a given timeline (or is open from the start) and the
  measured speed comes from a telemetry timeline when there is one.

:func:`compare_outputs` checks replayed outputs against recorded ones, and
:func:`write_plots` draws the estimated distance error and the commands (matplotlib,
imported only there).
"""

from __future__ import annotations

import bisect
import math
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from control.follower import WallFollower
from control.messages import Drive, LaserScan
from control.safety import SafetyStatus
from firmware_host.arbiter import NAVIGATION, TELEOP
from firmware_host.config import Config
from firmware_host.control_cycle import (
    NO_SPEED,
    ControlCycle,
    CycleListener,
    ImmediateEdge,
    MeasuredSpeed,
)
from firmware_host.steps import (
    STEP_KINDS,
    BatchStep,
    CheckStep,
    ConeStep,
    EstopStep,
    GateStep,
    OutputStep,
    SideStep,
    Step,
    StepError,
    SubmitStep,
    TickStep,
    assert_never,
    output_from_json,
    step_from_json,
)

# How many recent scans are kept for the steps to pick from: the runtime's one-slot
# queues drop a scan only for a newer one, so a step never reaches far back.
_SCAN_MEMORY = 512


class ReplayError(ValueError):
    """The recording cannot be replayed this way (the message says why)."""


@dataclass(frozen=True)
class ReplayOutput:
    """One arbiter output: what was commanded, by which input, and why."""

    t: float
    speed: float
    steering: float
    active: str | None
    cause: str | None = None  # side, cone, tick, joystick
    seq: int | None = None  # the causing scan's sequence number
    op: int | None = None  # the step number in the recorded run


@dataclass(frozen=True)
class GateChange:
    """The gates and the e-stop from time ``t`` on (None: unchanged)."""

    t: float
    navigation: bool | None = None
    teleop: bool | None = None
    estop: bool | None = None


@dataclass
class ReplayResult:
    """What a replay did: its outputs, the follower's estimates and the counters."""

    mode: str  # "steps" or "clock"
    outputs: list[ReplayOutput] = field(default_factory=list)
    estimates: list[tuple[float, float]] = field(default_factory=list)  # (t, error m)
    # What the follower submitted to navigation: (t, speed m/s, steering rad).
    follower: list[tuple[float, float, float]] = field(default_factory=list)
    safety: list[tuple[float, str, str]] = field(default_factory=list)  # (t, state, reason)
    packets: int = 0
    scans: int = 0  # scans the assembler produced
    side_scans: int = 0  # scans the follower handled
    cone_scans: int = 0  # scans the safety controller handled
    no_estimate: int = 0
    safety_stops: int = 0
    lost_packets: int = 0
    invalid_packets: int = 0
    stamp_mismatches: int = 0  # steps whose scan came out different from the recorded one
    start: float | None = None
    end: float | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def mean_abs_error(self) -> float:
        """Mean |distance error| over the follower's estimates (m), as the car saw it."""
        if not self.estimates:
            return math.nan
        return sum(abs(e) for _, e in self.estimates) / len(self.estimates)

    def summary(self) -> dict[str, Any]:
        """The figures ``racecar replay`` prints."""
        by_input: dict[str, int] = {}
        for o in self.outputs:
            key = o.active or "none"
            by_input[key] = by_input.get(key, 0) + 1
        mae = self.mean_abs_error
        return {
            "mode": self.mode,
            "duration_s": (
                round(self.end - self.start, 3)
                if self.start is not None and self.end is not None
                else 0.0
            ),
            "packets": self.packets,
            "lost_packets": self.lost_packets,
            "invalid_packets": self.invalid_packets,
            "scans": self.scans,
            "follower_scans": self.side_scans,
            "safety_scans": self.cone_scans,
            "estimates": len(self.estimates),
            "no_estimate": self.no_estimate,
            "mean_abs_error_m": None if math.isnan(mae) else round(mae, 4),
            "safety_stops": self.safety_stops,
            "commands": len(self.outputs),
            "commands_moving": sum(o.speed != 0.0 for o in self.outputs),
            "commands_by_input": by_input,
            "stamp_mismatches": self.stamp_mismatches,
            "notes": list(self.notes),
        }


class _ResultListener(CycleListener):
    """Replay's result, from what the cycle did."""

    def __init__(self, result: ReplayResult, safety_state: str) -> None:
        self.result = result
        self._safety_state = safety_state
        # On a simulated clock the step numbers are the replay's own, not the run's.
        self._keep_op = result.mode == "steps"

    def on_packets(self, payloads: Sequence[bytes], times: Sequence[float]) -> None:
        r = self.result
        r.packets += len(payloads)
        if r.start is None:
            r.start = times[0]
        r.end = times[-1]

    def on_scans(self, scans: Sequence[LaserScan]) -> None:
        self.result.scans += len(scans)

    def on_step(self, step: Step) -> None:
        if isinstance(step, SideStep):
            self.result.side_scans += 1
        elif isinstance(step, ConeStep):
            self.result.cone_scans += 1

    def on_follower(self, now: float, drive: Drive | None, follower: WallFollower) -> None:
        if drive is not None:
            self.result.follower.append((now, drive.speed, drive.steering))
            if follower.error is not None:
                self.result.estimates.append((now, follower.error))

    def on_safety(self, now: float, status: SafetyStatus, scan: LaserScan | None) -> None:
        state = status.state.value
        if state != self._safety_state:
            self._safety_state = state
            self.result.safety.append((now, state, status.reason.value))

    def on_output(self, output: OutputStep, scan: LaserScan | None, written: float | None) -> None:
        o = output
        op = o.op if self._keep_op else None
        r = self.result
        r.outputs.append(
            ReplayOutput(o.t, o.speed, o.steering, o.active, cause=o.cause, seq=o.seq, op=op)
        )
        r.end = o.t if r.end is None else max(r.end, o.t)


def _cycle(cfg: Config, mode: str) -> tuple[ControlCycle, ReplayResult]:
    """The control cycle with replay's result listening."""
    result = ReplayResult(mode=mode)
    cycle = ControlCycle(cfg)
    cycle.listeners.add(_ResultListener(result, cycle.stack.safety.state.value))
    # The runtime's once-a-second assembly line would print per replayed second; the
    # summary reports the same counters once.
    cycle.assembler.log_interval = math.inf
    return cycle, result


def _finish(cycle: ControlCycle, r: ReplayResult) -> ReplayResult:
    r.no_estimate = cycle.stack.follower.no_estimate
    r.safety_stops = cycle.stack.safety.stops
    r.lost_packets = cycle.assembler.lost_packets
    r.invalid_packets = cycle.assembler.invalid_packets
    return r


# --------------------------------------------------------------------------- steps


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _ordered(
    steps: Iterable[Mapping[str, Any]], outputs: Iterable[Mapping[str, Any]]
) -> tuple[list[tuple[int, int, Step | OutputStep]], dict[int, int], list[str]]:
    """Steps and outputs merged in step order; the packet batches by first sequence number.

    The runtime logs a step once the write it led to is done, so the file order differs
    from the step order (by a few steps). The step log is held in memory: about 200
    small messages per second of driving. A step of a kind this version does not know
    is left out and named in the third list.
    """
    batches: dict[int, int] = {}
    unknown: list[str] = []
    items: list[tuple[int, int, Step | OutputStep]] = []
    k = 0
    try:
        for d in steps:
            if "op" not in d:
                raise ReplayError("a /control/steps message has no op")
            if d.get("kind") not in STEP_KINDS:
                unknown.append(str(d.get("kind")))
                continue
            step = step_from_json(d)
            if isinstance(step, BatchStep):
                batches[step.first] = step.count
                continue
            items.append((step.op, k, step))
            k += 1
        for d in outputs:
            if d.get("op") is None:
                raise ReplayError(
                    "the recorded /arbiter/output messages carry no step number (op): the"
                    " recording predates the step log; replay it with the simulated clock"
                )
            out = output_from_json(d)
            items.append((out.op, k, out))
            k += 1
    except StepError as exc:
        raise ReplayError(str(exc)) from exc
    items.sort(key=lambda item: (item[0], item[1]))
    return items, batches, unknown


def replay_steps(
    cfg: Config,
    packets: Iterable[tuple[float, int, bytes]],
    steps: Iterable[Mapping[str, Any]],
    outputs: Iterable[Mapping[str, Any]],
) -> ReplayResult:
    """Repeat a recorded run: ``packets`` as ``(receive_time, seq, payload)`` in order,
    ``steps`` the ``/control/steps`` messages, ``outputs`` the ``/arbiter/output`` ones.

    Raises :class:`ReplayError` when the recording has no step log, or when a step asks
    for a scan the packets do not produce (the LIDAR settings differ from the run's).
    """
    ordered, batches, unknown = _ordered(steps, outputs)
    cycle, res = _cycle(cfg, "steps")
    res.notes.extend(f"unknown step kind {kind!r} skipped" for kind in unknown)
    pk = iter(packets)
    fed = 0  # packets given to the assembler, counted as the runtime counts them
    started = False
    scans: OrderedDict[tuple[str | None, int], LaserScan] = OrderedDict()

    def store(new: list[LaserScan]) -> None:
        for scan in new:
            scans[(scan.sector, scan.seq)] = scan
            if len(scans) > _SCAN_MEMORY:
                scans.popitem(last=False)

    def feed_next() -> bool:
        nonlocal fed, started
        try:
            t, seq, payload = next(pk)
        except StopIteration:
            return False
        if not started:
            started = True
            if seq != 0:
                res.notes.append(
                    f"the packets start at #{seq}: the recording's first file is missing,"
                    " so the replay cannot match the run"
                )
        elif seq != fed:
            res.notes.append(f"packets #{fed}..#{seq - 1} are missing from the recording")
        payloads, times = [payload], [t]
        for _ in range(batches.get(seq, 1) - 1):
            try:
                t2, _seq2, p2 = next(pk)
            except StopIteration:
                break
            payloads.append(p2)
            times.append(t2)
        fed = seq + len(payloads)
        store(cycle.feed(payloads, times))
        return True

    def scan_for(step: SideStep | ConeStep) -> LaserScan:
        key = (step.sector, step.seq)
        while key not in scans:
            if not feed_next():
                raise ReplayError(
                    f"the packets never produce scan #{key[1]} of sector {key[0]!r} that"
                    f" step {step.op} used: are the [lidar] settings the recording's?"
                )
        scan = scans[key]
        if not math.isnan(step.stamp) and step.stamp != scan.stamp:
            res.stamp_mismatches += 1
        return scan

    for _op, _k, item in ordered:
        match item:
            case SideStep():
                cycle.side(scan_for(item), item.t, op=item.op)
            case ConeStep():
                speed = MeasuredSpeed(item.measured_speed, item.speed_fresh)
                cycle.cone(scan_for(item), item.t, speed, op=item.op)
            case TickStep():
                while fed < item.packets and feed_next():
                    pass
                store(cycle.poll(item.t))
                cycle.tick(item.t, op=item.op)
            case CheckStep():
                cycle.check(item.t, op=item.op)
            case OutputStep():
                pending = cycle.output(item.t, item.cause, op=item.op, seq=item.seq)
                cycle.sent(pending, item.t if item.sent else None, held=item.held)
            case SubmitStep():
                cycle.submit(item.input, Drive(item.speed, item.steering), item.t, op=item.op)
            case GateStep():
                cycle.set_gate(item.input, item.enabled, item.t, item.reason, op=item.op)
            case EstopStep():
                cycle.set_estop(item.active, item.t, item.reason, op=item.op)
            case BatchStep():  # applied with the packets (see _ordered)
                pass
            case _:
                assert_never(item)
    if res.stamp_mismatches:
        res.notes.append(
            f"{res.stamp_mismatches} scans differ from the recorded ones (other [lidar] settings?)"
        )
    return _finish(cycle, res)


# --------------------------------------------------------------------------- clock


class _Timeline:
    """The latest ``(t, value)`` sample at or before a time."""

    def __init__(self, samples: Iterable[tuple[float, float]]) -> None:
        pairs = sorted(samples)
        self.times = [t for t, _ in pairs]
        self.values = [v for _, v in pairs]

    def at(self, t: float) -> tuple[float, float] | None:
        i = bisect.bisect_right(self.times, t) - 1
        return (self.times[i], self.values[i]) if i >= 0 else None


def replay_clocked(
    cfg: Config,
    packets: Iterable[tuple[float, bytes]],
    *,
    gates: Sequence[GateChange] = (),
    telemetry: Iterable[tuple[float, float]] = (),
    open_navigation: bool = False,
) -> ReplayResult:
    """Run the stack on ``packets`` (``(time, payload)``, in order) on a simulated clock.

    Each scan is handled at the arrival time of its last packet, as the runtime's tasks
    would with no delay: a follower scan submits to navigation and, if it gave a
    command, an output follows; a safety scan is checked with the measured speed of
    ``telemetry`` (``(t, m/s)`` samples; fresh within ``vesc.telemetry_stale``) and an
    output follows. Between packets the output loop ticks at ``arbiter.rate_hz`` (the
    timeout poll, the stale-scan watchdog, an output). ``gates`` apply at their times;
    ``open_navigation`` opens the navigation gate at the first packet (a pcap has no
    joystick).
    """
    period = 1.0 / cfg.arbiter.rate_hz
    stale = cfg.vesc.telemetry_stale
    tel = _Timeline(telemetry)

    def measured(now: float) -> MeasuredSpeed:
        sample = tel.at(now)
        if sample is None:
            return NO_SPEED
        return MeasuredSpeed(sample[1], now - sample[0] <= stale)

    cycle, result = _cycle(cfg, "clock")
    edge = ImmediateEdge(cycle, speed=measured)
    pending = sorted(gates, key=lambda g: g.t)
    gi = 0
    next_tick: float | None = None

    def apply_gates(upto: float) -> None:
        nonlocal gi
        while gi < len(pending) and pending[gi].t <= upto:
            g = pending[gi]
            gi += 1
            if g.estop is not None:
                cycle.set_estop(g.estop, g.t, "recorded")
            if g.teleop is not None:
                cycle.set_gate(TELEOP, g.teleop, g.t, "recorded")
            if g.navigation is not None:
                cycle.set_gate(NAVIGATION, g.navigation, g.t, "recorded")
            edge.output(g.t, "joystick")

    for t, payload in packets:
        if next_tick is None:
            next_tick = t + period
            if open_navigation:
                cycle.set_gate(NAVIGATION, True, t, "replay: open from the start")
        while next_tick <= t:
            apply_gates(next_tick)
            edge.tick(next_tick)
            next_tick += period
        apply_gates(t)
        edge.scans(cycle.feed([payload], [t]), t)
    return _finish(cycle, result)


def gates_from_joystick(messages: Iterable[Mapping[str, Any]]) -> list[GateChange]:
    """The gate timeline from recorded ``/joystick`` messages (their gate fields).

    Only changes count: the runtime re-records an unchanged state now and then (``repeat``),
    which is no new gate event.
    """
    out: list[GateChange] = []
    last: tuple[object, object, object] | None = None
    for m in messages:
        nav, tel, est = m.get("navigation_gate"), m.get("teleop_gate"), m.get("estop")
        if nav is None and tel is None and est is None:
            continue
        if (nav, tel, est) == last:
            continue
        last = (nav, tel, est)
        out.append(
            GateChange(
                float(m["t"]),
                navigation=None if nav is None else bool(nav),
                teleop=None if tel is None else bool(tel),
                estop=None if est is None else bool(est),
            )
        )
    return out


def gates_from_outputs(outputs: Sequence[ReplayOutput]) -> list[GateChange]:
    """A navigation gate open from the first to the last output navigation won.

    The fallback when a recording has no joystick messages: the gate itself was not
    recorded, only that navigation drove.
    """
    nav = [o.t for o in outputs if o.active == NAVIGATION]
    if not nav:
        return []
    return [GateChange(nav[0], navigation=True), GateChange(nav[-1], navigation=False)]


# --------------------------------------------------------------------------- comparison


@dataclass(frozen=True)
class OutputComparison:
    """Replayed outputs against recorded ones."""

    recorded: int
    replayed: int
    matched: int  # equal speed, steering (bit for bit) and active input, in order
    first_mismatch: str | None

    @property
    def exact(self) -> bool:
        """Every output reproduced, and nothing extra."""
        return self.first_mismatch is None and self.recorded == self.replayed


def compare_outputs(
    recorded: Sequence[ReplayOutput], replayed: Sequence[ReplayOutput]
) -> OutputComparison:
    """Compare in order; the first difference is described."""
    matched = 0
    first: str | None = None
    for i, (a, b) in enumerate(zip(recorded, replayed, strict=False)):
        same = (
            a.speed == b.speed
            and a.steering == b.steering
            and a.active == b.active
            and (a.op is None or b.op is None or a.op == b.op)
        )
        if same:
            matched += 1
        elif first is None:
            first = (
                f"output {i} (t={a.t:.4f}, cause {a.cause}): recorded speed={a.speed!r}"
                f" steering={a.steering!r} active={a.active}, replayed speed={b.speed!r}"
                f" steering={b.steering!r} active={b.active}"
            )
    if first is None and len(recorded) != len(replayed):
        first = f"{len(recorded)} outputs recorded, {len(replayed)} replayed"
    return OutputComparison(len(recorded), len(replayed), matched, first)


def outputs_from_messages(messages: Iterable[Mapping[str, Any]]) -> list[ReplayOutput]:
    """Recorded ``/arbiter/output`` messages as :class:`ReplayOutput` (in step order)."""
    out = [
        ReplayOutput(
            float(m["t"]),
            float(m["speed"]),
            float(m["steering"]),
            None if m.get("active") is None else str(m["active"]),
            cause=m.get("cause"),
            seq=_opt_int(m.get("seq")),
            op=_opt_int(m.get("op")),
        )
        for m in messages
    ]
    if all(o.op is not None for o in out):
        out.sort(key=lambda o: o.op or 0)
    return out


# --------------------------------------------------------------------------- plots


def write_plots(
    result: ReplayResult,
    out_dir: str | Path,
    recorded: Sequence[ReplayOutput] | None = None,
) -> list[Path]:
    """``error.png`` (the estimated distance error over time) and ``commands.png``
    (speed and steering; the recorded ones underneath when given). Needs matplotlib.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = result.start if result.start is not None else 0.0
    paths: list[Path] = []

    fig, ax = plt.subplots(figsize=(9, 3.5))
    if result.estimates:
        ax.plot([t - t0 for t, _ in result.estimates], [e for _, e in result.estimates], lw=1)
    ax.axhline(0.0, color="0.5", lw=0.8)
    for t, state, _reason in result.safety:
        if state == "stop":
            ax.axvline(t - t0, color="r", lw=0.8, alpha=0.6)
    mae = result.mean_abs_error
    ax.set_title(
        "estimated distance error"
        + ("" if math.isnan(mae) else f" (mean |e| {mae:.3f} m)")
        + "; red: safety stops"
    )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error (m)")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    paths.append(out / "error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    if recorded:
        rt = [o.t - t0 for o in recorded]
        a1.plot(rt, [o.speed for o in recorded], color="0.6", lw=3, label="recorded")
        a2.plot(rt, [o.steering for o in recorded], color="0.6", lw=3, label="recorded")
    xt = [o.t - t0 for o in result.outputs]
    a1.plot(xt, [o.speed for o in result.outputs], lw=1, label="replayed")
    a2.plot(xt, [o.steering for o in result.outputs], lw=1, label="replayed")
    a1.set_ylabel("speed (m/s)")
    a2.set_ylabel("steering (rad)")
    a2.set_xlabel("time (s)")
    a1.set_title("arbiter output")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
        a.legend(loc="upper right")
    fig.tight_layout()
    paths.append(out / "commands.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
