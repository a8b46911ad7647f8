"""What one run of a scenario leaves behind, whichever mode ran it."""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

#: ``progress(scenario, trial, sim_time, wall_time)``: called a few times a second.
Progress = Callable[[str, int, float, float], None]

COMMAND_COLUMNS = ("t", "mode", "speed", "steering")


@dataclass
class CommandLog:
    """Every command the simulated VESC applied: sim time, mode and the SI set points.

    Filled from ``SimVesc.on_command`` in both modes, so it is what reached the
    (simulated) motor controller over its protocol, not what the runtime meant to send.
    """

    t: list[float] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    steering: list[float] = field(default_factory=list)

    def add(self, t: float, mode: str, speed: float, steering: float) -> None:
        """Append one applied command."""
        self.t.append(t)
        self.mode.append(mode)
        self.speed.append(speed if mode == "rpm" else 0.0)
        self.steering.append(steering)

    def write(self, path: Path) -> None:
        """``commands.csv`` with :data:`COMMAND_COLUMNS`."""
        with path.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(COMMAND_COLUMNS)
            for row in zip(self.t, self.mode, self.speed, self.steering, strict=True):
                w.writerow((f"{row[0]:.6f}", row[1], f"{row[2]:.5f}", f"{row[3]:.6f}"))


@dataclass
class RunRecord:
    """One trial's raw outcome; the metrics are computed from it and from ``truth.csv``."""

    scenario: str
    trial: int
    seed: int
    mode: str
    out_dir: Path
    commands: CommandLog
    enable_time: float
    sim_time: float = 0.0
    wall_time: float = 0.0
    cpu_time: float | None = None  # this process's CPU seconds (lockstep only)
    #: How often safety's watchdog stopped the car for stale data (HIL only: the real-time
    #: runtime fell behind the sensor, which lockstep cannot do).
    stale_stops: int | None = None
    goal_time: float | None = None
    #: Safety's state at each truth sample, ``(t, state)`` (lockstep only; empty otherwise).
    safety_states: list[tuple[float, str]] = field(default_factory=list)
    #: Each transition of safety into STOP, ``(t, reason)`` (lockstep only; empty otherwise).
    safety_stops: list[tuple[float, str]] = field(default_factory=list)
    exit_code: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def truth_path(self) -> Path:
        """``runs/<scenario>/<trial>/truth.csv``."""
        return self.out_dir / "truth.csv"

    @property
    def speedup(self) -> float:
        """Sim time over wall time (x real time)."""
        return self.sim_time / self.wall_time if self.wall_time > 0 else float("nan")
