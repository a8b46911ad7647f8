"""The joydev codec and the joystick state: pure, no I/O."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.joystick import (
    JS_EVENT,
    JS_EVENT_AXIS,
    JS_EVENT_BUTTON,
    JS_EVENT_INIT,
    JoystickState,
    JsDecoder,
    JsEvent,
    axis_raw,
    encode_event,
    normalise_axis,
)

LB, RB = 4, 5


def button(n: int, value: int, *, init: bool = False, t: int = 0) -> JsEvent:
    return JsEvent(t, value, JS_EVENT_BUTTON | (JS_EVENT_INIT if init else 0), n)


def axis(n: int, value: int, *, init: bool = False, t: int = 0) -> JsEvent:
    return JsEvent(t, value, JS_EVENT_AXIS | (JS_EVENT_INIT if init else 0), n)


# --------------------------------------------------------------------------- codec


def test_wire_layout_matches_struct_js_event() -> None:
    assert JS_EVENT.size == 8
    # time 0x01020304 ms, value -2, type axis|init, number 3: little-endian <IhBB
    data = encode_event(0x01020304, -2, JS_EVENT_AXIS | JS_EVENT_INIT, 3)
    assert data == bytes([0x04, 0x03, 0x02, 0x01, 0xFE, 0xFF, 0x82, 0x03])
    (ev,) = JsDecoder().feed(data)
    assert ev == JsEvent(0x01020304, -2, 0x82, 3)
    assert ev.is_init and ev.is_axis and not ev.is_button
    assert ev.kind == JS_EVENT_AXIS


def test_time_wraps_like_the_kernel_u32() -> None:
    (ev,) = JsDecoder().feed(encode_event(2**32 + 5, 1, JS_EVENT_BUTTON, 0))
    assert ev.time_ms == 5


@pytest.mark.parametrize(
    ("raw", "expected"),
    [(0, 0.0), (32767, 1.0), (-32767, -1.0), (-32768, -1.0), (16384, 16384 / 32767)],
)
def test_axis_normalisation(raw: int, expected: float) -> None:
    assert normalise_axis(raw) == pytest.approx(expected)
    assert -1.0 <= normalise_axis(raw) <= 1.0


@given(st.integers(-32768, 32767))
@settings(max_examples=200)
def test_axis_normalisation_round_trips(raw: int) -> None:
    value = normalise_axis(raw)
    assert -1.0 <= value <= 1.0
    assert axis_raw(value) == max(raw, -32767)


events = st.builds(
    JsEvent,
    st.integers(0, 2**32 - 1),
    st.integers(-32768, 32767),
    st.sampled_from([0x01, 0x02, 0x81, 0x82]),
    st.integers(0, 255),
)


@given(st.lists(events, max_size=30), st.lists(st.integers(0, 300), max_size=12))
@settings(max_examples=200)
def test_torn_reads_are_reassembled(evs: list[JsEvent], cuts: list[int]) -> None:
    stream = b"".join(encode_event(e.time_ms, e.value, e.type, e.number) for e in evs)
    bounds = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    dec = JsDecoder()
    out: list[JsEvent] = []
    for a, b in itertools.pairwise(bounds):
        out += dec.feed(stream[a:b])
        assert dec.pending == b % 8
    assert out == evs
    assert dec.pending == 0
    assert dec.events == len(evs)


def test_half_an_event_waits_for_the_rest() -> None:
    data = encode_event(7, 1, JS_EVENT_BUTTON, RB)
    dec = JsDecoder()
    assert dec.feed(data[:3]) == []
    assert dec.pending == 3
    assert dec.feed(data[3:]) == [JsEvent(7, 1, JS_EVENT_BUTTON, RB)]
    dec.feed(data[:5])
    dec.reset()
    assert dec.pending == 0
    assert dec.feed(data) == [JsEvent(7, 1, JS_EVENT_BUTTON, RB)]


# --------------------------------------------------------------------------- state


def connected_state(*init: JsEvent) -> JoystickState:
    s = JoystickState()
    s.connect(0.0)
    for ev in init:
        s.apply(ev, 0.0)
    return s


def test_init_burst_sets_state_but_presses_nothing() -> None:
    s = connected_state(
        button(LB, 0, init=True), button(RB, 1, init=True), axis(1, -32767, init=True)
    )
    assert s.connected and s.generation == 1
    assert s.button(RB) and not s.button(LB)
    assert not s.fresh(RB), "a button held in the INIT burst is not a fresh press"
    assert s.press_count(RB) == 0
    assert s.axis(1) == -1.0
    assert s.axis(9) == 0.0 and not s.button(9)  # unknown numbers read as released / centred


def test_live_press_is_fresh_and_release_clears_it() -> None:
    s = connected_state(button(RB, 0, init=True))
    assert s.apply(button(RB, 1), 1.0)
    assert s.fresh(RB) and s.press_count(RB) == 1
    assert s.held == (RB,)
    assert s.apply(button(RB, 0), 2.0)
    assert not s.fresh(RB) and not s.button(RB)
    assert s.last_event == 2.0


def test_repeated_live_press_of_an_init_held_button_is_not_fresh() -> None:
    # joydev never repeats a value, but a stand-in might: no release, so no new press.
    s = connected_state(button(RB, 1, init=True))
    assert not s.apply(button(RB, 1), 1.0)
    assert not s.fresh(RB) and s.press_count(RB) == 0


def test_disconnect_releases_everything_and_reconnect_is_a_new_generation() -> None:
    s = connected_state(button(RB, 0, init=True), axis(3, 20000, init=True))
    s.apply(button(RB, 1), 1.0)
    s.apply(button(LB, 1), 1.0)
    s.disconnect(2.0)
    assert not s.connected
    assert not s.button(RB) and not s.button(LB) and not s.fresh(RB)
    assert s.axis(3) == 0.0
    s.connect(3.0)
    s.apply(button(RB, 1, init=True), 3.0)
    assert s.generation == 2 and s.button(RB) and not s.fresh(RB)
    s.apply(button(RB, 0), 4.0)
    s.apply(button(RB, 1), 5.0)
    assert s.fresh(RB) and s.press_count(RB) == 2


def test_init_after_live_events_is_a_silent_reconnect() -> None:
    s = connected_state(button(RB, 0, init=True))
    s.apply(button(RB, 1), 1.0)
    assert s.fresh(RB)
    s.apply(button(RB, 1, init=True), 2.0)  # a new INIT burst: the stream restarted
    assert s.generation == 2
    assert s.button(RB) and not s.fresh(RB)


def test_unknown_event_types_are_counted_and_ignored() -> None:
    s = connected_state()
    assert not s.apply(JsEvent(0, 1, 0x04, 0), 1.0)
    assert s.unknown_events == 1 and s.buttons == {} and s.axes == {}
