"""HIL mode (real runtime, simulated car, real transports, real time) and its agreement
with lockstep on two short scenarios.

Tolerances (stated): loss_m within 0.05 m; collisions equal; a car that reached the goal
in one mode reached it in the other, with time_to_goal_s within 1.0 s (compared only when
the HIL run had no stop: on a loaded machine the real-time runtime can miss a scan for
stale_age and safety then stops it, correctly, for about a second); in the safety
scenario both come to rest short of the person, the final clearance within 0.25 m.
Lockstep and HIL differ by design in the sensor's random streams, in timing (the
runtime's real scan-to-command latency, the machine's jitter) and in the documented
lockstep shortcuts.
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
        assert a["loss_m"] == pytest.approx(b["loss_m"], abs=0.05)
        assert a["collisions"] == b["collisions"]
        assert a["reached_goal"] == b["reached_goal"]
        if a["reached_goal"] and b["stops"] == 0:
            assert a["time_to_goal_s"] == pytest.approx(b["time_to_goal_s"], abs=1.0)
        if sc.expect.must_stop:
            assert a["stops"] >= 1 and b["stops"] >= 1
            assert a["collisions"] == b["collisions"] == 0
            ca = a["stop_events"][-1]["clearance_m"]
            cb = b["stop_events"][-1]["clearance_m"]
            assert ca == pytest.approx(cb, abs=0.25)
