"""Run the scenario suites: the report's test campaign as one command.

  racecar scenarios list
  racecar scenarios run quick                      the CI subset, lockstep
  racecar scenarios run seed --trials 3 --out runs/seed
  racecar scenarios run my_test.toml --mode hil
  racecar scenarios run seed --set follower.fit=lsq

SUITE is a shipped suite (see 'list'), FILES are scenario .toml files or directories
of them. Outputs in --out: summary.json, report.md, plots/*.png and
runs/<scenario>/<trial>/truth.csv. Exit code: 0 when every scenario passes its
[expect], 1 when any fails, 2 for bad usage or an invalid scenario.
The schema and the outputs are documented in docs/scenarios.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``racecar scenarios``' subcommands."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.add_parser("list", help="list the shipped suites and their scenarios")
    run = sub.add_parser("run", help="run suites and scenario files")
    run.add_argument("targets", nargs="+", metavar="SUITE|FILE", help="suites, files, directories")
    run.add_argument("--mode", choices=("lockstep", "hil"), default="lockstep")
    run.add_argument("--trials", type=int, help="trials per scenario (default: each file's)")
    run.add_argument(
        "--out", metavar="DIR", help="output directory (default runs/scenarios-<time>)"
    )
    run.add_argument(
        "--config", metavar="FILE", help="base runtime config (default: the shipped sim config)"
    )
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a runtime config key for every scenario (TOML value), repeatable",
    )
    run.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def parse_sets(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["follower.fit=lsq", "follower.kp=3"]`` -> ``{"follower": {"fit": "lsq", "kp": 3}}``."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        import tomli as tomllib

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name:
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()  # a bare word: a string
        out.setdefault(section, {})[name] = value
    return out


def _list() -> int:
    from firmware_host.scenarios.runner import builtin_suites
    from firmware_host.scenarios.schema import ScenarioError, load_scenario

    for suite, files in builtin_suites().items():
        print(f"{suite} ({len(files)} scenarios)")
        for f in files:
            try:
                sc = load_scenario(f)
                print(f"  {sc.name:36s} {sc.description}")
            except ScenarioError as exc:
                print(f"  {f.name}: INVALID: {exc}")
    return 0


def run(args: argparse.Namespace) -> int:
    """``racecar scenarios list|run``."""
    if args.action == "list":
        return _list()
    if args.action != "run":
        print("racecar scenarios: give an action: list or run (see --help)", file=sys.stderr)
        return 2
    from firmware_host.config import ConfigError, default_sim_config, load_config
    from firmware_host.scenarios.schema import ScenarioError

    try:
        if args.trials is not None and args.trials < 1:
            raise ValueError("--trials must be at least 1")
        overrides = parse_sets(args.set)
        base = load_config(args.config) if args.config else default_sim_config()
        from firmware_host.config import replace

        replace(base, **overrides)  # validate --set once, with the key's name in the error
        from firmware_host.scenarios.runner import resolve_targets

        files = resolve_targets(args.targets)
    except (ValueError, ConfigError, ScenarioError) as exc:
        print(f"racecar scenarios: {exc}", file=sys.stderr)
        return 2
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    out = Path(args.out or f"runs/scenarios-{stamp}")
    out.mkdir(parents=True, exist_ok=True)
    from firmware_host.logs import logging_to
    from firmware_host.scenarios.report import ReportError, write_outputs
    from firmware_host.scenarios.runner import run_scenarios

    print(f"racecar scenarios: {len(files)} scenarios, mode {args.mode}, output in {out}")
    # The runtime's and the simulator's logs go to a file; the terminal shows progress.
    with logging_to(out / "scenarios.jsonl", args.log_level or "info"):
        try:
            results = run_scenarios(
                files,
                mode=args.mode,
                out=out,
                trials=args.trials,
                base=base,
                overrides=overrides,
                stream=sys.stdout,
            )
        except (ScenarioError, ConfigError) as exc:
            print(f"racecar scenarios: {exc}", file=sys.stderr)
            return 2
    try:
        doc = write_outputs(
            results,
            out,
            mode=args.mode,
            trials=args.trials,
            overrides=overrides,
            plots=not args.no_plots,
        )
    except ReportError as exc:
        print(f"racecar scenarios: {exc}", file=sys.stderr)
        doc = write_outputs(
            results, out, mode=args.mode, trials=args.trials, overrides=overrides, plots=False
        )
    ran = [e for e in doc["scenarios"] if not e["skipped"]]
    failed = [e["name"] for e in ran if not e["passed"]]
    skipped = [e["name"] for e in doc["scenarios"] if e["skipped"]]
    print(
        f"{len(ran) - len(failed)}/{len(ran)} passed"
        + (f", {len(skipped)} skipped" if skipped else "")
        + f"; report: {out / 'report.md'}, summary: {out / 'summary.json'}"
    )
    if failed:
        print("failed: " + ", ".join(failed))
    return 1 if failed else 0
