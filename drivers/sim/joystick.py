"""The simulated joystick: a FIFO that speaks joydev's ``js_event`` bytes.

The runtime opens the FIFO as its joystick device (``[joystick] device``),
exactly as it opens ``/dev/input/js0``; ``ScriptedJoystick`` holds the writing
end and plays a script of pad actions at given times. Like joydev, every
(re)open starts with an INIT burst (one event per button, then per axis, with
the 0x80 flag) that reports the pad's current state.

- **Unplug** closes the writer: the reader sees EOF (a FIFO cannot produce
  ``ENODEV``; tests inject that with a fake reader).
- **Replug** reopens the writer and sends a fresh INIT burst, which includes
  any button that was held across the unplug, so the runtime must see it as
  held but not freshly pressed.
- A FIFO opened for writing with ``O_NONBLOCK`` fails with ``ENXIO`` until a
  reader has it open, so opening retries; either process may start first.
- If the reader goes away while plugged (it closed the FIFO after an error,
  or the runtime restarted), the writer notices (``POLLERR``), reopens once
  a reader is back and sends the INIT burst again, as joydev does at every
  open.

Script format (``parse_script``)
--------------------------------
A script is a list of steps; times are seconds after the first connect (the
first successful open of the writer), so steps are not lost while the
runtime is still starting. Steps are sorted by time (stable for equal times).
Each step is one of::

    (t, "hold", BUTTON)             press and keep held   (alias "down")
    (t, "release", BUTTON)          let go                (alias "up")
    (t, "tap", BUTTON[, duration])  hold, then release after duration, default 0.1 s
                                    (alias "press")
    (t, "axis", AXIS, value)        set an axis, value in -1..1, joydev's sign
    (t, "unplug")                   close the writer (EOF on the reader)
    (t, "replug")                   reopen and send the INIT burst

BUTTON is a number or an F710 (XInput) name: A B X Y LB RB BACK START GUIDE
LS RS. AXIS is a number or LX LY LT RX RY RT DX DY. Axis signs are joydev's
raw ones: left stick *up* is LY = -1 (forward), right stick *right* is
RX = +1 (a right turn).

The same steps are accepted as Python tuples, TOML arrays
(``script = [[0.5, "hold", "RB"], [3.0, "axis", "LY", -0.5]]``), TOML tables
(``{t = 0.5, action = "hold", button = "RB"}``, ``{t = 3, action = "axis",
axis = "LY", value = -0.5}``, ``{t = 1, action = "tap", button = "B",
duration = 0.2}``), or one string for a command line, steps separated by
``;`` or newlines and fields by spaces: ``"0.5 hold RB; 3 axis LY -0.5;
10 release RB; 12 unplug; 13 replug"``.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import stat
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import anyio
import structlog
from anyio.abc import TaskStatus

from drivers.joystick import (
    F710_AXIS_NAMES,
    F710_BUTTON_NAMES,
    JS_EVENT_AXIS,
    JS_EVENT_BUTTON,
    JS_EVENT_INIT,
    axis_raw,
    encode_event,
)

log = structlog.get_logger(__name__)

BUTTONS: dict[str, int] = {name: n for n, name in F710_BUTTON_NAMES.items()} | {"LOGITECH": 8}
"""Button numbers of the F710 in XInput mode by name, in joydev's order."""

AXES: dict[str, int] = {name: n for n, name in F710_AXIS_NAMES.items()}
"""Axis numbers of the F710 in XInput mode by name, in joydev's order."""

F710_BUTTONS = 11
F710_AXES = 8

_ACTIONS = {
    "hold": "hold",
    "down": "hold",
    "release": "release",
    "up": "release",
    "tap": "tap",
    "press": "tap",
    "axis": "axis",
    "unplug": "unplug",
    "replug": "replug",
}
DEFAULT_TAP = 0.1


@dataclass(frozen=True)
class Step:
    """One scripted action. ``target`` is a button or axis number; ``value`` an axis value."""

    t: float
    action: str  # "hold" | "release" | "axis" | "unplug" | "replug" (taps are expanded)
    target: int | None = None
    value: float = 0.0


