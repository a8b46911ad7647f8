"""Run scenarios (suites and files), trial by trial, and collect their results.

``run_scenarios`` is what ``racecar scenarios run`` calls: for each scenario and trial it
runs the chosen mode into ``DIR/runs/<scenario>/<trial>/``, computes the metrics from the
truth, checks ``[expect]`` per trial, and aggregates (mean and std over trials). A
scenario passes when every trial passes. Skipped scenarios (a map file not found) are
kept with the reason.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TextIO

from firmware_host.config import Config
from firmware_host.scenarios.metrics import aggregate, check_expect, run_metrics
from firmware_host.scenarios.reach import unreachable_goal
from firmware_host.scenarios.record import Progress, RunRecord
from firmware_host.scenarios.schema import Scenario, ScenarioError, load_scenario
from firmware_host.scenarios.setup import (
    ScenarioSkipped,
    build_world,
    runtime_config,
    trial_seed,
)

MODES = ("lockstep", "hil")


def suites_root() -> Path:
    """The shipped suites' directory (``firmware_host/scenarios/suites``)."""
    return Path(str(resources.files("firmware_host.scenarios").joinpath("suites")))


def builtin_suites() -> dict[str, list[Path]]:
    """Suite name -> its scenario files, sorted."""
    root = suites_root()
    out: dict[str, list[Path]] = {}
    if root.is_dir():
        for d in sorted(p for p in root.iterdir() if p.is_dir()):
            files = sorted(d.glob("*.toml"))
            if files:
                out[d.name] = files
    return out


def resolve_targets(targets: Sequence[str]) -> list[Path]:
    """Suite names, scenario files and directories of scenario files -> files (no duplicates).

    Raises ``ScenarioError`` naming an argument that is none of those.
    """
    suites = builtin_suites()
    files: list[Path] = []
    errors: list[str] = []
    for t in targets:
        p = Path(t)
        if t in suites and not p.exists():
            files.extend(suites[t])
        elif p.is_dir():
            files.extend(sorted(p.glob("*.toml")))
        elif p.is_file():
            files.append(p)
        else:
            errors.append(
                f"{t}: not a suite ({', '.join(suites) or 'none shipped'}), file or directory"
            )
    if errors:
        raise ScenarioError(errors, "racecar scenarios run")
    seen: set[Path] = set()
    out = []
    for f in files:
        r = f.resolve()
        if r not in seen:
            seen.add(r)
            out.append(f)
    return out


@dataclass
class ScenarioResult:
    """One scenario's trials, aggregate and verdict."""

    scenario: Scenario
    cfg: Config | None
    per_trial: list[dict[str, Any]] = field(default_factory=list)
    series: list[tuple[Any, Any]] = field(default_factory=list)  # (t, e) per trial
    records: list[RunRecord] = field(default_factory=list)
    means: dict[str, Any] = field(default_factory=dict)
    stds: dict[str, Any] = field(default_factory=dict)
    skipped: str | None = None

    @property
    def passed(self) -> bool:
        """Every trial passed (a skipped scenario has not passed, and does not fail)."""
        return (
            self.skipped is None
            and bool(self.per_trial)
            and all(t["passed"] for t in self.per_trial)
        )

    @property
    def failed(self) -> bool:
        """Ran and did not pass."""
        return self.skipped is None and not self.passed


