"""Run metrics from the simulator's ground truth, not from the car's own estimate.

The true distance to the followed wall is measured from the robot origin (the
rear-axle centre, where the follower's fitted line is expressed) as the
shortest horizontal ray to a wall within +-45 degrees of the side's
perpendicular. For a straight wall that is exactly the perpendicular distance
while the car is within 45 degrees of parallel; in a corner it is the nearer
wall, which is the one the car must not hit.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from drivers.sim.raycast import RayCaster

FloatArray = npt.NDArray[np.float64]

FAN_HALF_WIDTH = math.radians(45.0)
FAN_RAYS = 31
PROBE_HEIGHT = 0.2  # m: below any wall's top, above the floor


@dataclass(frozen=True)
class Truth:
    """``truth.csv`` as arrays."""

    t: FloatArray
    x: FloatArray
    y: FloatArray
    yaw: FloatArray
    speed: FloatArray
    steering: FloatArray
    collided: npt.NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.t.size)


def read_truth(path: str | Path) -> Truth:
    """Read a ``truth.csv`` (columns ``t,x,y,yaw,speed,steering,collided``)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {
        k: np.array([float(r[k]) for r in rows], dtype=np.float64)
        for k in ("t", "x", "y", "yaw", "speed", "steering", "collided")
    }
    return Truth(
        cols["t"],
        cols["x"],
        cols["y"],
        cols["yaw"],
        cols["speed"],
        cols["steering"],
        cols["collided"] > 0.5,
    )


def true_wall_distance(
    caster: RayCaster, x: FloatArray, y: FloatArray, yaw: FloatArray, side: str
) -> FloatArray:
    """Distance (m) from each pose to the nearest wall on ``side``; inf where none is in reach."""
    perp = math.pi / 2 if side == "left" else -math.pi / 2
    offsets = np.linspace(-FAN_HALF_WIDTH, FAN_HALF_WIDTH, FAN_RAYS)
    out = np.full(x.shape, np.inf)
    elev = np.zeros(FAN_RAYS)
    for i in range(x.size):
        r = caster.cast(
            (float(x[i]), float(y[i]), PROBE_HEIGHT), yaw[i] + perp + offsets, elev, obstacles=False
        )
        out[i] = float(np.min(r))
    return out


@dataclass(frozen=True)
class ErrorStats:
    """Distance-error metrics (m) and the oscillation after settling."""

    loss_m: float
    mean_abs_error_m: float
    rms_error_m: float
    max_error_m: float
    oscillation_m: float
    oscillation_hz: float
    samples: int


def error_stats(t: FloatArray, e: FloatArray, settle_s: float = 2.0) -> ErrorStats:
    """Metrics of the error series ``e`` (finite samples only) sampled at times ``t``."""
    keep = np.isfinite(e)
    t, e = t[keep], e[keep]
    if e.size == 0:
        nan = math.nan
        return ErrorStats(nan, nan, nan, nan, nan, nan, 0)
    a = np.abs(e)
    settled = t >= (t[0] + settle_s)
    es, ts = (e[settled], t[settled]) if settled.sum() >= 8 else (e, t)
    lo, hi = np.percentile(es, [1, 99])
    freq = math.nan
    if es.size >= 16 and ts[-1] > ts[0]:
        # Resample evenly, remove the mean, take the strongest non-DC frequency.
        n = es.size
        grid = np.linspace(ts[0], ts[-1], n)
        ev = np.interp(grid, ts, es)
        ev = ev - ev.mean()
        spec = np.abs(np.fft.rfft(ev))
        freqs = np.fft.rfftfreq(n, d=(grid[1] - grid[0]))
        if spec.size > 1:
            k = int(np.argmax(spec[1:]) + 1)
            freq = float(freqs[k])
    return ErrorStats(
        loss_m=float(a.mean()),
        mean_abs_error_m=float(a.mean()),
        rms_error_m=float(np.sqrt(np.mean(e * e))),
        max_error_m=float(a.max()),
        oscillation_m=float(hi - lo),
        oscillation_hz=freq,
        samples=int(e.size),
    )


def count_collisions(collided: Iterable[bool]) -> int:
    """Rising edges of the collided flag."""
    n, prev = 0, False
    for c in collided:
        if c and not prev:
            n += 1
        prev = bool(c)
    return n
