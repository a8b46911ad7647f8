"""The control cycle's steps, typed: what replay needs besides the raw packets.

Each step the cycle takes (a follower scan, a safety scan, an output tick, a teleop
action, ...) is numbered (``op``) and described by one frozen dataclass here. The
recording writes them to ``/control/steps`` with :func:`step_to_json` and replay reads
them back with :func:`step_from_json`; ``STEP_SCHEMA`` (the channel's JSON schema) is
generated from the same classes, so the three cannot disagree. An output is numbered
like a step but recorded on ``/arbiter/output``: :class:`OutputStep`.

JSON has no NaN: a non-finite float is written as ``null`` and read back as NaN.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NoReturn, TypeAlias

if sys.version_info >= (3, 11):
    from typing import assert_never
else:  # pragma: no cover - Python 3.10

    def assert_never(value: NoReturn) -> NoReturn:
        """mypy proves this unreachable in an exhaustive ``match``; at run time it raises."""
        raise AssertionError(f"unhandled step: {value!r}")


class StepError(ValueError):
    """A recorded step cannot be read (the message says which and why)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SideStep:
    """The follower handled the scan ``(sector, seq)`` (its newest point at ``stamp``)."""

    KIND: ClassVar[str] = "side"
    t: float
    op: int
    sector: str | None = None
    seq: int
    stamp: float = math.nan


@dataclass(frozen=True, slots=True, kw_only=True)
class ConeStep:
    """Safety handled the scan ``(sector, seq)`` with the measured speed it was given."""

    KIND: ClassVar[str] = "cone"
    t: float
    op: int
    sector: str | None = None
    seq: int
    stamp: float = math.nan
    measured_speed: float = math.nan  # m/s from the VESC's telemetry; NaN: none
    speed_fresh: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class TickStep:
    """The output loop's tick: the assembler's timeout poll and safety's stale check."""

    KIND: ClassVar[str] = "tick"
    t: float
    op: int
    packets: int  # how many packets the assembler had been given when it was polled


@dataclass(frozen=True, slots=True, kw_only=True)
class CheckStep:
    """Safety's stale check before a joystick-driven output (no assembler poll)."""

    KIND: ClassVar[str] = "check"
    t: float
    op: int


@dataclass(frozen=True, slots=True, kw_only=True)
class SubmitStep:
    """Teleop submitted a command to arbiter input ``input``."""

    KIND: ClassVar[str] = "submit"
    t: float
    op: int
    input: str
    speed: float
    steering: float


@dataclass(frozen=True, slots=True, kw_only=True)
class GateStep:
    """Teleop opened or closed the gate of arbiter input ``input``."""

    KIND: ClassVar[str] = "gate"
    t: float
    op: int
    input: str
    enabled: bool
    reason: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class EstopStep:
    """Teleop latched or released the e-stop."""

    KIND: ClassVar[str] = "estop"
    t: float
    op: int
    active: bool
    reason: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class BatchStep:
    """Packets ``first .. first+count-1`` were fed to the assembler in one call.

    It takes no step number of its own: ``op`` is the last one given out before it.
    """

    KIND: ClassVar[str] = "batch"
    t: float
    op: int
    first: int
    count: int


Step: TypeAlias = (
    SideStep | ConeStep | TickStep | CheckStep | SubmitStep | GateStep | EstopStep | BatchStep
)

STEP_TYPES: tuple[type[Step], ...] = typing.get_args(Step)
_BY_KIND: dict[str, type[Step]] = {cls.KIND: cls for cls in STEP_TYPES}
STEP_KINDS = frozenset(_BY_KIND)


@dataclass(frozen=True, slots=True, kw_only=True)
class OutputStep:
    """One output: the arbiter's command at ``t``, numbered like the steps (``/arbiter/output``).

    ``cause`` is ``side``, ``cone``, ``tick`` or ``joystick``; ``seq`` the causing scan's;
    ``sent`` False when no frame was written: the transport dropped it, or (``held``) the
    VESC already had this command and its re-send was not yet due.
    """

    t: float
    op: int
    speed: float
    steering: float
    active: str | None
    cause: str | None = None
    seq: int | None = None
    sent: bool = True
    held: bool = False


# --------------------------------------------------------------------------- JSON


