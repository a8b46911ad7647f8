"""Scenario files: TOML in, a validated :class:`Scenario` out.

Every key is checked; an error names the dotted key (``obstacles[1].radius``), what
was found and what is allowed, and every error in a file is reported at once
(:class:`ScenarioError`), as ``firmware_host.config`` does for the runtime's config.

The schema (all lengths m, times s, angles rad unless the key says ``_deg``)::

    name = "sharp_left_1mps"          # required; [A-Za-z0-9_.-]+, used for directories
    description = "..."               # optional
    [world]                           # exactly one of map / builtin / walls
    map = "maps/building_31.yaml"     # map_server YAML or world TOML, relative to this file
                                      # (also searched in the working directory,
                                      # ../shared/data/maps and $RACECAR_MAP_PATH)
    builtin = "hallway_loop"          # a world shipped with the package
    walls = [[x0, y0, x1, y1], ...]   # line segments
    wall_height = 0.6                 # optional, with builtin/walls/map
    [start]                           # the robot origin's start pose (default: the world's)
    x = 0.0
    y = 0.0
    yaw = 0.0
    [goal]                            # optional; without it the run lasts run.duration
    x = 5.0
    y = -5.0
    radius = 1.0                      # default 0.5
    [run]
    timeout = 60.0                    # with a goal: not reaching it by then fails
    duration = 30.0                   # without a goal: how long the run lasts
    trials = 1                        # trials (seeds seed, seed+1, ...); --trials overrides
    seed = 1                          # seed of the first trial's sensor flaws
    settle = 2.0                      # s after autonomy starts before oscillation is measured
    enable_at = 0.5                   # s: the (simulated) autonomy dead-man is pressed
    [follower]                        # the runtime's follower set points
    side = "right"                    # "left" | "right"
    distance = 1.0
    speed = 1.0
    [lidar]                           # drivers.sim.lidar_model.LidarFlaws overrides
    rpm = 600                         # the sensor's rotation, 300..1200 (600: 10 Hz scans)
    dropout = 0.2                     # also min_range, max_range, noise_sigma, jitter,
                                      # burst_probability, burst_packets = [lo, hi],
                                      # loss_probability; ideal = true starts from no flaws
    [[obstacles]]                     # vertical cylinders (drivers.sim.obstacles)
    radius = 0.25                     # required
    height = 1.7                      # default 1.7
    path = [[0.0, 3.0, -5.0], [4.0, 3.0, -3.0]]  # [t, x, y] waypoints; one entry = static
    # x = 3.0, y = -5.0               # a static obstacle (instead of path)
    oscillate = [0.5, 2.0, 90.0]      # dancing: [amplitude m, period s, axis deg]
    phase_deg = 0.0                   # phase of the oscillation
    name = "person"                   # id in obstacles.csv
    [expect]                          # pass/fail; every key optional
    max_loss = 0.10                   # loss_m <= max_loss
    max_error = 0.5                   # max_error_m <= max_error
    collisions = 0                    # collisions <= this (default 0)
    must_stop = false                 # true: the car must come to rest (no collision)
    false_stops = 0                   # false_stops <= this (default 0)
    max_stops = 0                     # stops <= this (no limit by default)
    reach_goal = true                 # default: true when there is a [goal]
    max_reaction_time = 0.3           # reaction_time_s <= this
    max_stuck = 0.0                   # stuck_s <= this (standing with a free path)
    min_moving = 0.95                 # moving_fraction >= this (moving after the start)
    [config]                          # runtime config overrides, validated like a config
    follower = { fit = "lsq" }        # file: [config.SECTION] KEY = VALUE
"""

from __future__ import annotations

import itertools
import math
import os
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 (JetPack 6)
    import tomli as tomllib

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


class ScenarioError(Exception):
    """A scenario file that cannot be used; ``errors`` lists every problem found."""

    def __init__(self, errors: list[str], source: str = "scenario") -> None:
        self.errors = list(errors)
        self.source = source
        super().__init__(f"{source}: " + "; ".join(self.errors))


@dataclass(frozen=True)
class WorldSpec:
    """Where the world comes from: exactly one of ``map``, ``builtin``, ``walls``."""

    map: str | None = None
    builtin: str | None = None
    walls: tuple[tuple[float, float, float, float], ...] = ()
    wall_height: float | None = None


@dataclass(frozen=True)
class PoseSpec:
    """A planar pose (m, m, rad)."""

    x: float
    y: float
    yaw: float = 0.0


