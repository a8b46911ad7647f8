"""The safety suite's stop cases are what ``firmware_host.scenarios.stops`` generates, and
each speed's case meets its obstacle within the run."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_host.scenarios import stops
from firmware_host.scenarios.runner import builtin_suites
from firmware_host.scenarios.schema import load_scenario


def test_the_committed_cases_are_the_generated_ones() -> None:
    generated = dict(stops.cases())
    shipped = {p.name: p for p in builtin_suites()["safety"] if p.name.startswith(stops.PREFIX)}
    assert set(shipped) == set(generated)
    assert len(generated) == len(stops.CASES) * len(stops.SPEEDS)
    for name, path in shipped.items():
        assert Path(path).read_text() == generated[name], name


def test_every_speed_reaches_the_obstacle_and_the_walker_steps_in_ahead_of_the_car() -> None:
    walkers = 0
    for path in builtin_suites()["safety"]:
        if not path.name.startswith(stops.PREFIX):
            continue
        sc = load_scenario(path)
        speed = sc.follower.speed
        assert speed in stops.SPEEDS and sc.expect.must_stop and sc.expect.collisions == 0
        # At the set speed from the start, the car covers the ground to the obstacle with
        # the wait to spare.
        case = next(c for c in stops.CASES if path.name.startswith(f"{stops.PREFIX}{c.name}_v"))
        assert sc.run.duration * speed >= case.ground + stops.WAIT * speed - 1e-9
        for o in sc.obstacles:
            if len(o.path) > 1:
                t_in, x_in, _ = o.path[-1]
                # Where the car would be when the walker stands in its lane: short of it.
                ahead = x_in - (sc.start.x if sc.start else 0.0)
                car = speed * (t_in - stops.ENABLE_AT)
                assert car == pytest.approx(stops.WALK_DONE_AT)
                assert car < ahead - 1.0
                walkers += 1
    assert walkers == len(stops.SPEEDS)
