"""Run the simulated car as its own process, like hardware.

  racecar simcar --world hallway_loop --lidar-to 127.0.0.1:2368 \\
      --vesc-pty /tmp/sim/vesc --joystick-fifo /tmp/sim/joystick \\
      --script "0.5 hold RB" --out /tmp/sim

The runtime reaches it only through those transports: Velodyne UDP packets,
the VESC's serial protocol on a pty (or CAN frames), and js_event bytes in a
FIFO. Ground truth goes to OUT/truth.csv and OUT/obstacles.csv. The car's
mount pose and Ackermann gains are read from --config (the runtime's config),
so the simulated car matches the one the runtime thinks it drives.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Awaitable, Callable
from typing import Any

from firmware_host.config import Config, ConfigError, default_sim_config, load_config


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``:PORT``) as a tuple; ``argparse`` reports a ValueError."""
    host, _, port = text.rpartition(":")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return (host or "127.0.0.1", int(port))


def parse_pose(text: str) -> tuple[float, float, float]:
    """``X,Y,YAW`` (m, m, rad)."""
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW, got {text!r}") from exc
    return (x, y, yaw)


async def run_until_signal(run: Callable[[], Awaitable[object]]) -> None:
    """Await ``run()`` (a car's ``run``) until it ends or SIGTERM / SIGINT arrives."""
    import anyio

    async with anyio.create_task_group() as tg:

        async def on_signal() -> None:
            with anyio.open_signal_receiver(signal.SIGTERM, signal.SIGINT) as sigs:
                async for _ in sigs:
                    tg.cancel_scope.cancel()
                    return

        tg.start_soon(on_signal)
        await run()
        tg.cancel_scope.cancel()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``racecar simcar``'s options."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--world",
        default="hallway_loop",
        help="a built-in world, a world .toml or a map .yaml (default: hallway_loop)",
    )
    parser.add_argument(
        "--start", type=parse_pose, help="start pose X,Y,YAW (default: the world's)"
    )
    parser.add_argument(
        "--lidar-to",
        type=parse_host_port,
        default=("127.0.0.1", 2368),
        metavar="HOST:PORT",
        help="where the Velodyne packets go (default 127.0.0.1:2368)",
    )
    vesc = parser.add_mutually_exclusive_group(required=True)
    vesc.add_argument(
        "--vesc-pty",
        metavar="PATH",
        help="serve the VESC on a pty, linked at PATH (like /dev/vesc)",
    )
    vesc.add_argument(
        "--vesc-can", metavar="CHANNEL", help="serve the VESC on a python-can bus channel"
    )
    parser.add_argument(
        "--can-interface",
        default="virtual",
        help="python-can interface for --vesc-can (default virtual: same process only; use socketcan or udp_multicast across processes)",
    )
    parser.add_argument(
        "--joystick-fifo", metavar="PATH", help="play the scripted joystick into a FIFO at PATH"
    )
    parser.add_argument(
        "--script",
        default="0.5 hold RB",
        help="joystick script, e.g. '0.5 hold RB; 10 release RB' (see drivers/sim/joystick.py)",
    )
    parser.add_argument(
        "--duration", type=float, help="seconds to run (default: until SIGTERM/Ctrl-C)"
    )
    parser.add_argument("--out", metavar="DIR", help="write truth.csv and obstacles.csv here")
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="the runtime's config, for the mount pose and VESC gains (default: the shipped sim config)",
    )
    parser.add_argument(
        "--seed", type=int, default=1, help="seed of the sensor's flaws (default 1)"
    )
    parser.add_argument(
        "--dropout", type=float, help="fraction of LIDAR records with no return (default 0.2)"
    )
    parser.add_argument("--noise", type=float, help="LIDAR range noise sigma in m (default 0.01)")
    parser.add_argument(
        "--return-mode",
        choices=("strongest", "last", "dual"),
        default="strongest",
        help="LIDAR return mode; dual sends 1508 packets/s like a VLP-16 in dual mode",
    )


def build_options(args: argparse.Namespace, cfg: Config, **overrides: Any) -> Any:
    """The ``SimCarOptions`` for these flags and the car's config."""
    from drivers.sim.lidar_model import LidarFlaws, MountPose
    from drivers.sim.world import Pose2D, load_world
    from firmware_host.control_stack import conversion

    world = overrides.pop("world", None) or load_world(args.world)
    import dataclasses

    flaws = LidarFlaws()
    if args.dropout is not None:
        flaws = dataclasses.replace(flaws, dropout=args.dropout)
    if args.noise is not None:
        flaws = dataclasses.replace(flaws, noise_sigma=args.noise)
    from drivers.sim.car import SimCarOptions

    lid = cfg.lidar
    opts = SimCarOptions(
        world=world,
        start=Pose2D(*args.start) if args.start else None,
        lidar_to=args.lidar_to,
        vesc_pty=args.vesc_pty,
        vesc_can=args.vesc_can,
        can_interface=args.can_interface,
        controller_id=cfg.vesc.controller_id,
        joystick_fifo=args.joystick_fifo,
        script=args.script,
        duration=args.duration,
        out_dir=args.out,
        mount=MountPose(x=lid.mount_x, y=lid.mount_y, z=lid.mount_z, yaw_deg=lid.mount_yaw_deg),
        flaws=flaws,
        seed=args.seed,
        conversion=conversion(cfg),
        lidar_return_mode=getattr(args, "return_mode", "strongest"),
    )
    for k, v in overrides.items():
        setattr(opts, k, v)
    return opts


def run(args: argparse.Namespace) -> int:
    """Run the simulated car until --duration or a signal."""
    try:
        cfg = load_config(args.config) if args.config else default_sim_config()
    except ConfigError as exc:
        print(f"racecar simcar: {exc}", file=sys.stderr)
        return 2

    import anyio

    from drivers.sim.car import SimCar
    from drivers.sim.world import WorldError
    from firmware_host.logs import configure_logging

    configure_logging(args.log_level or "info", "json")
    try:
        opts = build_options(args, cfg)
    except (WorldError, OSError, ValueError) as exc:
        print(f"racecar simcar: {exc}", file=sys.stderr)
        return 2

    async def main() -> None:
        await run_until_signal(SimCar(opts).run)

    anyio.run(main)
    return 0
