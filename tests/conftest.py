"""Shared fixtures: the anyio backend, where the real captures and maps live, and the
real-time priority of the runtime under test in the HIL and fault tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog

from firmware_host.sim_session import runs_as_deployed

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


@pytest.fixture(autouse=True)
def _runtime_as_deployed(request: pytest.FixtureRequest) -> Iterator[None]:
    # The tests that run the runtime in real time (marked hil): see runs_as_deployed.
    if request.node.get_closest_marker("hil") is None:
        yield
        return
    with runs_as_deployed():
        yield
