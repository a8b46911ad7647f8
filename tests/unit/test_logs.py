"""Logging configuration: JSON lines off a TTY."""

from __future__ import annotations

import io
import json

import pytest
import structlog

from firmware_host.logs import configure_logging


def test_json_lines_when_not_a_tty() -> None:
    buf = io.StringIO()
    configure_logging("info", "auto", stream=buf)
    try:
        structlog.get_logger("t").info("hello", x=1)
        structlog.get_logger("t").debug("hidden")
    finally:
        structlog.reset_defaults()
    lines = [json.loads(line) for line in buf.getvalue().splitlines()]
    assert lines == [{"x": 1, "event": "hello", "level": "info"}]


def test_bad_level_is_refused() -> None:
    with pytest.raises(ValueError, match="log level"):
        configure_logging("loud")
