"""The priority arbiter: semantics, transitions, the limits stage, and property tests."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control.messages import Drive
from firmware_host.arbiter import NAVIGATION, SAFETY, TELEOP, Arbiter, Limits, OutputLimiter

WIDE = Limits(
    max_speed=10,
    max_reverse=10,
    max_steering=1,
    max_accel=1e6,
    max_decel=1e6,
    max_steering_rate=1e6,
)


def open_all(arb: Arbiter, now: float = 0.0) -> None:
    for name in arb.inputs:
        arb.set_gate(name, True, now, "test")


def test_duplicate_priority_and_name_are_refused() -> None:
    arb = Arbiter()
    arb.register("a", 10, 0.2)
    with pytest.raises(ValueError, match="priority 10"):
        arb.register("b", 10, 0.2)
    with pytest.raises(ValueError, match="already registered"):
        arb.register("a", 11, 0.2)
    with pytest.raises(ValueError, match="timeout"):
        arb.register("c", 12, 0.0)


def test_nothing_live_is_explicit_zero() -> None:
    arb = Arbiter.with_defaults(WIDE)
    out = arb.output(0.0)
    assert out.active is None
    assert out.drive == Drive(0.0, 0.0)
    assert out.urgent


def test_highest_live_input_wins_and_expiry_falls_back() -> None:
    arb = Arbiter.with_defaults(WIDE)
    open_all(arb)
    arb.submit(NAVIGATION, Drive(1.0, 0.1), 0.0)
    arb.submit(TELEOP, Drive(2.0, -0.2), 0.05)
    assert arb.output(0.1).active == TELEOP
    assert arb.output(0.1).requested == Drive(2.0, -0.2)
    # Teleop expires at 0.25; navigation was submitted at 0 and expired at 0.2.
    arb.submit(NAVIGATION, Drive(1.0, 0.1), 0.2)
    out = arb.output(0.3)
    assert out.active == NAVIGATION
    assert arb.transitions[-1].reason == "expired"
    assert arb.output(0.41).active is None
    assert arb.transitions[-1].reason == "expired"


def test_preemption_is_reported() -> None:
    arb = Arbiter.with_defaults(WIDE)
    open_all(arb)
    arb.submit(NAVIGATION, Drive(1.0, 0.0), 0.0)
    arb.output(0.0)
    arb.submit(SAFETY, Drive(0.0, 0.0), 0.01)
    out = arb.output(0.01)
    assert out.active == SAFETY
    assert out.urgent
    assert arb.transitions[-1].previous == NAVIGATION
    assert arb.transitions[-1].reason == "preempted"


def test_gated_inputs_never_win_and_closing_drops_the_command() -> None:
    arb = Arbiter.with_defaults(WIDE)
    arb.submit(NAVIGATION, Drive(1.0, 0.0), 0.0)
    assert arb.output(0.0).active is None  # navigation starts gated off
    arb.set_gate(NAVIGATION, True, 0.01, "rb")
    arb.submit(NAVIGATION, Drive(1.0, 0.0), 0.01)
    assert arb.output(0.02).active == NAVIGATION
    arb.set_gate(NAVIGATION, False, 0.03, "rb released")
    assert arb.output(0.03).active is None
    assert arb.transitions[-1].reason == "gated"
    # Reopening does not revive the command from before the gate closed.
    arb.set_gate(NAVIGATION, True, 0.04, "rb")
    assert arb.output(0.04).active is None


def test_estop_forces_zero_over_teleop() -> None:
    arb = Arbiter.with_defaults(WIDE)
    open_all(arb)
    arb.submit(TELEOP, Drive(1.0, 0.0), 0.0)
    arb.set_estop(True, 0.0, "B pressed")
    out = arb.output(0.01)
    assert out.active is None and out.drive.speed == 0.0 and out.urgent
    assert arb.transitions == [] or arb.transitions[-1].reason.startswith("estop")
    arb.set_estop(False, 0.02, "START")
    arb.submit(TELEOP, Drive(1.0, 0.0), 0.02)
    assert arb.output(0.03).active == TELEOP


def test_non_finite_commands_are_dropped() -> None:
    arb = Arbiter.with_defaults(WIDE)
    open_all(arb)
    arb.submit(NAVIGATION, Drive(math.nan, 0.0), 0.0)
    assert arb.rejected == 1
    assert arb.output(0.0).active is None


def test_limits_accel_and_urgent_zero() -> None:
    lim = OutputLimiter(Limits(max_speed=4.0, max_accel=2.0, max_decel=1.0))
    assert lim.apply(Drive(3.0, 0.0), 0.0).speed == 0.0
    assert lim.apply(Drive(3.0, 0.0), 0.5).speed == pytest.approx(1.0)
    assert lim.apply(Drive(3.0, 0.0), 1.0).speed == pytest.approx(2.0)
    # Commanded slow-down is smoothed by max_decel ...
    assert lim.apply(Drive(0.0, 0.0), 1.5).speed == pytest.approx(1.5)
    # ... an urgent zero is not.
    assert lim.apply(Drive(0.0, 0.0), 1.6, urgent=True).speed == 0.0


def test_limits_clamp_speed_reverse_and_steering_rate() -> None:
    lim = OutputLimiter(
        Limits(
            max_speed=2.0,
            max_reverse=0.5,
            max_steering=0.3,
            max_accel=100,
            max_decel=100,
            max_steering_rate=1.0,
        )
    )
    lim.apply(Drive(0.0, 0.0), 0.0)
    out = lim.apply(Drive(9.0, 1.0), 1.0)
    assert out.speed == 2.0 and out.steering == pytest.approx(0.3)
    out = lim.apply(Drive(-9.0, -1.0), 1.1)
    assert out.speed == -0.5
    assert out.steering == pytest.approx(0.2)  # 1 rad/s for 0.1 s


# --------------------------------------------------------------------- properties

NAMES = (TELEOP, SAFETY, NAVIGATION)
PRIO = {TELEOP: 100, SAFETY: 50, NAVIGATION: 10}
finite = st.floats(min_value=-20, max_value=20, allow_nan=False)
op = st.one_of(
    st.tuples(st.just("submit"), st.sampled_from(NAMES), finite, finite),
    st.tuples(st.just("gate"), st.sampled_from(NAMES), st.booleans()),
    st.tuples(st.just("advance"), st.floats(min_value=0.0, max_value=0.5)),
    st.tuples(st.just("estop"), st.booleans()),
)


class Model:
    """An independent model of liveness to check the arbiter against."""

    def __init__(self) -> None:
        self.stamp: dict[str, float] = {}
        self.gate = {TELEOP: False, SAFETY: True, NAVIGATION: False}
        self.estop = False

    def live(self, now: float) -> list[str]:
        return [n for n, s in self.stamp.items() if self.gate[n] and now - s <= 0.2]


@settings(max_examples=600, deadline=None)
@given(st.lists(op, min_size=1, max_size=60))
def test_property_arbiter_invariants(ops: list[tuple]) -> None:  # type: ignore[type-arg]
    limits = Limits(
        max_speed=3.0,
        max_reverse=1.0,
        max_steering=0.34,
        max_accel=3.5,
        max_decel=2.0,
        max_steering_rate=3.2,
    )
    arb = Arbiter.with_defaults(limits)
    model = Model()
    now = 0.0
    prev = Drive(0.0, 0.0)
    prev_t = 0.0
    for o in ops:
        if o[0] == "submit":
            arb.submit(o[1], Drive(o[2], o[3]), now)
            model.stamp[o[1]] = now
        elif o[0] == "gate":
            arb.set_gate(o[1], o[2], now, "prop")
            if not o[2] and model.gate[o[1]]:
                # Closing an open gate drops its command; a command submitted while
                # closed is newer than the closing and may win once it reopens.
                model.stamp.pop(o[1], None)
            model.gate[o[1]] = o[2]
        elif o[0] == "estop":
            arb.set_estop(o[1], now, "prop")
            model.estop = o[1]
        else:
            now += o[1]
        out = arb.output(now)
        live = [] if model.estop else model.live(now)
        if not live:
            # Nothing live, or every live input gated: explicit zero.
            assert out.active is None
            assert out.drive.speed == 0.0
        else:
            best = max(live, key=PRIO.__getitem__)
            # A lower input never wins while a higher live one exists; an expired one never wins.
            assert out.active == best
        # The limits are never exceeded.
        dt = now - prev_t
        assert -limits.max_reverse <= out.drive.speed <= limits.max_speed
        assert abs(out.drive.steering) <= limits.max_steering + 1e-12
        assert abs(out.drive.steering - prev.steering) <= limits.max_steering_rate * dt + 1e-9
        if not (out.urgent and out.drive.speed == 0.0):
            rate = max(limits.max_accel, limits.max_decel)
            assert abs(out.drive.speed - prev.speed) <= rate * dt + 1e-9
            if abs(out.drive.speed) > abs(prev.speed) and out.drive.speed * prev.speed >= 0:
                assert abs(out.drive.speed) - abs(prev.speed) <= limits.max_accel * dt + 1e-9
        prev, prev_t = out.drive, now


@settings(max_examples=500, deadline=None)
@given(
    st.lists(
        st.tuples(finite, finite, st.floats(min_value=0, max_value=0.3), st.booleans()), max_size=80
    )
)
def test_property_limiter_bounds(cmds: list[tuple[float, float, float, bool]]) -> None:
    limits = Limits(
        max_speed=2.0,
        max_reverse=0.7,
        max_steering=0.3,
        max_accel=3.0,
        max_decel=1.5,
        max_steering_rate=2.0,
    )
    lim = OutputLimiter(limits)
    now, prev = 0.0, Drive(0.0, 0.0)
    for speed, steer, dt, urgent in cmds:
        now += dt
        out = lim.apply(Drive(speed, steer), now, urgent=urgent)
        assert -0.7 <= out.speed <= 2.0 and abs(out.steering) <= 0.3 + 1e-12
        assert abs(out.steering - prev.steering) <= 2.0 * dt + 1e-9
        if urgent and min(max(speed, -0.7), 2.0) == 0.0:
            assert out.speed == 0.0
        else:
            assert abs(out.speed - prev.speed) <= 3.0 * dt + 1e-9
        prev = out


def test_withdraw_hands_back_at_once() -> None:
    arb = Arbiter.with_defaults(WIDE)
    open_all(arb)
    arb.submit(NAVIGATION, Drive(1.0, 0.0), 0.0)
    arb.submit(SAFETY, Drive(0.0, 0.0), 0.0)
    assert arb.output(0.01).active == SAFETY
    arb.submit(NAVIGATION, Drive(1.0, 0.0), 0.05)
    assert arb.withdraw(SAFETY) and not arb.withdraw(SAFETY)
    assert arb.output(0.05).active == NAVIGATION  # not 0.2 s later, when it would expire
    assert arb.transitions[-1].reason == "withdrawn"
