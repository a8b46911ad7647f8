"""Scenario TOML schema: valid files load, every error names its key."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from firmware_host.scenarios.reach import unreachable_goal
from firmware_host.scenarios.runner import builtin_suites, run_scenario
from firmware_host.scenarios.schema import ScenarioError, load_scenario, parse_scenario
from firmware_host.scenarios.setup import (
    ScenarioSkipped,
    build_world,
    lidar_flaws,
    runtime_config,
)

MINIMAL: dict[str, Any] = {"name": "t", "world": {"builtin": "long_corridor"}}


def errors_of(raw: dict[str, Any]) -> list[str]:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(raw, "x.toml")
    return info.value.errors


def test_minimal_scenario_gets_defaults() -> None:
    sc = parse_scenario(MINIMAL, "x.toml")
    assert sc.run.duration == 30.0 and sc.run.trials == 1 and sc.goal is None
    assert not sc.reach_goal_expected
    assert sc.expect.collisions == 0 and sc.expect.false_stops == 0


def test_full_scenario_round_trip() -> None:
    raw = {
        "name": "sharp_left_1mps",
        "description": "d",
        "world": {"walls": [[0, -1, 10, -1], [0, 1, 10, 1]], "wall_height": 0.5},
        "start": {"x": 1, "y": 0, "yaw": 0.1},
        "goal": {"x": 9, "y": 0, "radius": 1.0},
        "run": {"timeout": 20, "trials": 2, "seed": 5},
        "follower": {"side": "left", "distance": 0.8, "speed": 3.0},
        "lidar": {"dropout": 0.1, "burst_packets": [2, 4]},
        "obstacles": [
            {"radius": 0.25, "path": [[0, 5, 0], [4, 5, 1]]},
            {"radius": 0.3, "x": 7, "y": 0, "oscillate": [0.5, 2.0, 90.0]},
        ],
        "expect": {"max_loss": 0.1, "must_stop": True},
        "config": {"follower": {"fit": "lsq"}},
    }
    sc = parse_scenario(raw, "x.toml")
    assert sc.reach_goal_expected and sc.run.trials == 2
    cfg = runtime_config(sc)
    assert (cfg.follower.side, cfg.follower.distance, cfg.follower.speed) == ("left", 0.8, 3.0)
    assert cfg.follower.fit == "lsq" and cfg.limits.max_speed >= 3.0
    assert cfg.lidar.scan_mode == "band"  # the runtime's default: what the car runs
    flaws = lidar_flaws(sc)
    assert flaws.dropout == 0.1 and flaws.burst_packets == (2, 4)
    world = build_world(sc)
    assert world.segments.shape == (2, 4) and len(world.obstacles) == 2
    assert world.obstacles[1].position(0.5)[1] == pytest.approx(0.5)  # the dance, along +y


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        ({**MINIMAL, "colour": "red"}, "colour: unknown key"),
        ({"world": {"builtin": "long_corridor"}}, "name: required"),
        ({**MINIMAL, "world": {}}, "world: give exactly one of"),
        ({**MINIMAL, "world": {"builtin": "atlantis"}}, "world.builtin"),
        ({**MINIMAL, "follower": {"side": "up"}}, "follower.side"),
        ({**MINIMAL, "follower": {"distance": -1.0}}, "follower.distance"),
        ({**MINIMAL, "run": {"trials": 0}}, "run.trials"),
        ({**MINIMAL, "run": {"timeuot": 3}}, "run.timeuot: unknown key"),
        ({**MINIMAL, "goal": {"x": 1.0}}, "goal.y: required"),
        ({**MINIMAL, "lidar": {"dropout": 2.0}}, "lidar.dropout"),
        (
            {
                **MINIMAL,
                "obstacles": [{"radius": 0.2, "x": 1, "y": 1}, {"radius": -1, "x": 1, "y": 1}],
            },
            "obstacles[1].radius",
        ),
        (
            {**MINIMAL, "obstacles": [{"radius": 0.2, "path": [[1, 0, 0], [0, 1, 1]]}]},
            "obstacles[0].path",
        ),
        ({**MINIMAL, "obstacles": [{"radius": 0.2}]}, "obstacles[0].x: required"),
        (
            {**MINIMAL, "obstacles": [{"radius": 0.2, "x": 0, "y": 0, "oscillate": [1, 0, 0]}]},
            "obstacles[0].oscillate",
        ),
        ({**MINIMAL, "expect": {"must_stop": "yes"}}, "expect.must_stop"),
        ({**MINIMAL, "expect": {"reach_goal": True}}, "expect.reach_goal"),
        ({**MINIMAL, "expect": {"min_moving": 1.5}}, "expect.min_moving"),
        ({**MINIMAL, "config": {"follower": {"fit": "cubic"}}}, "config.follower.fit"),
    ],
)
def test_errors_name_the_key(raw: dict[str, Any], key: str) -> None:
    assert any(key in e for e in errors_of(raw)), errors_of(raw)


def test_all_errors_reported_at_once() -> None:
    errs = errors_of({**MINIMAL, "follower": {"side": "up", "speed": -1}, "run": {"trials": 0}})
    assert len(errs) == 3


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("name = ")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "nope.toml")


def test_missing_map_skips_naming_the_file(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('name = "m"\n[world]\nmap = "no_such_map_xyz.yaml"\n')
    with pytest.raises(ScenarioSkipped, match=r"no_such_map_xyz\.yaml"):
        build_world(load_scenario(p))


def test_every_shipped_scenario_is_valid() -> None:
    suites = builtin_suites()
    assert {"seed", "quick", "building_31"} <= set(suites)
    names = []
    for files in suites.values():
        for f in files:
            sc = load_scenario(f)  # raises on any invalid file
            runtime_config(sc)
            names.append(sc.name)
    seed = {load_scenario(f).name for f in suites["seed"]}
    assert len([n for n in seed if n.split("_")[0] in ("short", "long", "sharp", "shallow")]) == 48
    assert {
        "person_standing",
        "person_dancing",
        "person_walking_in",
        "wall_head_on",
        "water_bottle",
    } <= seed
    assert len(set(names)) == len(names) - len(suites["quick"])  # quick reuses seed names


def test_every_shipped_goal_is_reachable_from_its_start() -> None:
    checked = 0
    for files in builtin_suites().values():
        for f in files:
            sc = load_scenario(f)
            try:
                world = build_world(sc)
            except ScenarioSkipped:
                continue  # the building_31 map is not in a fresh clone
            assert unreachable_goal(sc, world) is None, sc.name
            checked += sc.goal is not None
    assert checked > 100


def test_a_goal_behind_a_wall_is_an_error_naming_the_goal(tmp_path: Path) -> None:
    # hallway_loop's top corridor runs between y = 10.9 (the loop's inside) and 13.1.
    raw: dict[str, Any] = {
        "name": "behind",
        "world": {"builtin": "hallway_loop"},
        "start": {"x": 23.0, "y": 2.2},
        "goal": {"x": 22.0, "y": 10.4, "radius": 1.0},  # inside the loop, behind its wall
    }
    sc = parse_scenario(raw, "x.toml")
    why = unreachable_goal(sc, build_world(sc))
    assert why is not None and why.startswith("goal:") and "(22, 10.4)" in why
    with pytest.raises(ScenarioError, match="goal: its centre"):
        run_scenario(sc, mode="lockstep", out=tmp_path)
    raw["goal"]["y"] = 11.4  # 0.5 m off that wall, in the corridor
    sc = parse_scenario(raw, "x.toml")
    assert unreachable_goal(sc, build_world(sc)) is None
