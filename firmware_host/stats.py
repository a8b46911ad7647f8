"""Counters and latency histograms for the health summary and the benchmarks."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt


@dataclass
class Histogram:
    """A fixed-size ring of recent samples (seconds) with percentile queries.

    The ring bounds memory on a long run; ``count`` and ``max`` cover the whole
    run, percentiles the most recent ``capacity`` samples.
    """

    capacity: int = 8192
    count: int = 0
    max: float = 0.0
    _buf: npt.NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    _pos: int = 0
    _window_start: int = 0

    def __post_init__(self) -> None:
        self._buf = np.full(self.capacity, np.nan)

    def add(self, value: float) -> None:
        """Record one sample."""
        if not math.isfinite(value):
            return
        self._buf[self._pos] = value
        self._pos = (self._pos + 1) % self.capacity
        self.count += 1
        self.max = max(self.max, value)

    def values(self) -> npt.NDArray[np.float64]:
        """The retained samples (unordered)."""
        kept: npt.NDArray[np.float64] = self._buf[~np.isnan(self._buf)]
        return kept

    def percentile(self, q: float) -> float:
        """The q-th percentile of the retained samples, or nan when empty."""
        v = self.values()
        return float(np.percentile(v, q)) if v.size else math.nan

    def window_ms(self) -> dict[str, float | int]:
        """``{p50, p99, max, n}`` in ms over the samples since the previous call.

        The health summary uses this, so its figures describe the last second rather
        than the whole run.
        """
        n = min(self.count - self._window_start, self.capacity)
        self._window_start = self.count
        if n <= 0:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
        idx = (self._pos - 1 - np.arange(n)) % self.capacity
        v = self._buf[idx]
        p50, p99 = np.percentile(v, [50, 99])
        return {
            "p50": round(float(p50) * 1e3, 4),
            "p99": round(float(p99) * 1e3, 4),
            "max": round(float(v.max()) * 1e3, 4),
            "n": int(n),
        }

    def summary_ms(self) -> dict[str, float | int]:
        """``{p50, p99, max, n}`` in milliseconds (``n`` counts the whole run)."""
        v = self.values()
        if not v.size:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
        p50, p99 = np.percentile(v, [50, 99])
        return {
            "p50": round(float(p50) * 1e3, 4),
            "p99": round(float(p99) * 1e3, 4),
            "max": round(self.max * 1e3, 4),
            "n": self.count,
        }


@dataclass
class RateMeter:
    """Counts events and reports the rate since the last ``take``."""

    total: int = 0
    _since: int = 0
    _t0: float | None = None

    def tick(self, n: int = 1) -> None:
        """Count ``n`` events."""
        self.total += n
        self._since += n

    def take(self, now: float) -> float:
        """Events per second since the previous call (0 on the first)."""
        t0, self._t0 = self._t0, now
        n, self._since = self._since, 0
        if t0 is None or now <= t0:
            return 0.0
        return n / (now - t0)