@dataclass(frozen=True)
class GoalSpec:
    """The goal circle."""

    x: float
    y: float
    radius: float = 0.5


@dataclass(frozen=True)
class RunSpec:
    """``[run]``."""

    timeout: float = 60.0
    duration: float = 30.0
    trials: int = 1
    seed: int = 1
    settle: float = 2.0
    enable_at: float = 0.5


@dataclass(frozen=True)
class FollowerSpec:
    """``[follower]``: the set points (None keeps the runtime config's)."""

    side: str | None = None
    distance: float | None = None
    speed: float | None = None


@dataclass(frozen=True)
class ObstacleSpec:
    """One ``[[obstacles]]`` entry."""

    radius: float
    height: float = 1.7
    path: tuple[tuple[float, float, float], ...] = ()
    oscillate: tuple[float, float, float] | None = None  # amplitude m, period s, axis deg
    phase_deg: float = 0.0
    name: str = ""


@dataclass(frozen=True)
class ExpectSpec:
    """``[expect]``: the pass criteria."""

    max_loss: float | None = None
    max_error: float | None = None
    collisions: int = 0
    must_stop: bool = False
    false_stops: int = 0
    max_stops: int | None = None
    reach_goal: bool | None = None
    max_reaction_time: float | None = None
    max_stuck: float | None = None
    min_moving: float | None = None


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; ``source`` is the file it came from (for relative paths)."""

    name: str
    world: WorldSpec
    description: str = ""
    start: PoseSpec | None = None
    goal: GoalSpec | None = None
    run: RunSpec = field(default_factory=RunSpec)
    follower: FollowerSpec = field(default_factory=FollowerSpec)
    lidar: Mapping[str, Any] = field(default_factory=dict)
    obstacles: tuple[ObstacleSpec, ...] = ()
    expect: ExpectSpec = field(default_factory=ExpectSpec)
    config: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    source: str = ""

    @property
    def base_dir(self) -> Path:
        """The directory relative paths in the file are resolved against."""
        return Path(self.source).parent if self.source else Path.cwd()

    @property
    def reach_goal_expected(self) -> bool:
        """Whether reaching the goal is part of passing."""
        if self.expect.reach_goal is not None:
            return self.expect.reach_goal
        return self.goal is not None

    def map_candidates(self) -> list[Path]:
        """Where ``world.map`` is looked for, in order."""
        if self.world.map is None:
            return []
        p = Path(self.world.map)
        if p.is_absolute():
            return [p]
        dirs = [self.base_dir, Path.cwd(), Path.cwd().parent / "shared" / "data" / "maps"]
        dirs += [Path(d) for d in os.environ.get("RACECAR_MAP_PATH", "").split(os.pathsep) if d]
        out: list[Path] = []
        for d in dirs:
            for cand in (d / p, d / p.name):
                if cand not in out:
                    out.append(cand)
        return out

    def resolve_map(self) -> Path | None:
        """The map file, or None when it is in none of :meth:`map_candidates`."""
        for cand in self.map_candidates():
            if cand.is_file():
                return cand
        return None


# --------------------------------------------------------------------------- checking


class _Checker:
    """Collects errors while pulling typed values out of a parsed TOML table."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def table(self, raw: Any, key: str, known: set[str]) -> Mapping[str, Any]:
        if raw is None:
            return {}
        if not isinstance(raw, Mapping):
            self.errors.append(f"{key}: expected a table [{key}], got {raw!r}")
            return {}
        for k in raw:
            if k not in known:
                self.errors.append(
                    f"{key}.{k}: unknown key; known keys in [{key}] are: {', '.join(sorted(known))}"
                )
        return raw

    def number(
        self,
        t: Mapping[str, Any],
        key: str,
        path: str,
        default: float | None = None,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        required: bool = False,
    ) -> float | None:
        if key not in t:
            if required:
                self.errors.append(f"{path}.{key}: required (a number)")
            return default
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.errors.append(f"{path}.{key}: expected a number, got {v!r}")
            return default
        v = float(v)
        if not math.isfinite(v):
            self.errors.append(f"{path}.{key}: must be finite, got {v!r}")
            return default
        bad_lo = lo is not None and (v <= lo if lo_open else v < lo)
        bad_hi = hi is not None and v > hi
        if bad_lo or bad_hi:
            rng = []
            if lo is not None:
                rng.append(f"{'>' if lo_open else '>='} {lo:g}")
            if hi is not None:
                rng.append(f"<= {hi:g}")
            self.errors.append(f"{path}.{key}: {v!r} is out of range; allowed {' and '.join(rng)}")
            return default
        return v

    def integer(
        self,
        t: Mapping[str, Any],
        key: str,
        path: str,
        default: int | None,
        *,
        lo: int | None = None,
        hi: int | None = None,
    ) -> int | None:
        if key not in t:
            return default
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, int):
            self.errors.append(f"{path}.{key}: expected an integer, got {v!r}")
            return default
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = " and ".join(
                s
                for s in (
                    f">= {lo}" if lo is not None else "",
                    f"<= {hi}" if hi is not None else "",
                )
                if s
            )
            self.errors.append(f"{path}.{key}: {v!r} is out of range; allowed {rng}")
            return default
        return v

    def string(
        self,
        t: Mapping[str, Any],
        key: str,
        path: str,
        default: str | None = None,
        *,
        choices: tuple[str, ...] | None = None,
    ) -> str | None:
        if key not in t:
            return default
        v = t[key]
        if not isinstance(v, str):
            self.errors.append(f"{path}.{key}: expected a string, got {v!r}")
            return default
        if choices is not None and v not in choices:
            allowed = ", ".join(repr(c) for c in choices)
            self.errors.append(f"{path}.{key}: {v!r} is not allowed; choose one of {allowed}")
            return default
        return v

    def boolean(
        self, t: Mapping[str, Any], key: str, path: str, default: bool | None
    ) -> bool | None:
        if key not in t:
            return default
        v = t[key]
        if not isinstance(v, bool):
            self.errors.append(f"{path}.{key}: expected true or false, got {v!r}")
            return default
        return v

    def rows(self, v: Any, width: int, path: str) -> list[tuple[float, ...]]:
        if not isinstance(v, list) or not v:
            self.errors.append(f"{path}: expected a non-empty list of [{width} numbers], got {v!r}")
            return []
        out: list[tuple[float, ...]] = []
        for i, row in enumerate(v):
            ok = (
                isinstance(row, list)
                and len(row) == width
                and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                    for x in row
                )
            )
            if not ok:
                self.errors.append(f"{path}[{i}]: expected {width} finite numbers, got {row!r}")
                continue
            out.append(tuple(float(x) for x in row))
        return out


