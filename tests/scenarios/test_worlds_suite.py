"""The worlds suite drives every built-in world on both sides as ``racecar sim`` would
(its lockstep run is the proof that none ends in a dead end), and every built-in world is
closed round its start."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.raycast import RayCaster
from drivers.sim.world import builtin_worlds, load_world
from firmware_host.scenarios.runner import builtin_suites
from firmware_host.scenarios.schema import load_scenario


def test_every_built_in_world_and_side_has_a_case_at_racecar_sims_defaults() -> None:
    seen = set()
    for path in builtin_suites()["worlds"]:
        sc = load_scenario(path)
        # racecar sim's run: the world's start, the shipped config's speed and distance,
        # no goal (it drives for the duration), the dead-man from 0.5 s, sensor seed 1.
        assert sc.start is None and sc.goal is None
        assert sc.follower.speed is None and sc.follower.distance is None
        assert sc.run.duration == 600.0 and sc.run.enable_at == 0.5 and sc.run.seed == 1
        assert sc.lidar == {} and sc.obstacles == () and sc.config == {}
        assert sc.expect.collisions == 0 and sc.expect.min_moving == 0.95
        # No more stops than min_moving allows at a second each.
        assert sc.expect.false_stops <= (1.0 - 0.95) * sc.run.duration
        assert sc.world.builtin is not None
        seen.add((sc.world.builtin, sc.follower.side))
    assert seen == {(w, s) for w in builtin_worlds() for s in ("left", "right")}


@pytest.mark.parametrize("name", sorted(builtin_worlds()))
def test_every_built_in_world_is_closed_round_its_start(name: str) -> None:
    world = load_world(name)
    caster = RayCaster(world)
    s = world.start
    # Level rays all round from the start hit a wall (a closed world, none far off), and
    # nothing is within 0.4 m (room for the car).
    r = caster.cast((s.x, s.y, 0.15), np.linspace(-math.pi, math.pi, 721), 0.0)
    assert np.all(np.isfinite(r)) and r.max() < 60.0
    assert r.min() > 0.4