def _json_value(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


_FIELD_NAMES: dict[type[Any], tuple[str, ...]] = {
    cls: tuple(f.name for f in dataclasses.fields(cls)) for cls in (*STEP_TYPES, OutputStep)
}


def _to_json(obj: Any) -> dict[str, Any]:
    return {name: _json_value(getattr(obj, name)) for name in _FIELD_NAMES[type(obj)]}


def step_to_json(step: Step) -> dict[str, Any]:
    """The step as a JSON-able dict: ``kind`` and its fields (non-finite floats as None)."""
    return {"kind": step.KIND, **_to_json(step)}


def output_to_json(output: OutputStep) -> dict[str, Any]:
    """The output as a JSON-able dict (the ``/arbiter/output`` message)."""
    return _to_json(output)


def _hints(cls: type[Any]) -> dict[str, Any]:
    return {
        name: hint
        for name, hint in typing.get_type_hints(cls).items()
        if typing.get_origin(hint) is not ClassVar
    }


_FIELD_HINTS: dict[type[Any], dict[str, Any]] = {
    cls: _hints(cls) for cls in (*STEP_TYPES, OutputStep)
}


def _read(name: str, hint: Any, d: Mapping[str, Any], default: Any) -> Any:
    value = d.get(name, default)
    if value is dataclasses.MISSING:
        raise StepError(f"a {d.get('kind', 'output')!r} step has no {name!r}: {dict(d)}")
    optional = type(None) in typing.get_args(hint)
    if value is None:
        if hint is float:
            return math.nan
        if optional:
            return None
        raise StepError(f"a {d.get('kind', 'output')!r} step has {name}=null: {dict(d)}")
    base = next((a for a in typing.get_args(hint) if a is not type(None)), hint)
    try:
        return base(value)
    except (TypeError, ValueError) as exc:
        raise StepError(f"a {d.get('kind', 'output')!r} step has a bad {name}: {value!r}") from exc


def _from_json(cls: type[Any], d: Mapping[str, Any]) -> Any:
    hints = _FIELD_HINTS[cls]
    return cls(
        **{f.name: _read(f.name, hints[f.name], d, f.default) for f in dataclasses.fields(cls)}
    )


def step_from_json(d: Mapping[str, Any]) -> Step:
    """The step a :func:`step_to_json` dict describes; :class:`StepError` if it cannot be read."""
    kind = d.get("kind")
    cls = _BY_KIND.get(str(kind))
    if cls is None:
        raise StepError(f"unknown step kind {kind!r}")
    step: Step = _from_json(cls, d)
    return step


def output_from_json(d: Mapping[str, Any]) -> OutputStep:
    """The output an ``/arbiter/output`` message describes; :class:`StepError` if unreadable."""
    out: OutputStep = _from_json(OutputStep, d)
    return out


# --------------------------------------------------------------------------- schema


def _json_type(hint: Any) -> list[str]:
    args = typing.get_args(hint) or (hint,)
    names = {float: "number", int: "integer", bool: "boolean", str: "string"}
    out = [names[a] for a in args if a is not type(None)]
    if float in args or type(None) in args:
        out.append("null")  # a NaN float is written as null
    return out


def step_schema() -> dict[str, Any]:
    """The JSON schema of ``/control/steps``, from the step classes."""
    one_of = []
    for cls in STEP_TYPES:
        hints = _FIELD_HINTS[cls]
        props: dict[str, Any] = {"kind": {"const": cls.KIND}}
        for f in dataclasses.fields(cls):
            props[f.name] = {"type": _json_type(hints[f.name])}
        required = [
            "kind",
            *(f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING),
        ]
        one_of.append(
            {"title": cls.__name__, "description": (cls.__doc__ or "").strip().split("\n")[0]}
            | {"type": "object", "properties": props, "required": required}
        )
    return {
        "title": "racecar.ControlStep",
        "type": "object",
        "properties": {
            "t": {"type": "number", "description": "process clock (monotonic), s"},
            "op": {"type": "integer", "description": "order of the control cycle's steps"},
            "kind": {"type": "string", "enum": [cls.KIND for cls in STEP_TYPES]},
        },
        "required": ["t", "op", "kind"],
        "oneOf": one_of,
        "additionalProperties": True,
    }
