"""Print the documented default config, or check a config file.

racecar config default          the documented defaults, as TOML
racecar config default --sim    the config shipped for the simulated car
racecar config check FILE       the effective config, or every error (exit 2)
"""

from __future__ import annotations

import argparse
import sys

from firmware_host.config import Config, ConfigError, default_sim_config, load_config, to_toml


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``racecar config`` and its actions."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    d = actions.add_parser("default", help="print the documented default config")
    d.add_argument("--sim", action="store_true", help="print the simulated car's shipped config")
    c = actions.add_parser("check", help="validate FILE and print the effective config")
    c.add_argument("file", metavar="FILE", help="a racecar TOML config file")


def run(args: argparse.Namespace) -> int:
    """Carry out ``racecar config ACTION``."""
    if args.action == "default":
        cfg = default_sim_config() if args.sim else Config()
        sys.stdout.write(to_toml(cfg, documented=True))
        return 0
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(f"{exc.source}: {len(exc.errors)} error(s)", file=sys.stderr)
        for err in exc.errors:
            print(f"  {err}", file=sys.stderr)
        return 2
    sys.stdout.write(to_toml(cfg))
    return 0