_TOP_KEYS = {
    "name",
    "description",
    "world",
    "start",
    "goal",
    "run",
    "follower",
    "lidar",
    "obstacles",
    "expect",
    "config",
}
_LIDAR_FLOAT_KEYS = {
    "min_range": (0.0, 10.0),
    "max_range": (0.5, 200.0),
    "dropout": (0.0, 1.0),
    "noise_sigma": (0.0, 1.0),
    "jitter": (0.0, 0.1),
    "burst_probability": (0.0, 1.0),
    "loss_probability": (0.0, 1.0),
}


def _world(c: _Checker, raw: Any) -> WorldSpec:
    if raw is None:
        c.errors.append("world: required; give [world] with one of map, builtin or walls")
        return WorldSpec()
    t = c.table(raw, "world", {"map", "builtin", "walls", "wall_height"})
    given = [k for k in ("map", "builtin", "walls") if k in t]
    if len(given) != 1:
        c.errors.append(
            f"world: give exactly one of map, builtin or walls (got {', '.join(given) or 'none'})"
        )
    height = c.number(t, "wall_height", "world", None, lo=0.0, lo_open=True)
    walls = c.rows(t["walls"], 4, "world.walls") if "walls" in t else []
    builtin = c.string(t, "builtin", "world")
    if builtin is not None:
        from drivers.sim.world import builtin_worlds

        names = builtin_worlds()
        if builtin not in names:
            c.errors.append(
                f"world.builtin: {builtin!r} is not a built-in world; choose one of "
                + ", ".join(repr(n) for n in names)
            )
    return WorldSpec(
        map=c.string(t, "map", "world"),
        builtin=builtin,
        walls=tuple((r[0], r[1], r[2], r[3]) for r in walls),
        wall_height=height,
    )


