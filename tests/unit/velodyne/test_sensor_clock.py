"""The sensor clock: packets placed by their timestamps, not by when they were read."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.velodyne.sensor_clock import (
    DRIFT,
    HOUR_US,
    MAX_LAG,
    SensorClock,
    timestamp_step_us,
)

PERIOD_US = 1327  # one VLP-16 packet (strongest return), rounded


def test_step_across_the_hour() -> None:
    assert timestamp_step_us(5, HOUR_US - 10) == 15
    assert timestamp_step_us(HOUR_US - 10, 5) == -15
    assert timestamp_step_us(2000, 1000) == 1000


def test_first_packet_is_placed_at_its_arrival() -> None:
    clock = SensorClock()
    assert clock.place(None, 12.5) == 12.5
    assert clock.resets == 0


def test_backlog_read_at_once_is_placed_at_the_sensor_times() -> None:
    clock = SensorClock()
    t0 = 100.0
    clock.place(None, t0)
    for k in range(1, 50):  # on time: 0.2 ms of delay each
        assert clock.place(PERIOD_US, t0 + k * PERIOD_US * 1e-6 + 2e-4) == pytest.approx(
            t0 + k * PERIOD_US * 1e-6
        )
    # The loop stalled for 80 ms: 60 packets are read together, at one time.
    read = t0 + 110 * PERIOD_US * 1e-6 + 0.08
    placed = [clock.place(PERIOD_US, read) for _ in range(60)]
    want = [t0 + k * PERIOD_US * 1e-6 for k in range(50, 110)]
    # Each is as old as it is (to within the drift the offset may take up meanwhile).
    assert placed == pytest.approx(want, abs=DRIFT * 0.2)
    assert all(p <= read for p in placed)


def test_follows_drift_but_not_a_burst() -> None:
    # The host sees the sensor's clock run 200 ppm slow: arrival - sensor time grows.
    clock = SensorClock()
    clock.place(None, 0.0)
    t_sensor = 0.0
    for _ in range(20_000):  # 26.5 s
        t_sensor += PERIOD_US * 1e-6
        arrival = t_sensor * (1 + 200e-6) + 1e-4
        placed = clock.place(PERIOD_US, arrival)
    # Tracked to within a packet's jitter, not left 5 ms behind.
    assert arrival - placed < 2e-4


def test_a_time_jump_or_a_huge_lag_starts_afresh() -> None:
    clock = SensorClock()
    clock.place(None, 0.0)
    clock.place(PERIOD_US, 0.0013)
    assert clock.place(None, 50.0) == 50.0  # the caller saw a jump
    assert clock.resets == 1
    assert clock.place(PERIOD_US, 50.0 + MAX_LAG + 0.5) == 50.0 + MAX_LAG + 0.5
    assert clock.resets == 2


@given(
    delays=st.lists(st.floats(min_value=0.0, max_value=0.5), min_size=1, max_size=300),
    steps=st.lists(st.integers(min_value=1, max_value=20_000), min_size=300, max_size=300),
)
def test_placed_between_sending_and_arrival(delays: list[float], steps: list[int]) -> None:
    # A packet sent at ``t`` (the first with no delay) and read ``delay`` s later is
    # placed no earlier than it was sent and no later than it was read.
    clock = SensorClock()
    t = 10.0
    clock.place(None, t)
    for delay, step in zip(delays, steps, strict=False):
        t += step * 1e-6
        placed = clock.place(step, t + delay)
        assert t - 1e-9 <= placed <= t + delay
