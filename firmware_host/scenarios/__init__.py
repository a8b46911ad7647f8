"""Scenario suites: TOML scenarios, the lockstep and HIL runners, metrics and reports.

``racecar scenarios run`` (``firmware_host.commands.scenarios``) is the front door; the
schema is documented in ``docs/scenarios.md`` and in :mod:`firmware_host.scenarios.schema`.
"""

from __future__ import annotations

from firmware_host.scenarios.schema import Scenario, ScenarioError, load_scenario, parse_scenario

__all__ = ["Scenario", "ScenarioError", "load_scenario", "parse_scenario"]