def _number(name: object, table: Mapping[str, int], what: str) -> int:
    if isinstance(name, bool):
        raise ValueError(f"{what} must be a number or one of {sorted(table)}, got {name!r}")
    if isinstance(name, int):
        if name < 0 or name > 255:
            raise ValueError(f"{what} number must be 0..255, got {name}")
        return name
    if isinstance(name, str):
        key = name.strip().upper()
        if key in table:
            return table[key]
        if key.isdigit():
            return _number(int(key), table, what)
    raise ValueError(f"{what} must be a number or one of {sorted(table)}, got {name!r}")


def _float(v: object, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise ValueError(f"{what} must be a number, got {v!r}")
    try:
        f = float(v)
    except ValueError:
        raise ValueError(f"{what} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{what} must be finite, got {v!r}")
    return f


def _step(fields: Sequence[object], where: str) -> list[Step]:
    if len(fields) < 2:
        raise ValueError(f"{where}: a step is (t, action, ...), got {list(fields)!r}")
    t = _float(fields[0], f"{where}: time")
    if t < 0:
        raise ValueError(f"{where}: time must be >= 0 s, got {t}")
    raw_action = str(fields[1]).strip().lower()
    action = _ACTIONS.get(raw_action)
    if action is None:
        raise ValueError(f"{where}: unknown action {fields[1]!r}; allowed: {sorted(_ACTIONS)}")
    args = list(fields[2:])
    if action in ("hold", "release"):
        if len(args) != 1:
            raise ValueError(f"{where}: {raw_action} takes one button, got {args!r}")
        return [Step(t, action, _number(args[0], BUTTONS, f"{where}: button"))]
    if action == "tap":
        if len(args) not in (1, 2):
            raise ValueError(f"{where}: tap takes a button and an optional duration, got {args!r}")
        button = _number(args[0], BUTTONS, f"{where}: button")
        duration = _float(args[1], f"{where}: duration") if len(args) == 2 else DEFAULT_TAP
        if duration <= 0:
            raise ValueError(f"{where}: tap duration must be > 0 s, got {duration}")
        return [Step(t, "hold", button), Step(t + duration, "release", button)]
    if action == "axis":
        if len(args) != 2:
            raise ValueError(f"{where}: axis takes an axis and a value, got {args!r}")
        value = _float(args[1], f"{where}: axis value")
        if not -1.0 <= value <= 1.0:
            raise ValueError(f"{where}: axis value must be in -1..1, got {value}")
        return [Step(t, "axis", _number(args[0], AXES, f"{where}: axis"), value)]
    if args:
        raise ValueError(f"{where}: {action} takes no argument, got {args!r}")
    return [Step(t, action)]


def _from_mapping(m: Mapping[str, Any], where: str) -> list[Step]:
    allowed = {"t", "action", "button", "axis", "value", "duration"}
    unknown = set(m) - allowed
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    if "t" not in m or "action" not in m:
        raise ValueError(f"{where}: a step needs 't' and 'action'")
    fields: list[object] = [m["t"], m["action"]]
    action = _ACTIONS.get(str(m["action"]).strip().lower())
    if action == "axis":
        fields += [m.get("axis"), m.get("value")]
    elif action in ("hold", "release", "tap"):
        fields.append(m.get("button"))
        if "duration" in m:
            fields.append(m["duration"])
    return _step(fields, where)


def parse_script(script: str | Sequence[Sequence[object] | Mapping[str, Any]]) -> list[Step]:
    """Parse a script (string, tuples/lists or tables; see the module doc) into sorted steps.

    Raises ``ValueError`` naming the step and what is allowed.
    """
    steps: list[Step] = []
    if isinstance(script, str):
        chunks = [c.strip() for part in script.splitlines() for c in part.split(";")]
        for i, chunk in enumerate(c for c in chunks if c):
            steps += _step(chunk.split(), f"step {i + 1} ({chunk!r})")
    else:
        for i, item in enumerate(script):
            where = f"step {i + 1}"
            if isinstance(item, Mapping):
                steps += _from_mapping(item, where)
            elif isinstance(item, (str, bytes)) or not isinstance(item, Sequence):
                raise ValueError(
                    f"{where}: a step is a list (t, action, ...) or a table, got {item!r}"
                )
            else:
                steps += _step(list(item), where)
    return sorted(steps, key=lambda s: s.t)


# --------------------------------------------------------------------------- the pad


class ScriptedJoystick:
    """Writes joydev events into a FIFO, from a script and/or direct calls.

    ``await tg.start(pad.run)`` returns once the FIFO exists (it is created if
    missing and removed at the end if this object made it). ``run`` then
    connects (waiting for a reader), plays the script and keeps the FIFO open
    until cancelled; ``finished`` is set after the last step. The methods
    ``hold``/``release``/``set_axis``/``unplug``/``replug``/``write_raw`` drive
    the pad directly (tests use them); while unplugged, button and axis
    changes only change the state that the next INIT burst reports.
    """

    def __init__(
        self,
        path: str,
        script: str | Sequence[Sequence[object] | Mapping[str, Any]] = (),
        *,
        n_buttons: int = F710_BUTTONS,
        n_axes: int = F710_AXES,
        retry_interval: float = 0.01,
        clock: Callable[[], float] = anyio.current_time,
    ) -> None:
        self.path = path
        self.steps = parse_script(script)
        self.buttons = [False] * n_buttons
        self.axes = [0] * n_axes
        self.retry_interval = retry_interval
        self.finished = anyio.Event()
        self.connects = 0
        self.writes = 0
        self._clock = clock
        self._fd: int | None = None
        self._plugged = False
        self._created = False
        self._open_lock = anyio.Lock()

    @property
    def plugged(self) -> bool:
        """Whether the pad is plugged in (the writer is, or is being, opened)."""
        return self._plugged

    @property
    def connected(self) -> bool:
        """Whether the writer is open right now."""
        return self._fd is not None

    def _ms(self) -> int:
        return int(self._clock() * 1000.0)

    def ensure_fifo(self) -> None:
        """Create the FIFO if it is missing; refuse a path that is something else."""
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            os.mkfifo(self.path, 0o660)
            self._created = True
            return
        if not stat.S_ISFIFO(st.st_mode):
            raise ValueError(f"{self.path} exists and is not a FIFO")

    # ------------------------------------------------------------------ the link

    async def _open(self) -> None:
        """Open the writer, retrying ENXIO (no reader yet), then send the INIT burst."""
        opened = False
        # One opener at a time: the reader watch and a scripted replug may race.
        async with self._open_lock:
            while self._fd is None and self._plugged:
                try:
                    self._fd = os.open(self.path, os.O_WRONLY | os.O_NONBLOCK)
                    opened = True
                except OSError as exc:
                    if exc.errno != errno.ENXIO:
                        raise
                    await anyio.sleep(self.retry_interval)
        if not opened:
            return
        self.connects += 1
        log.info("sim.joystick.connected", path=self.path, connects=self.connects)
        await self._write(self.init_burst())

    def _close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def init_burst(self) -> bytes:
        """The INIT events joydev sends at open: every button, then every axis."""
        t = self._ms()
        out = [
            encode_event(t, int(b), JS_EVENT_BUTTON | JS_EVENT_INIT, n)
            for n, b in enumerate(self.buttons)
        ]
        out += [
            encode_event(t, v, JS_EVENT_AXIS | JS_EVENT_INIT, n) for n, v in enumerate(self.axes)
        ]
        return b"".join(out)

    async def _write(self, data: bytes) -> None:
        """Write all of ``data``; if the reader went away, reconnect (INIT carries the state)."""
        view = memoryview(data)
        while view and self._fd is not None:
            try:
                n = os.write(self._fd, view)
            except BlockingIOError:
                await anyio.wait_writable(self._fd)
                continue
            except BrokenPipeError:
                await self._reader_gone()
                return
            view = view[n:]
            self.writes += 1

    async def _reader_gone(self) -> None:
        log.info("sim.joystick.reader_gone", path=self.path)
        self._close()
        if self._plugged:
            await self._open()

    def _reader_absent(self) -> bool:
        if self._fd is None:
            return False
        p = select.poll()
        p.register(self._fd, 0)  # POLLERR and POLLHUP are always reported
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in p.poll(0))

    async def _watch_reader(self) -> None:
        # A FIFO writer has no "reader opened" notice; a closed reader shows as POLLERR.
        while True:
            await anyio.sleep(self.retry_interval)
            if self._plugged and self._reader_absent():
                await self._reader_gone()

    # ------------------------------------------------------------------ pad actions

    async def hold(self, button: int | str) -> None:
        """Press ``button`` and keep it held."""
        await self._button(_number(button, BUTTONS, "button"), True)

    async def release(self, button: int | str) -> None:
        """Let go of ``button``."""
        await self._button(_number(button, BUTTONS, "button"), False)

    async def _button(self, n: int, pressed: bool) -> None:
        self._grow(self.buttons, n, False)
        self.buttons[n] = pressed
        if self._fd is not None:
            await self._write(encode_event(self._ms(), int(pressed), JS_EVENT_BUTTON, n))

    async def set_axis(self, axis: int | str, value: float) -> None:
        """Move ``axis`` to ``value`` in -1..1 (joydev's sign: LY up is negative)."""
        n = _number(axis, AXES, "axis")
        self._grow(self.axes, n, 0)
        self.axes[n] = axis_raw(value)
        if self._fd is not None:
            await self._write(encode_event(self._ms(), self.axes[n], JS_EVENT_AXIS, n))

    @staticmethod
    def _grow(values: list[Any], n: int, fill: object) -> None:
        values.extend([fill] * (n + 1 - len(values)))

    async def unplug(self) -> None:
        """Pull the pad out: close the writer, so the reader sees EOF."""
        self._plugged = False
        self._close()
        log.info("sim.joystick.unplugged", path=self.path)

    async def replug(self) -> None:
        """Plug the pad back in: reopen (waiting for a reader) and send a fresh INIT burst."""
        self._close()
        self._plugged = True
        await self._open()

    async def write_raw(self, data: bytes) -> None:
        """Write bytes as they are (torn events, garbage) to the open writer."""
        if self._fd is None:
            raise RuntimeError("the simulated joystick is unplugged")
        await self._write(data)

    async def apply(self, step: Step) -> None:
        """Perform one scripted step now."""
        if step.action == "hold":
            assert step.target is not None
            await self._button(step.target, True)
        elif step.action == "release":
            assert step.target is not None
            await self._button(step.target, False)
        elif step.action == "axis":
            assert step.target is not None
            await self.set_axis(step.target, step.value)
        elif step.action == "unplug":
            await self.unplug()
        elif step.action == "replug":
            await self.replug()
        else:  # pragma: no cover - parse_script only makes the actions above
            raise ValueError(f"unknown step action {step.action!r}")

    # ------------------------------------------------------------------ the task

    async def run(self, *, task_status: TaskStatus[None] = anyio.TASK_STATUS_IGNORED) -> None:
        """Create the FIFO, connect, play the script, then hold the FIFO open until cancelled."""
        self.ensure_fifo()
        task_status.started()
        try:
            async with anyio.create_task_group() as tg:
                self._plugged = True
                await self._open()
                tg.start_soon(self._watch_reader)
                start = anyio.current_time()
                for step in self.steps:
                    await anyio.sleep_until(start + step.t)
                    await self.apply(step)
                self.finished.set()
                log.info("sim.joystick.script_done", steps=len(self.steps))
                await anyio.sleep_forever()
        finally:
            self._plugged = False
            self._close()
            if self._created:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
