"""The fixed-rate loop on trio's MockClock: exact periods, skipped ticks, no burst."""

from __future__ import annotations

import itertools

import anyio
import pytest
import trio.testing

from firmware_host.rate_loop import FixedRateLoop


def run_mock(fn):  # type: ignore[no-untyped-def]
    return anyio.run(
        fn, backend="trio", backend_options={"clock": trio.testing.MockClock(autojump_threshold=0)}
    )


def test_ticks_on_deadlines_without_drift() -> None:
    times: list[float] = []

    async def main() -> None:
        loop = FixedRateLoop("t", 50.0)

        async def step(now: float) -> None:
            times.append(now)
            await anyio.sleep(0.005)  # work shorter than the period must not drift the loop

        with anyio.move_on_after(1.0):
            await loop.run(step)

    run_mock(main)
    periods = [b - a for a, b in itertools.pairwise(times)]
    assert len(times) == 49
    assert all(p == pytest.approx(0.02) for p in periods)


def test_overrun_skips_missed_ticks() -> None:
    times: list[float] = []
    loop = FixedRateLoop("t", 100.0)

    async def main() -> None:
        async def step(now: float) -> None:
            times.append(now)
            if len(times) == 3:
                await anyio.sleep(0.055)  # blocks through five deadlines

        with anyio.move_on_after(0.2):
            await loop.run(step)

    run_mock(main)
    assert loop.overruns == 1 and loop.missed == 5
    gaps = [round(b - a, 6) for a, b in itertools.pairwise(times)]
    # After the overrun the loop resumes on the grid, with no burst of catch-up ticks.
    assert min(gaps) >= 0.005
    assert all(round((t - times[0]) / 0.01, 6).is_integer() for t in times)


def test_bad_rate() -> None:
    with pytest.raises(ValueError, match="rate"):
        FixedRateLoop("x", 0.0)


def test_histogram_window_covers_only_new_samples() -> None:
    from firmware_host.stats import Histogram

    h = Histogram(capacity=16)
    for v in (0.001, 0.002, 0.003):
        h.add(v)
    assert h.window_ms() == {"p50": 2.0, "p99": pytest.approx(2.98), "max": 3.0, "n": 3}
    assert h.window_ms()["n"] == 0
    for _ in range(40):  # more than the ring holds: the window is the newest 16
        h.add(0.010)
    w = h.window_ms()
    assert w["n"] == 16 and w["p50"] == 10.0 and w["max"] == 10.0
    assert h.summary_ms()["n"] == 43 and h.summary_ms()["max"] == 10.0
