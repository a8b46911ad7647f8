"""The simulated car as a process, with the timing hooks the HIL latency needs.

    python -m firmware_host.bench.simside [racecar simcar options] --timing FILE

Same options as ``racecar simcar`` plus ``--timing``: on exit (``--duration`` or
SIGTERM) it writes FILE (``.npz``) with, on the system-wide monotonic clock that the
runtime's ``anyio.current_time()`` also reads (CLOCK_MONOTONIC):

- ``send_ts`` / ``send_t``: every LIDAR datagram's sensor timestamp (µs past the hour,
  unique within a run) and the time its ``send`` returned;
- ``cmd_t``: the time the simulated VESC read each command it applied (SET_RPM,
  SET_CURRENT_BRAKE, SET_SERVO_POS...; the two frames of one command share a read).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    """Run the instrumented simulated car; exit 0 after writing the timing file."""
    from firmware_host.commands import simcar as simcar_command
    from firmware_host.config import ConfigError, default_sim_config, load_config

    parser = argparse.ArgumentParser(prog="python -m firmware_host.bench.simside")
    simcar_command.add_arguments(parser)
    parser.add_argument("--timing", required=True, metavar="FILE", help="where the .npz goes")
    parser.add_argument("--log-level", default="warning")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config) if args.config else default_sim_config()
    except ConfigError as exc:
        print(f"simside: {exc}", file=sys.stderr)
        return 2

    import anyio

    from drivers.sim.car import SimCar
    from drivers.sim.vesc import SimVesc
    from firmware_host.logs import configure_logging

    configure_logging(args.log_level, "json")
    opts = simcar_command.build_options(args, cfg)
    send_ts: list[int] = []
    send_t: list[float] = []
    cmd_t: list[float] = []

    def on_send(timestamp_us: int, t: float) -> None:
        send_ts.append(timestamp_us)
        send_t.append(t)

    def on_command(_vesc: SimVesc, now: float) -> None:
        cmd_t.append(now)

    async def run() -> None:
        car = SimCar(opts)
        car.sender.on_send = on_send
        car.vesc.on_command = on_command
        await simcar_command.run_until_signal(car.run)

    try:
        anyio.run(run)
    finally:
        path = Path(args.timing)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(
            tmp,
            send_ts=np.asarray(send_ts, dtype=np.int64),
            send_t=np.asarray(send_t, dtype=np.float64),
            cmd_t=np.asarray(cmd_t, dtype=np.float64),
        )
        tmp.replace(path)  # the reader never sees a half-written file
    return 0


if __name__ == "__main__":
    sys.exit(main())
