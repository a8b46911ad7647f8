"""Drive the simulated car with the real runtime: the README's main job.

  racecar sim                      30 s of wall following on hallway_loop
  racecar sim --side left --speed 0.5 --distance 0.8 --duration 60
  racecar sim --record --viz       record to the --out directory and watch in Foxglove

It starts the simulated car (``racecar simcar``) as its own process, with its
VESC on a pty, its Velodyne on loopback UDP and a scripted joystick on a FIFO
that holds RB (the autonomy dead-man) from 0.5 s. The runtime runs here, with
the same drivers it uses on the car. A status line shows the measured speed,
the car's distance error, the active arbiter input and the safety state; the
summary at the end uses the simulator's ground truth. Ctrl-C stops both
processes cleanly.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import sys
from pathlib import Path
from typing import Any, TextIO

from firmware_host.commands.run import OutputError, RunOutputs, add_output_arguments, open_outputs
from firmware_host.config import Config, default_sim_config, load_config
from firmware_host.sim_session import (
    CarProcess,
    free_udp_port,
    priority_text,
    runs_as_deployed,
    sim_config,
    simcar_command,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``racecar sim``'s options."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--duration", type=float, default=30.0, help="seconds of driving (default 30)"
    )
    parser.add_argument(
        "--world",
        default="hallway_loop",
        help="built-in world, world .toml or map .yaml (default hallway_loop)",
    )
    parser.add_argument(
        "--side", choices=("left", "right"), help="wall to follow (default: the config's, right)"
    )
    parser.add_argument(
        "--speed", type=float, help="cruise speed in m/s (default: the config's, 1.0)"
    )
    parser.add_argument(
        "--distance", type=float, help="desired wall distance in m (default: the config's, 1.0)"
    )
    parser.add_argument(
        "--config", metavar="FILE", help="runtime config (default: the shipped sim config)"
    )
    parser.add_argument(
        "--out", metavar="DIR", help="where logs and truth go (default runs/sim-<time>)"
    )
    parser.add_argument(
        "--script", default="0.5 hold RB", help="joystick script (default: hold RB from 0.5 s)"
    )
    parser.add_argument("--seed", type=int, default=1, help="seed of the simulated sensor's flaws")
    add_output_arguments(parser, "the run's --out directory")


class StatusLine:
    """The live status line: rewritten in place on a TTY, one line a second otherwise."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self._last_plain = -math.inf

    def show(self, t: float, text: str) -> None:
        if self.tty:
            self.stream.write("\r\x1b[2K" + text)
            self.stream.flush()
        elif t - self._last_plain >= 1.0:
            self._last_plain = t
            self.stream.write(text + "\n")
            self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def run(args: argparse.Namespace) -> int:
    """Run the simulated car and the runtime together; print the summary."""
    from drivers.sim.world import WorldError, load_world
    from firmware_host.config import ConfigError

    try:
        # Check the world here: a bad name must not surface as a silent simulated car.
        load_world(args.world)
    except (WorldError, OSError, ValueError) as exc:
        print(f"racecar sim: world {args.world!r}: {exc}", file=sys.stderr)
        return 2
    try:
        base = load_config(args.config) if args.config else default_sim_config()
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        out = Path(args.out or f"runs/sim-{stamp}").resolve()
        out.mkdir(parents=True, exist_ok=True)
        port = free_udp_port()
        cfg = sim_config(base, out, port, args.side, args.speed, args.distance)
    except ConfigError as exc:
        print(f"racecar sim: {exc}", file=sys.stderr)
        return 2
    from firmware_host.config import to_toml

    config_path = out / "config.toml"
    config_path.write_text(to_toml(cfg))
    import anyio

    from firmware_host.logs import logging_to

    print(
        f"racecar sim: world {args.world}, follow the {cfg.follower.side} wall at "
        f"{cfg.follower.distance:g} m, {cfg.follower.speed:g} m/s, for {args.duration:g} s"
    )
    print(f"  logs: {out}")
    # The car runs longer than the drive so that the runtime's last zero reaches it.
    car = CarProcess(
        simcar_command(
            cfg,
            config_path,
            world=args.world,
            script=args.script,
            duration=args.duration + 30.0,
            out=out,
            seed=args.seed,
        ),
        out / "simcar.jsonl",
    )
    with logging_to(out / "runtime.jsonl", args.log_level or cfg.logging.level):
        try:
            outputs = open_outputs(cfg, args.record, args.viz, default_dir=str(out))
        except OutputError as exc:
            print(f"racecar sim: {exc}", file=sys.stderr)
            return 2
        if outputs.recorder is not None:
            print(f"  recording: {outputs.recorder.current_file}")
        if outputs.view is not None:
            print(f"  live view: {outputs.view.url} (layout docs/foxglove/racecar-layout.json)")
        runtime: Any = None
        try:
            with runs_as_deployed() as real_time:
                print(f"  runtime: {priority_text(real_time)}")
                code, runtime = anyio.run(_run_sim, args, outputs.cfg, car, outputs)
        finally:
            outputs.close()
    if runtime is not None:
        print_summary(args, cfg, out, runtime)
    if outputs.recorder is not None:
        files = ", ".join(str(f) for f in outputs.recorder.files)
        print(f"  recording: {files} (replay: racecar replay {outputs.recorder.directory})")
    return int(code)


