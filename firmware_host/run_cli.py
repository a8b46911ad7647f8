"""Run the car: ``racecar run --config /etc/racecar/racecar.toml``.

This is what the systemd unit starts. It opens the Velodyne UDP port, the VESC
(serial or CAN) and the joystick, and drives the car until SIGTERM or Ctrl-C
(exit 0) or a fault (exit 1, after a zero command). A bad config exits 2.
"""

from __future__ import annotations

import argparse
import sys

from firmware_host.config import Config, ConfigError, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``racecar run``'s options."""
    parser.add_argument(
        "--config",
        "-c",
        metavar="FILE",
        help="the car's TOML config (default: the built-in defaults; see 'racecar config default')",
    )


def load_or_report(path: str | None) -> Config | None:
    """Load ``path`` (or the defaults); print every error and return None on a bad file."""
    if path is None:
        return Config()
    try:
        return load_config(path)
    except ConfigError as exc:
        print(f"racecar: {exc.source}: {len(exc.errors)} config error(s)", file=sys.stderr)
        for err in exc.errors:
            print(f"  {err}", file=sys.stderr)
        return None


def run(args: argparse.Namespace) -> int:
    """Start the runtime and block until it stops."""
    cfg = load_or_report(args.config)
    if cfg is None:
        return 2
    import anyio

    from firmware_host.logs import configure_logging
    from firmware_host.runtime import Runtime

    configure_logging(args.log_level or cfg.logging.level, cfg.logging.format)
    runtime = Runtime(cfg)
    return anyio.run(runtime.run)