def run_one(
    scenario: Scenario,
    cfg: Config,
    mode: str,
    trial: int,
    out_dir: Path,
    progress: Progress | None = None,
) -> RunRecord:
    """One trial in ``mode`` ('lockstep' or 'hil')."""
    seed = trial_seed(scenario, trial)
    if mode == "lockstep":
        from firmware_host.scenarios.lockstep import run_lockstep

        return run_lockstep(
            scenario, cfg, seed=seed, out_dir=out_dir, trial=trial, progress=progress
        )
    if mode == "hil":
        from firmware_host.scenarios.hil import run_hil_sync

        return run_hil_sync(
            scenario, cfg, seed=seed, out_dir=out_dir, trial=trial, progress=progress
        )
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def run_scenario(
    scenario: Scenario,
    *,
    mode: str,
    out: Path,
    trials: int | None = None,
    base: Config | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    progress: Progress | None = None,
) -> ScenarioResult:
    """All trials of one scenario."""
    try:
        world = build_world(scenario)
    except ScenarioSkipped as exc:
        return ScenarioResult(scenario, None, skipped=str(exc))
    unreachable = unreachable_goal(scenario, world)
    if unreachable is not None:
        raise ScenarioError([unreachable], scenario.source or scenario.name)
    cfg = runtime_config(scenario, base, overrides)
    res = ScenarioResult(scenario, cfg)
    n = trials if trials is not None else scenario.run.trials
    for trial in range(n):
        run_dir = out / "runs" / scenario.name / str(trial)
        rec = run_one(scenario, cfg, mode, trial, run_dir, progress)
        m = run_metrics(scenario, cfg, world, rec)
        res.series.append(m.pop("_series"))
        why = check_expect(scenario, m)
        m.update(
            {
                "trial": trial,
                "seed": rec.seed,
                "passed": not why,
                "failures": why,
                "sim_time_s": round(rec.sim_time, 3),
                "wall_time_s": round(rec.wall_time, 3),
                "speedup": round(rec.speedup, 2) if math.isfinite(rec.speedup) else None,
                "cpu_time_s": None if rec.cpu_time is None else round(rec.cpu_time, 3),
                "stale_stops": rec.stale_stops,
                "notes": rec.notes,
            }
        )
        res.per_trial.append(m)
        res.records.append(rec)
    res.means, res.stds = aggregate(res.per_trial)
    return res


class ProgressLine:
    """``[3/12] sharp_left_v1_d1 trial 1/3  sim 12.4 s / wall 0.6 s (x20.7)``.

    Rewritten in place on a TTY; otherwise a line every few seconds and one at the end
    of each trial.
    """

    def __init__(self, stream: TextIO, total: int) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.total = total
        self.index = 0
        self.trials = 1
        self._key: tuple[str, int] | None = None
        self._text = ""
        self._printed = -math.inf

    def __call__(self, name: str, trial: int, sim: float, wall: float) -> None:
        speed = sim / wall if wall > 0 else math.nan
        if self._key is not None and self._key != (name, trial):
            self._flush_plain()
        self._key = (name, trial)
        self._text = (
            f"[{self.index}/{self.total}] {name} trial {trial + 1}/{self.trials}  "
            f"sim {sim:6.1f} s / wall {wall:6.1f} s (x{speed:.1f})"
        )
        now = time.perf_counter()
        if self.tty:
            self.stream.write("\r\x1b[2K" + self._text)
            self.stream.flush()
        elif now - self._printed >= 5.0:
            self._printed = now
            self.stream.write(self._text + "\n")
            self.stream.flush()

    def _flush_plain(self) -> None:
        if not self.tty and self._text:
            self.stream.write(self._text + "\n")
            self.stream.flush()
            self._printed = time.perf_counter()
        self._text = ""

    def end(self) -> None:
        """Finish the scenario's progress output."""
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
        else:
            self._flush_plain()
        self._key = None


def run_scenarios(
    files: Sequence[Path],
    *,
    mode: str,
    out: Path,
    trials: int | None = None,
    base: Config | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    stream: TextIO | None = None,
) -> list[ScenarioResult]:
    """Load and run every file; print progress and a verdict line per scenario to ``stream``."""
    scenarios = [load_scenario(f) for f in files]
    names = [s.name for s in scenarios]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ScenarioError(
            [f"duplicate scenario names: {', '.join(dup)}"], "racecar scenarios run"
        )
    line = ProgressLine(stream, len(scenarios)) if stream is not None else None
    results = []
    t0 = time.perf_counter()
    for i, sc in enumerate(scenarios, start=1):
        if line is not None:
            line.index = i
            line.trials = trials if trials is not None else sc.run.trials
        res = run_scenario(
            sc, mode=mode, out=out, trials=trials, base=base, overrides=overrides, progress=line
        )
        results.append(res)
        if line is not None and stream is not None:
            line.end()
            if res.skipped:
                stream.write(f"  SKIP {sc.name}: {res.skipped}\n")
            else:
                verdict = "PASS" if res.passed else "FAIL"
                loss = res.means.get("loss_m")
                why = sorted({w for t in res.per_trial for w in t["failures"]})
                stream.write(
                    f"  {verdict} {sc.name}: loss {loss if loss is None else round(loss, 3)} m"
                    + (f"; {'; '.join(why)}" if why else "")
                    + "\n"
                )
            stream.flush()
    if stream is not None:
        stream.write(f"done in {time.perf_counter() - t0:.1f} s\n")
    return results
