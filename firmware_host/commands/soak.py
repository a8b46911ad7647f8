"""Soak the runtime: hours of driving the simulated car, compressed into minutes.

  racecar soak --minutes 10            the standard soak (10 min of wall time)
  racecar soak --minutes 0.5           a quick try

The simulated car runs as its own process (``racecar simcar``), streaming the
VLP-16 at its full packet rate (754 datagrams/s) over loopback UDP, with its
VESC on a pty and a joystick FIFO that holds RB, exactly as ``racecar sim``
does; the runtime runs here. Every interval (one minute, or less for a short
soak) it prints the runtime process's RSS, the scan -> VESC latency p50/p99 of
that interval, the output loop's overruns and the drop counters. At the end
it reports the RSS growth measured after the warm-up (the goal is < 5 MB),
the worst interval p99, the totals and, from the ground truth, the distance, the
contacts and the share of the time the car moved, and writes them to ``soak.json``.

Exit code: 0 when the run completed, the RSS growth met the goal and the car drove
the whole time (moving at least 95 % of the time after it first moved, no contact),
1 when not (or the run failed), 2 on a bad config.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from firmware_host.config import ConfigError, default_sim_config, load_config, to_toml

if TYPE_CHECKING:
    from firmware_host.sim_session import CarProcess

#: The RSS growth goal of the issue, after warm-up.
RSS_GOAL_MB = 5.0
#: The car must keep driving: the share of the time after it first moved that its true
#: speed is above MOVING_SPEED (m/s). A car parked for good by safety fails the soak.
MOVING_GOAL = 0.95
MOVING_SPEED = 0.05


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``racecar soak``'s options."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--minutes", type=float, default=10.0, help="wall-clock minutes to run (default 10)"
    )
    parser.add_argument(
        "--warmup",
        type=float,
        default=60.0,
        help="s before the RSS baseline is taken (default 60, at most a fifth of the run)",
    )
    parser.add_argument(
        "--interval",
        type=float,
        default=60.0,
        help="s per report row (default 60, at most a fifth of the run)",
    )
    parser.add_argument(
        "--world",
        default="hallway_loop",
        help="built-in world or world file (default hallway_loop)",
    )
    parser.add_argument(
        "--config", metavar="FILE", help="runtime config (default: the shipped sim config)"
    )
    parser.add_argument(
        "--out", metavar="DIR", help="where logs and soak.json go (default runs/soak-<time>)"
    )
    parser.add_argument("--seed", type=int, default=1, help="seed of the simulated sensor's flaws")


def rss_bytes(pid: int | None = None) -> int:
    """Resident set size of ``pid`` (default: this process) from /proc, in bytes."""
    path = f"/proc/{pid if pid is not None else 'self'}/status"
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


@dataclass
class Row:
    """One report interval."""

    t_s: float
    rss_mb: float
    car_rss_mb: float
    commands: int
    latency_p50_ms: float
    latency_p99_ms: float
    latency_max_ms: float
    packets: int
    overruns: int
    drops: dict[str, int] = field(default_factory=dict)


@dataclass
class SoakResult:
    """What ``soak.json`` holds."""

    minutes: float
    warmup_s: float
    rows: list[Row]
    rss_baseline_mb: float
    rss_end_mb: float
    rss_growth_mb: float
    rss_goal_mb: float
    worst_p99_ms: float
    commands: int
    packets: int
    drops: dict[str, int]
    udp_received: int
    exit_code: int
    collisions: int | None = None
    distance_m: float | None = None
    moving_fraction: float | None = None

    @property
    def drove(self) -> bool:
        """The car drove the whole time: moving at least ``MOVING_GOAL`` of the time after
        it first moved, with no contact (ground truth)."""
        return (
            self.moving_fraction is not None
            and self.moving_fraction >= MOVING_GOAL
            and self.collisions == 0
        )

    @property
    def passed(self) -> bool:
        """The run completed (exit 0), the RSS growth met the goal and the car drove."""
        return self.exit_code == 0 and self.rss_growth_mb < self.rss_goal_mb and self.drove


def _percent(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.1%}"


def _mb(n: int) -> float:
    return round(n / (1 << 20), 2)


def run(args: argparse.Namespace) -> int:
    """Run the soak; print the table and the verdict."""
    from firmware_host.sim_session import free_udp_port, sim_config

    if not args.minutes > 0:
        print("racecar soak: --minutes must be > 0", file=sys.stderr)
        return 2
    try:
        base = load_config(args.config) if args.config else default_sim_config()
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        out = Path(args.out or f"runs/soak-{stamp}").resolve()
        out.mkdir(parents=True, exist_ok=True)
        port = free_udp_port()
        cfg = sim_config(base, out, port, None, None, None)
    except ConfigError as exc:
        print(f"racecar soak: {exc}", file=sys.stderr)
        return 2
    config_path = out / "config.toml"
    config_path.write_text(to_toml(cfg))
    duration = args.minutes * 60.0
    warmup = min(max(args.warmup, 0.0), duration / 5.0)
    interval = min(max(args.interval, 1.0), duration / 5.0)

    import anyio

    from firmware_host.logs import logging_to
    from firmware_host.sim_session import (
        CarProcess,
        priority_text,
        runs_as_deployed,
        simcar_command,
    )

    print(
        f"racecar soak: {args.minutes:g} min on {args.world} at the full packet rate; "
        f"RSS baseline after {warmup:g} s, a row every {interval:g} s"
    )
    print(f"  logs: {out}")
    car = CarProcess(
        simcar_command(
            cfg,
            config_path,
            world=args.world,
            script="0.5 hold RB",
            duration=duration + 30.0,
            out=out,
            seed=args.seed,
        ),
        out / "simcar.jsonl",
    )
    with logging_to(out / "runtime.jsonl", args.log_level or "info"), runs_as_deployed() as rt:
        print(f"  runtime: {priority_text(rt)}")
        result = anyio.run(_soak, cfg, car, duration, warmup, interval)
    result.collisions, result.distance_m, result.moving_fraction = _truth_figures(out)
    (out / "soak.json").write_text(json.dumps(_jsonable(asdict(result)), indent=2))
    _print_summary(result, out)
    return 0 if result.passed else 1


def _jsonable(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    return x


def _truth_figures(out: Path) -> tuple[int | None, float | None, float | None]:
    """Collisions, the distance driven and the share of the time moving after the car
    first moved (speed > ``MOVING_SPEED``), from the simulator's ground truth."""
    truth = out / "truth.csv"
    if not truth.exists():
        return None, None, None
    import numpy as np

    from firmware_host.metrics import count_collisions, read_truth

    tr = read_truth(truth)
    path = float(np.hypot(np.diff(tr.x), np.diff(tr.y)).sum()) if len(tr) > 1 else 0.0
    moving = tr.speed > MOVING_SPEED
    # A car that never moved drove 0 % of the time.
    after = moving[int(np.argmax(moving)) :] if moving.any() else moving
    share = round(float(after.mean()), 4) if after.size else 0.0
    return int(count_collisions(tr.collided)), round(path, 1), share


