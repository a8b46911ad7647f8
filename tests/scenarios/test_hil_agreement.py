"""HIL mode (real runtime, simulated car, real transports, real time) and its agreement
with lockstep on two short scenarios.

Tolerances (stated): collisions equal; in the safety scenario both come to rest short of
the person. When the HIL run kept up with the sensor (safety's watchdog never stopped it
for stale data, ``stale_scan``): loss_m within 0.05 m; a car that reached the goal in one
mode reached it in the other, with time_to_goal_s within 1.0 s (when it never stopped:
a stop for a lost packet in the cone holds the car for a hold time); the final clearance to
the person within 0.25 m. A stale-data stop is the right reaction of a real-time runtime
that a loaded machine starves, and lockstep cannot make one: the car then stops and
starts again, so its path, its speed at the person and its times are another run's, and
only the safety outcomes compare. Lockstep and HIL differ by design in the sensor's
random streams, in timing (the runtime's real scan-to-command latency, the machine's
jitter) and in the documented lockstep shortcuts.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_host.scenarios.runner import builtin_suites, run_scenario
from firmware_host.scenarios.schema import load_scenario

pytestmark = [pytest.mark.hil, pytest.mark.slow]


def quick(name: str) -> Path:
    return next(f for f in builtin_suites()["quick"] if f.stem == name)


def standing_short(tmp: Path) -> Path:
    """person_standing cut to 9 s: the person 5 m ahead."""
    text = quick("person_standing").read_text()
    text = text.replace("duration = 15.0", "duration = 9.0").replace("x = 8.0", "x = 5.0")
    p = tmp / "person_standing_short.toml"
    p.write_text(text)
    return p


def test_one_hil_scenario(tmp_path: Path) -> None:
    sc = load_scenario(quick("short_right_v1_d1"))
    res = run_scenario(sc, mode="hil", out=tmp_path, trials=1)
    t = res.per_trial[0]
    # Not res.passed: a loaded machine can make the real-time run stop for a stale scan.
    assert t["reached_goal"] and t["collisions"] == 0, t["failures"]
    assert t["loss_m"] is not None and t["loss_m"] <= sc.expect.max_loss
    assert (tmp_path / "runs" / sc.name / "0" / "truth.csv").exists()


def test_lockstep_and_hil_agree(tmp_path: Path) -> None:
    for path in (quick("short_right_v1_d1"), standing_short(tmp_path)):
        sc = load_scenario(path)
        lock = run_scenario(sc, mode="lockstep", out=tmp_path / "lock", trials=1)
        hil = run_scenario(sc, mode="hil", out=tmp_path / "hil", trials=1)
        a, b = lock.per_trial[0], hil.per_trial[0]
        assert a["stale_stops"] is None and b["stale_stops"] is not None
        # The safety outcomes, however loaded the machine.
        assert a["collisions"] == b["collisions"]
        if sc.expect.must_stop:
            assert a["stops"] >= 1 and b["stops"] >= 1
            assert a["collisions"] == b["collisions"] == 0
        if b["stale_stops"]:
            print(f"{sc.name}: HIL stopped {b['stale_stops']} times for stale data; paths differ")
            continue
        # The same run in both modes: the path, the goal and where the car stopped.
        assert a["loss_m"] == pytest.approx(b["loss_m"], abs=0.05)
        assert a["reached_goal"] == b["reached_goal"]
        if a["reached_goal"] and b["stops"] == 0:  # (a stop for a lost packet holds it)
            assert a["time_to_goal_s"] == pytest.approx(b["time_to_goal_s"], abs=1.0)
        if sc.expect.must_stop:
            ca = a["stop_events"][-1]["clearance_m"]
            cb = b["stop_events"][-1]["clearance_m"]
            assert ca == pytest.approx(cb, abs=0.25)
