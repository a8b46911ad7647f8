"""Dynamic obstacles for the simulated world: vertical cylinders with scripted motion.

An obstacle is a circle of ``radius`` (m) on the floor, extruded to ``height`` (m): a
person, a chair leg, a water bottle (radius 0.04 m). Its centre moves on a script:

- static: ``Obstacle(radius, height, x=..., y=...)``;
- linear waypoints: ``path=[(t, x, y), ...]`` (absolute sim time, s). The centre is
  interpolated linearly between waypoints and holds the first waypoint before the first
  time and the last one after the last time, so "walking in" is a path that starts
  outside the corridor and ends in the car's lane, and "crossing" one that goes through;
- oscillating ("dancing" in and out of the path): ``oscillate=(amplitude, period, axis)``
  adds ``amplitude * sin(2*pi*t/period + phase)`` along the direction ``axis`` (rad, world
  frame, counter-clockwise from x) to the static or waypoint position.

Positions are pure functions of time, so the lidar model, the vehicle's collision check
and the ground-truth writer agree on where an obstacle was at any instant.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Obstacle:
    """A vertical cylinder with scripted motion (see the module docstring).

    ``path`` rows are ``(t, x, y)`` with strictly increasing ``t``. When ``path`` is
    given, ``x`` and ``y`` are ignored. ``oscillate`` is ``(amplitude m, period s,
    axis rad)``; ``phase`` (rad) shifts the oscillation. ``name`` is the id written to the
    obstacles CSV (the index in the world's list when empty).
    """

    radius: float
    height: float = 1.7
    x: float = 0.0
    y: float = 0.0
    path: Sequence[tuple[float, float, float]] = ()
    oscillate: tuple[float, float, float] | None = None
    phase: float = 0.0
    name: str = ""
    _path_t: FloatArray = field(init=False, repr=False, compare=False)
    _path_x: FloatArray = field(init=False, repr=False, compare=False)
    _path_y: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (self.radius > 0.0 and math.isfinite(self.radius)):
            raise ValueError(f"obstacle radius must be > 0 m, got {self.radius!r}")
        if not (self.height > 0.0 and math.isfinite(self.height)):
            raise ValueError(f"obstacle height must be > 0 m, got {self.height!r}")
        rows = np.asarray(self.path, dtype=np.float64).reshape(-1, 3)
        if rows.shape[0] and np.any(np.diff(rows[:, 0]) <= 0.0):
            raise ValueError("obstacle path times must be strictly increasing")
        if self.oscillate is not None:
            amplitude, period, _axis = self.oscillate
            if not period > 0.0:
                raise ValueError(f"oscillation period must be > 0 s, got {period!r}")
            if amplitude < 0.0:
                raise ValueError(f"oscillation amplitude must be >= 0 m, got {amplitude!r}")
        # Frozen dataclass: cache the interpolation tables with object.__setattr__.
        object.__setattr__(self, "_path_t", rows[:, 0].copy())
        object.__setattr__(self, "_path_x", rows[:, 1].copy())
        object.__setattr__(self, "_path_y", rows[:, 2].copy())

    def position(self, t: float) -> tuple[float, float]:
        """The centre (x, y) in the world frame (m) at sim time ``t`` (s)."""
        if self._path_t.size:
            x = float(np.interp(t, self._path_t, self._path_x))
            y = float(np.interp(t, self._path_t, self._path_y))
        else:
            x, y = self.x, self.y
        if self.oscillate is not None:
            amplitude, period, axis = self.oscillate
            s = amplitude * math.sin(2.0 * math.pi * t / period + self.phase)
            x += s * math.cos(axis)
            y += s * math.sin(axis)
        return x, y


def obstacle_arrays(
    obstacles: Iterable[Obstacle], t: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centres (K, 2), radii (K,) and heights (K,) of ``obstacles`` at time ``t``."""
    obs = list(obstacles)
    centres = np.array([o.position(t) for o in obs], dtype=np.float64).reshape(-1, 2)
    radii = np.array([o.radius for o in obs], dtype=np.float64)
    heights = np.array([o.height for o in obs], dtype=np.float64)
    return centres, radii, heights