async def _soak(
    cfg: Any, car: CarProcess, duration: float, warmup: float, interval: float
) -> SoakResult:
    import anyio

    from firmware_host.sim_session import simulated_car_session
    from firmware_host.stats import Histogram

    rows: list[Row] = []
    baseline: list[int] = []
    print(
        f"{'t (s)':>7} {'RSS MB':>7} {'car MB':>7} {'cmds':>6} {'p50 ms':>7} {'p99 ms':>7} "
        f"{'max ms':>7} {'pkts':>7} {'overrun':>7}  drops"
    )
    async with simulated_car_session(cfg, car, startup_timeout=30.0) as session:
        runtime = session.runtime

        async def monitor() -> None:
            if not await session.ready(60.0):
                return
            t0 = anyio.current_time()
            await anyio.sleep(warmup)
            baseline.append(rss_bytes())
            # The interval figures start after the warm-up, like the RSS baseline.
            runtime.stats.latency = Histogram(1 << 16)
            packets0 = runtime.stats.packets.total
            nxt = t0 + warmup
            while True:
                nxt += interval
                # The last row ends exactly at the duration.
                end = min(nxt, t0 + duration)
                await anyio.sleep_until(end)
                hist, runtime.stats.latency = runtime.stats.latency, Histogram(1 << 16)
                lat = hist.summary_ms()
                packets = runtime.stats.packets.total
                row = Row(
                    t_s=round(anyio.current_time() - t0, 1),
                    rss_mb=_mb(rss_bytes()),
                    car_rss_mb=_mb(rss_bytes(car.pid)),
                    commands=int(lat["n"]),
                    latency_p50_ms=float(lat["p50"]),
                    latency_p99_ms=float(lat["p99"]),
                    latency_max_ms=float(lat["max"]),
                    packets=packets - packets0,
                    overruns=runtime.output_loop.overruns,
                    drops=session.drops().as_dict(),
                )
                packets0 = packets
                rows.append(row)
                print(
                    f"{row.t_s:7.1f} {row.rss_mb:7.2f} {row.car_rss_mb:7.2f} {row.commands:6d} "
                    f"{row.latency_p50_ms:7.3f} {row.latency_p99_ms:7.3f} "
                    f"{row.latency_max_ms:7.2f} {row.packets:7d} {row.overruns:7d}  "
                    + " ".join(f"{k}={v}" for k, v in row.drops.items()),
                    flush=True,
                )
                if end >= t0 + duration:
                    session.request_stop("soak done")
                    return
                if not session.car_running():
                    session.request_stop("simulated car exited")
                    return

        async with anyio.create_task_group() as tg:

            async def stop_with_runtime() -> None:
                await session.done.wait()
                tg.cancel_scope.cancel()

            tg.start_soon(stop_with_runtime)
            tg.start_soon(monitor)
        drops = session.drops().as_dict()

    # The end figure is the last reading while running, not after the shutdown.
    rss_end = int(rows[-1].rss_mb * (1 << 20)) if rows else rss_bytes()
    base = baseline[0] if baseline else rss_end
    worst = max(
        (r.latency_p99_ms for r in rows if math.isfinite(r.latency_p99_ms)), default=math.nan
    )
    return SoakResult(
        minutes=duration / 60.0,
        warmup_s=warmup,
        rows=rows,
        rss_baseline_mb=_mb(base),
        rss_end_mb=_mb(rss_end),
        rss_growth_mb=round((rss_end - base) / (1 << 20), 2),
        rss_goal_mb=RSS_GOAL_MB,
        worst_p99_ms=worst,
        commands=runtime.stats.frames.total,
        packets=runtime.stats.packets.total,
        drops=drops,
        udp_received=runtime.receiver.received,
        exit_code=session.exit_code if session.exit_code is not None else 1,
    )


def _print_summary(r: SoakResult, out: Path) -> None:
    verdict = "met" if r.rss_growth_mb < r.rss_goal_mb else "MISSED"
    print("summary:")
    print(
        f"  RSS: {r.rss_baseline_mb:.2f} MB after warm-up -> {r.rss_end_mb:.2f} MB at the end: "
        f"growth {r.rss_growth_mb:+.2f} MB (goal < {r.rss_goal_mb:g} MB: {verdict})"
    )
    print(
        f"  latency p99 per interval: worst {r.worst_p99_ms:.3f} ms; "
        f"{r.commands} frames written, {r.packets} LIDAR packets ({r.udp_received} datagrams)"
    )
    print("  drops: " + ", ".join(f"{k}={v}" for k, v in r.drops.items()))
    print(
        f"  driven: {r.distance_m if r.distance_m is not None else 'n/a'} m, collisions: "
        f"{r.collisions if r.collisions is not None else 'n/a'}, moving "
        f"{_percent(r.moving_fraction)} of the time after it first moved (goal >= "
        f"{MOVING_GOAL:.0%}: {'met' if r.drove else 'MISSED'}; ground truth); exit {r.exit_code}"
    )
    print(f"  results: {out / 'soak.json'}")
