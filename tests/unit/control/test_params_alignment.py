"""The control params mirror the user-facing config keys 1:1 (same names, same defaults)."""

from __future__ import annotations

import dataclasses

import pytest

from control.follower import FollowerParams
from control.safety import SafetyParams
from firmware_host.config import FollowerConfig, LimitsConfig, SafetyConfig


@pytest.mark.parametrize(
    ("config_cls", "params_cls"), [(FollowerConfig, FollowerParams), (SafetyConfig, SafetyParams)]
)
def test_every_config_key_maps_to_a_param_with_the_same_default(
    config_cls: type, params_cls: type
) -> None:
    params = {f.name: f.default for f in dataclasses.fields(params_cls)}
    for f in dataclasses.fields(config_cls):
        assert f.name in params, f"{config_cls.__name__}.{f.name} has no control param"
        assert params[f.name] == f.default, f.name
    # And the runtime can build the params straight from the section.
    cfg = config_cls()
    params_cls(**dataclasses.asdict(cfg))


def test_max_steering_default_matches_the_limits() -> None:
    assert FollowerParams().max_steering == LimitsConfig().max_steering
