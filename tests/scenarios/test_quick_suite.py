"""The quick suite in lockstep (what CI runs), the outputs' shape and the CLI's exit codes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from control.safety import SafetyParams
from firmware_host.cli import main
from firmware_host.scenarios.metrics import METRIC_NAMES
from firmware_host.scenarios.report import write_outputs
from firmware_host.scenarios.runner import builtin_suites, run_scenarios


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    out = tmp_path_factory.mktemp("quick")
    results = run_scenarios(builtin_suites()["quick"], mode="lockstep", out=out, trials=1)
    doc = write_outputs(results, out, mode="lockstep", trials=1)
    return out, doc


@pytest.mark.slow
def test_quick_suite_passes_in_lockstep(quick: tuple[Path, dict[str, object]]) -> None:
    _out, doc = quick
    failed = [(e["name"], e["failures"]) for e in doc["scenarios"] if not e["passed"]]  # type: ignore[attr-defined]
    assert not failed
    assert doc["passed"] is True


@pytest.mark.slow
def test_summary_json_shape(quick: tuple[Path, dict[str, object]]) -> None:
    out, _doc = quick
    doc = json.loads((out / "summary.json").read_text())
    assert isinstance(doc["scenarios"], list) and len(doc["scenarios"]) == 3
    for e in doc["scenarios"]:
        for key in ("name", "passed", "trials", "per_trial", "std", *METRIC_NAMES):
            assert key in e, key
        assert e["trials"] == len(e["per_trial"]) == 1
        t = e["per_trial"][0]
        for key in (*METRIC_NAMES, "stop_events", "trial", "seed", "passed", "failures"):
            assert key in t, key
        assert e["loss_m"] == t["loss_m"]  # one trial: the mean is the trial
        for ev in t["stop_events"]:
            assert {"t", "t_command", "clearance_m"} <= set(ev)
        truth = out / "runs" / e["name"] / "0" / "truth.csv"
        with truth.open() as f:
            assert next(csv.reader(f)) == ["t", "x", "y", "yaw", "speed", "steering", "collided"]
    standing = next(e for e in doc["scenarios"] if e["name"] == "person_standing")
    assert standing["stops"] >= 1 and standing["collisions"] == 0
    # reaction_time_s counts from the person entering the stop distance; None means the
    # car stopped before that ever happened, so it must then have stayed clear of it.
    margin = SafetyParams().margin
    assert standing["reaction_time_s"] is not None or standing["min_clearance_m"] > margin


@pytest.mark.slow
def test_report_and_plots(quick: tuple[Path, dict[str, object]]) -> None:
    out, _doc = quick
    md = (out / "report.md").read_text()
    assert "Distance error per scenario" in md and "Stopped or not" in md
    assert "person_standing" in md
    pngs = {p.name for p in (out / "plots").glob("*.png")}
    assert "average_error.png" in pngs
    assert {"error_person_standing.png", "trajectory_person_standing.png"} <= pngs


def test_cli_exit_codes(tmp_path: Path) -> None:
    failing = tmp_path / "fail.toml"
    failing.write_text(
        'name = "too_strict"\n[world]\nbuiltin = "long_corridor"\n[run]\nduration = 2.0\n'
        "[expect]\nmust_stop = true\n"
    )
    code = main(["scenarios", "run", str(failing), "--out", str(tmp_path / "o"), "--no-plots"])
    assert code == 1
    doc = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert doc["scenarios"][0]["passed"] is False
    assert any("must_stop" in f for f in doc["scenarios"][0]["failures"])
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\n[world]\nbuiltin = "long_corridor"\n[follower]\nside = "up"\n')
    assert main(["scenarios", "run", str(bad), "--out", str(tmp_path / "b")]) == 2
    assert main(["scenarios", "run", "no_such_suite", "--out", str(tmp_path / "c")]) == 2
    assert main(["scenarios", "run", str(failing), "--set", "follower.fit=cubic"]) == 2
