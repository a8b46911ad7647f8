"""Shared fixtures: the anyio backend, where the real captures and maps live, and the
real-time priority of the runtime under test in the HIL and fault tests."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog

from firmware_host.sim_session import CAR_RT_PRIORITY

REPO = Path(__file__).resolve().parents[1]
TEST_DATA = REPO / "tests" / "data"
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def anyio_backend() -> str:
    # The runtime runs on asyncio; trio-specific tests request "trio" explicitly.
    return "asyncio"


def find_data(relative: str) -> Path:
    """A data file from tests/data (shipped) or ../shared/data; skip naming the file if neither has it."""
    for base in (TEST_DATA, SHARED_DATA):
        p = base / relative
        if p.exists():
            return p
    pytest.skip(f"test data {relative} not found in {TEST_DATA} or {SHARED_DATA}")


@pytest.fixture(autouse=True)
def _fresh_logging() -> Iterator[None]:
    # A test that points structlog at a file (an in-process `racecar sim`, say)
    # must not leave later tests logging into that file once it is closed.
    yield
    structlog.reset_defaults()


#: The runtime's scheduling in a HIL or fault test: real time, below the simulated
#: devices (``CAR_RT_PRIORITY``), as the unit runs it on the car (``systemd/racecar.service``:
#: ``CPUSchedulingPolicy=fifo``). The test then judges the runtime as deployed, not by
#: how much CPU whatever else runs on the machine leaves it: at the user's priority, a
#: loaded machine starves it past ``safety.stale_age`` and safety (rightly) stops the car,
#: whatever the test was about.
RUNTIME_RT_PRIORITY = CAR_RT_PRIORITY - 1


@pytest.fixture(autouse=True)
def _runtime_as_deployed(request: pytest.FixtureRequest) -> Iterator[None]:
    # Only the tests that run the runtime in real time (marked hil), and only where this
    # user may (root, CAP_SYS_NICE or RLIMIT_RTPRIO): elsewhere they run as before.
    # Per thread on Linux: the test's event loop, and the threads and processes it starts.
    if request.node.get_closest_marker("hil") is None or not hasattr(os, "sched_setscheduler"):
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(RUNTIME_RT_PRIORITY))
    except OSError:
        yield
        return
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)
