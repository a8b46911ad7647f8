"""Fixed-rate loops scheduled on deadlines.

A loop that sleeps a period after its work drifts by the work's duration every
tick. This one sleeps until absolute deadlines (``anyio.sleep_until``), so it
never drifts; after an overrun it skips the missed ticks instead of bursting to
catch up, and counts them.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable

import anyio
import structlog

from firmware_host.stats import Histogram

log = structlog.get_logger(__name__)


class FixedRateLoop:
    """Calls ``step(now)`` at ``rate_hz`` on deadlines, counting overruns and lateness."""

    def __init__(self, name: str, rate_hz: float) -> None:
        if not rate_hz > 0:
            raise ValueError(f"{name}: rate must be positive, got {rate_hz}")
        self.name = name
        self.period = 1.0 / rate_hz
        self.ticks = 0
        self.overruns = 0
        self.missed = 0
        self.last_tick: float | None = None
        self.lateness = Histogram(4096)

    async def run(self, step: Callable[[float], Awaitable[None]]) -> None:
        """Run forever (until cancelled)."""
        deadline = anyio.current_time()
        while True:
            deadline += self.period
            await anyio.sleep_until(deadline)
            now = anyio.current_time()
            self.lateness.add(now - deadline)
            self.last_tick = now
            self.ticks += 1
            await step(now)
            after = anyio.current_time()
            if after > deadline + self.period:
                # Overran the next deadline: skip the ticks we missed, don't burst.
                missed = int((after - deadline) // self.period)
                deadline += missed * self.period
                self.overruns += 1
                self.missed += missed
                if self.overruns <= 5 or self.overruns % 100 == 0:
                    log.warning(
                        "loop.overrun", loop=self.name, missed=missed, overruns=self.overruns
                    )