async def _run_sim(
    args: argparse.Namespace,
    cfg: Config,
    car: CarProcess,
    outputs: RunOutputs | None = None,
) -> tuple[int, Any]:
    import anyio

    from firmware_host.sim_session import simulated_car_session

    status = StatusLine(sys.stdout)
    try:
        async with simulated_car_session(
            cfg,
            car,
            listeners=outputs.listeners if outputs is not None else (),
            on_exit=outputs.on_exit if outputs is not None else (),
        ) as session:
            runtime = session.runtime
            if await session.ready(30.0):
                t0 = anyio.current_time()
                while not session.done.is_set():
                    t = anyio.current_time() - t0
                    if t >= args.duration:
                        session.request_stop("duration reached")
                        break
                    if not session.car_running():
                        session.request_stop("simulated car exited")
                        break
                    speed = session.measured_speed()
                    err = runtime.stack.follower.error
                    status.show(
                        t,
                        f"t={t:5.1f}s  speed="
                        + (f"{speed:5.2f}" if math.isfinite(speed) else "  n/a")
                        + " m/s  error="
                        + (f"{err:+.3f} m" if err is not None else "  n/a  ")
                        + f"  active={runtime.stack.arbiter.active or 'none':10s}"
                        f"  safety={runtime.stack.safety.state.value}",
                    )
                    await anyio.sleep(0.1)
            await session.done.wait()
    finally:
        status.end()
    return session.exit_code if session.exit_code is not None else 1, runtime


def print_summary(args: argparse.Namespace, cfg: Config, out: Path, runtime: Any) -> None:
    """The end-of-run summary from the ground truth and the runtime's counters."""
    from drivers.sim.raycast import RayCaster
    from drivers.sim.world import load_world
    from firmware_host.metrics import count_collisions, error_stats, read_truth, true_wall_distance

    truth_path = out / "truth.csv"
    if not truth_path.exists():
        print(
            f"racecar sim: no ground truth was written ({truth_path}); see {out / 'simcar.jsonl'}"
        )
        return
    truth = read_truth(truth_path)
    world = load_world(args.world)
    moving = truth.speed > 0.05
    e = (
        true_wall_distance(RayCaster(world), truth.x, truth.y, truth.yaw, cfg.follower.side)
        - cfg.follower.distance
    )
    e = e[moving] if moving.any() else e[:0]
    stats = error_stats(truth.t[moving], e)
    lat = runtime.stats.latency.summary_ms()
    print("summary:")
    print(
        f"  driven: {truth.t[-1] if len(truth) else 0:.1f} s of sim time, "
        f"{float(moving.mean()) * 100 if len(truth) else 0:.0f} % of it moving"
    )
    print(
        f"  distance error (truth): mean |e| {stats.mean_abs_error_m:.3f} m, rms {stats.rms_error_m:.3f} m, max {stats.max_error_m:.3f} m"
    )
    print(
        f"  collisions: {count_collisions(truth.collided)}   safety stops: {runtime.stack.safety.stops}"
    )
    print(
        f"  scan -> VESC latency: p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms "
        f"over {lat['n']} commands"
    )
    print(f"  logs: {out / 'runtime.jsonl'}, {out / 'simcar.jsonl'}; truth: {truth_path}")