def _obstacle(c: _Checker, raw: Any, where: str) -> ObstacleSpec | None:
    if not isinstance(raw, Mapping):
        c.errors.append(f"{where}: expected a table, got {raw!r}")
        return None
    known = {"radius", "height", "path", "x", "y", "oscillate", "phase_deg", "name"}
    for k in raw:
        if k not in known:
            c.errors.append(
                f"{where}.{k}: unknown key; known keys in [[obstacles]] are: {', '.join(sorted(known))}"
            )
    n_err = len(c.errors)
    radius = c.number(raw, "radius", where, None, lo=0.0, lo_open=True, required=True)
    height = c.number(raw, "height", where, 1.7, lo=0.0, lo_open=True)
    path: list[tuple[float, ...]] = []
    if "path" in raw:
        if "x" in raw or "y" in raw:
            c.errors.append(f"{where}: give either path or x and y, not both")
        path = c.rows(raw["path"], 3, f"{where}.path")
        ts = [p[0] for p in path]
        if any(b <= a for a, b in itertools.pairwise(ts)):
            c.errors.append(f"{where}.path: the times (first column) must be strictly increasing")
    else:
        x = c.number(raw, "x", where, None, required=True)
        y = c.number(raw, "y", where, None, required=True)
        if x is not None and y is not None:
            path = [(0.0, x, y)]
    osc: tuple[float, float, float] | None = None
    if "oscillate" in raw:
        rows = c.rows([raw["oscillate"]], 3, f"{where}.oscillate")
        if rows:
            a, period, axis = rows[0]
            if a < 0.0:
                c.errors.append(f"{where}.oscillate: amplitude must be >= 0 m, got {a!r}")
            if period <= 0.0:
                c.errors.append(f"{where}.oscillate: period must be > 0 s, got {period!r}")
            osc = (a, period, axis)
    phase = c.number(raw, "phase_deg", where, 0.0)
    name = c.string(raw, "name", where, "")
    if len(c.errors) > n_err or radius is None:
        return None
    return ObstacleSpec(
        radius=radius,
        height=height if height is not None else 1.7,
        path=tuple((p[0], p[1], p[2]) for p in path),
        oscillate=osc,
        phase_deg=phase or 0.0,
        name=name or "",
    )


