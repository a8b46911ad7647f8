"""Ground truth from the simulated car: ``truth.csv`` and ``obstacles.csv``.

``truth.csv`` has exactly the columns ``t,x,y,yaw,speed,steering,collided`` (sim time s,
the robot origin's world pose m/m/rad, speed m/s, steering rad, and 1 while the car is
blocked by a contact, else 0). ``obstacles.csv`` has ``t,id,x,y,radius`` with one row per
obstacle per recorded instant (``id`` is the obstacle's name or its index in the world).

The writer is a context manager. Rows are flushed to disk at least every
``flush_interval`` seconds of sim time, on :meth:`TruthWriter.close`, on leaving the
``with`` block by any path (return, exception, ``KeyboardInterrupt``), and at interpreter
exit if the writer was never closed, so a scenario reading the files after the process
ends sees every row. (A SIGKILL can lose at most the last ``flush_interval``; a SIGTERM
handler must turn the signal into an exception or call ``close`` for the final flush.)
"""

from __future__ import annotations

import atexit
import csv
import math
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

from drivers.sim.obstacles import Obstacle
from drivers.sim.vehicle import VehicleState

TRUTH_COLUMNS = ("t", "x", "y", "yaw", "speed", "steering", "collided")
OBSTACLE_COLUMNS = ("t", "id", "x", "y", "radius")


class TruthWriter:
    """Writes ``truth.csv`` (and ``obstacles.csv`` when the world has obstacles) in a folder.

    ``min_interval`` (s of sim time) thins the rows: a state newer than the last written
    one by less than that is skipped, except that a change of ``collided`` is always
    written. ``obstacle_ids`` names the obstacles (default: their names or indices).
    """

    def __init__(
        self,
        directory: str | Path,
        obstacles: Sequence[Obstacle] = (),
        *,
        obstacle_ids: Sequence[str] | None = None,
        min_interval: float = 0.0,
        flush_interval: float = 1.0,
        truth_name: str = "truth.csv",
        obstacles_name: str = "obstacles.csv",
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.truth_path = self.directory / truth_name
        self.obstacles_path = self.directory / obstacles_name
        self._obstacles = tuple(obstacles)
        if obstacle_ids is None:
            obstacle_ids = [o.name or str(i) for i, o in enumerate(self._obstacles)]
        if len(obstacle_ids) != len(self._obstacles):
            raise ValueError("obstacle_ids must name every obstacle")
        self._ids = list(obstacle_ids)
        self.min_interval = float(min_interval)
        self.flush_interval = float(flush_interval)
        self._truth_file: TextIO | None = self.truth_path.open("w", newline="", encoding="utf-8")
        self._truth = csv.writer(self._truth_file, lineterminator="\n")
        self._truth.writerow(TRUTH_COLUMNS)
        self._obs_file: TextIO | None = None
        self._obs: Any = None  # a csv writer (typeshed names its type privately)
        if self._obstacles:
            self._obs_file = self.obstacles_path.open("w", newline="", encoding="utf-8")
            self._obs = csv.writer(self._obs_file, lineterminator="\n")
            self._obs.writerow(OBSTACLE_COLUMNS)
        self._last_t = -math.inf
        self._last_collided: bool | None = None
        self._last_flush = -math.inf
        self.rows = 0
        atexit.register(self.close)

    def record(self, state: VehicleState) -> bool:
        """Write the car's state (and the obstacles at the same time); False when thinned."""
        if self._truth_file is None:
            raise ValueError("TruthWriter is closed")
        changed = state.collided != self._last_collided
        if not changed and state.t - self._last_t < self.min_interval:
            return False
        self._truth.writerow(
            (
                f"{state.t:.6f}",
                f"{state.x:.5f}",
                f"{state.y:.5f}",
                f"{state.yaw:.6f}",
                f"{state.speed:.5f}",
                f"{state.steering:.6f}",
                "1" if state.collided else "0",
            )
        )
        if self._obs is not None:
            for oid, ob in zip(self._ids, self._obstacles, strict=True):
                ox, oy = ob.position(state.t)
                self._obs.writerow(
                    (f"{state.t:.6f}", oid, f"{ox:.5f}", f"{oy:.5f}", f"{ob.radius:.4f}")
                )
        self.rows += 1
        self._last_t = state.t
        self._last_collided = state.collided
        if state.t - self._last_flush >= self.flush_interval:
            self.flush()
            self._last_flush = state.t
        return True

    def flush(self) -> None:
        """Push buffered rows to the files."""
        for f in (self._truth_file, self._obs_file):
            if f is not None:
                f.flush()

    def close(self) -> None:
        """Flush and close both files (idempotent)."""
        atexit.unregister(self.close)
        for f in (self._truth_file, self._obs_file):
            if f is not None and not f.closed:
                f.flush()
                f.close()
        self._truth_file = None
        self._obs_file = None
        self._obs = None

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._truth_file is None

    def __enter__(self) -> TruthWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