def parse_scenario(raw: Mapping[str, Any], source: str = "scenario") -> Scenario:
    """Validate a parsed scenario table; raise :class:`ScenarioError` listing every problem."""
    c = _Checker()
    for k in raw:
        if k not in _TOP_KEYS:
            c.errors.append(
                f"{k}: unknown key; known top-level keys are: {', '.join(sorted(_TOP_KEYS))}"
            )
    name = c.string(raw, "name", "scenario") if "name" in raw else None
    if name is None:
        if "name" not in raw:
            c.errors.append("name: required (a string)")
    elif not _NAME_RE.match(name):
        c.errors.append(f"name: {name!r} may only contain letters, digits, '_', '.' and '-'")
    description = c.string(raw, "description", "scenario", "") or ""
    world = _world(c, raw.get("world"))

    start: PoseSpec | None = None
    if "start" in raw:
        t = c.table(raw["start"], "start", {"x", "y", "yaw"})
        x = c.number(t, "x", "start", None, required=True)
        y = c.number(t, "y", "start", None, required=True)
        yaw = c.number(t, "yaw", "start", 0.0)
        if x is not None and y is not None:
            start = PoseSpec(x, y, yaw or 0.0)
    goal: GoalSpec | None = None
    if "goal" in raw:
        t = c.table(raw["goal"], "goal", {"x", "y", "radius"})
        x = c.number(t, "x", "goal", None, required=True)
        y = c.number(t, "y", "goal", None, required=True)
        r = c.number(t, "radius", "goal", 0.5, lo=0.0, lo_open=True)
        if x is not None and y is not None:
            goal = GoalSpec(x, y, r if r is not None else 0.5)

    t = c.table(
        raw.get("run"), "run", {"timeout", "duration", "trials", "seed", "settle", "enable_at"}
    )
    d = RunSpec()
    run = RunSpec(
        timeout=c.number(t, "timeout", "run", d.timeout, lo=0.0, lo_open=True) or d.timeout,
        duration=c.number(t, "duration", "run", d.duration, lo=0.0, lo_open=True) or d.duration,
        trials=c.integer(t, "trials", "run", d.trials, lo=1, hi=1000) or d.trials,
        seed=c.integer(t, "seed", "run", d.seed, lo=0) or 0,
        settle=c.number(t, "settle", "run", d.settle, lo=0.0) or 0.0,
        enable_at=c.number(t, "enable_at", "run", d.enable_at, lo=0.0, hi=60.0) or 0.0,
    )

    t = c.table(raw.get("follower"), "follower", {"side", "distance", "speed"})
    follower = FollowerSpec(
        side=c.string(t, "side", "follower", None, choices=("left", "right")),
        distance=c.number(t, "distance", "follower", None, lo=0.1, hi=5.0),
        speed=c.number(t, "speed", "follower", None, lo=0.0, hi=10.0),
    )

    t = c.table(raw.get("lidar"), "lidar", {*_LIDAR_FLOAT_KEYS, "burst_packets", "ideal", "rpm"})
    lidar: dict[str, Any] = {}
    # The VLP-16 turns at 300-1200 RPM: 600 is a 10 Hz scan (the default), 1200 20 Hz.
    rpm = c.number(t, "rpm", "lidar", None, lo=300.0, hi=1200.0)
    if rpm is not None:
        lidar["rpm"] = rpm
    for k, (lo, hi) in _LIDAR_FLOAT_KEYS.items():
        v = c.number(t, k, "lidar", None, lo=lo, hi=hi)
        if v is not None:
            lidar[k] = v
    if "burst_packets" in t:
        bp = t["burst_packets"]
        if (
            isinstance(bp, list)
            and len(bp) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in bp)
            and 1 <= bp[0] <= bp[1]
        ):
            lidar["burst_packets"] = (bp[0], bp[1])
        else:
            c.errors.append(
                f"lidar.burst_packets: expected [min, max] integers, 1 <= min <= max, got {bp!r}"
            )
    ideal = c.boolean(t, "ideal", "lidar", None)
    if ideal is not None:
        lidar["ideal"] = ideal
    if "min_range" in lidar and "max_range" in lidar and lidar["max_range"] <= lidar["min_range"]:
        c.errors.append("lidar.max_range: must exceed lidar.min_range")

    obstacles: list[ObstacleSpec] = []
    raw_obs = raw.get("obstacles", [])
    if not isinstance(raw_obs, list):
        c.errors.append(f"obstacles: expected an array of tables [[obstacles]], got {raw_obs!r}")
        raw_obs = []
    for i, o in enumerate(raw_obs):
        ob = _obstacle(c, o, f"obstacles[{i}]")
        if ob is not None:
            obstacles.append(ob)

    t = c.table(
        raw.get("expect"),
        "expect",
        {
            "max_loss",
            "max_error",
            "collisions",
            "must_stop",
            "false_stops",
            "max_stops",
            "reach_goal",
            "max_reaction_time",
            "max_stuck",
            "min_moving",
        },
    )
    expect = ExpectSpec(
        max_loss=c.number(t, "max_loss", "expect", None, lo=0.0),
        max_error=c.number(t, "max_error", "expect", None, lo=0.0),
        collisions=c.integer(t, "collisions", "expect", 0, lo=0) or 0,
        must_stop=bool(c.boolean(t, "must_stop", "expect", False)),
        false_stops=c.integer(t, "false_stops", "expect", 0, lo=0) or 0,
        max_stops=c.integer(t, "max_stops", "expect", None, lo=0),
        reach_goal=c.boolean(t, "reach_goal", "expect", None),
        max_reaction_time=c.number(t, "max_reaction_time", "expect", None),
        max_stuck=c.number(t, "max_stuck", "expect", None, lo=0.0),
        min_moving=c.number(t, "min_moving", "expect", None, lo=0.0, hi=1.0),
    )
    if expect.reach_goal and goal is None:
        c.errors.append("expect.reach_goal: true needs a [goal]")

    config: dict[str, dict[str, Any]] = {}
    if "config" in raw:
        ct = raw["config"]
        if not isinstance(ct, Mapping) or not all(isinstance(v, Mapping) for v in ct.values()):
            c.errors.append(f"config: expected [config.SECTION] tables, got {ct!r}")
        else:
            config = {k: dict(v) for k, v in ct.items()}
            c.errors.extend(_check_config(config))

    if c.errors:
        raise ScenarioError(c.errors, source)
    assert name is not None
    return Scenario(
        name=name,
        description=description,
        world=world,
        start=start,
        goal=goal,
        run=run,
        follower=follower,
        lidar=lidar,
        obstacles=tuple(obstacles),
        expect=expect,
        config=config,
        source=source,
    )


def _check_config(config: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The ``[config]`` overrides, validated by the runtime config's own rules."""
    from firmware_host.config import ConfigError, default_sim_config, replace

    try:
        replace(default_sim_config(), **config)
    except ConfigError as exc:
        return [f"config.{e}" for e in exc.errors]
    return []


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate one scenario file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError([f"cannot read {p}: {exc.strerror or exc}"], str(p)) from exc
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([f"not valid TOML: {exc}"], str(p)) from exc
    return parse_scenario(raw, str(p))
