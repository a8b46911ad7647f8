"""The issue's goals, the readable table and the JSON document of ``racecar bench``."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: The keys the JSON document always has (issue 11), in table order.
REQUIRED_KEYS: tuple[str, ...] = (
    "decode_pkts_per_s",
    "decode_pkts_per_s_per_packet",
    "velodyne_decoder_pkts_per_s",
    "decode_ratio_vs_velodyne_decoder",
    "latency_scan_to_vesc_ms",
    "latency_hil_ms",
    "data_age_ms",
    "loop_lateness_ms",
    "cpu_percent_one_core",
    "rss_mb",
    "vesc_encode_us",
    "vesc_unframe_us",
    "machine",
)

#: Extra keys (documented in docs/performance.md).
EXTRA_KEYS: tuple[str, ...] = (
    "latency_scan_to_vesc_ms_recording",
    "latency_hil_ms_recording",
    "loop_lateness_ms_recording",
    "latency_scan_to_vesc_ms_uvloop",
    "latency_hil_ms_uvloop",
    "loop_lateness_ms_uvloop",
    "cpu_packets_per_s",
    "velodyne_decoder_paths",
    "decode_batch_packets",
    "decode_3d_pkts_per_s",
    "decode_3d_ratio_vs_velodyne_decoder",
    "pinned_cpu",
    "latency_scan_to_vesc_ms_pinned",
    "latency_hil_ms_pinned",
    "loop_lateness_ms_pinned",
    "cpu_percent_one_core_pinned",
)


@dataclass(frozen=True)
class Goal:
    """One goal of the issue: ``path`` into the figures, ``<=`` or ``>=`` ``limit``."""

    path: str
    op: str
    limit: float
    text: str

    def check(self, figures: dict[str, Any]) -> tuple[float | None, bool | None]:
        """The figure and whether it meets the goal (None, None when it is missing)."""
        value = lookup(figures, self.path)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            return None, None
        ok = value <= self.limit if self.op == "<=" else value >= self.limit
        return float(value), ok


GOALS: tuple[Goal, ...] = (
    Goal("latency_scan_to_vesc_ms.p50", "<=", 0.5, "scan -> VESC p50 <= 0.5 ms"),
    Goal("latency_scan_to_vesc_ms.p99", "<=", 2.0, "scan -> VESC p99 <= 2 ms"),
    Goal("latency_hil_ms.p99", "<=", 3.0, "HIL p99 <= 3 ms"),
    Goal("data_age_ms.sector.mean", "<=", 40.0, "mean data age <= 40 ms (sector)"),
    Goal("decode_ratio_vs_velodyne_decoder", ">=", 5.0, "decode ratio vs velodyne-decoder >= 5"),
    Goal("loop_lateness_ms.p99", "<=", 2.0, "loop lateness p99 <= 2 ms"),
    Goal("cpu_percent_one_core.single", "<=", 10.0, "CPU <= 10 % of a core (single)"),
    Goal("cpu_percent_one_core.dual", "<=", 15.0, "CPU <= 15 % of a core (dual)"),
    Goal("rss_mb", "<=", 100.0, "RSS <= 100 MB"),
)


def lookup(figures: dict[str, Any], path: str) -> Any:
    """``figures["a"]["b"]`` for ``"a.b"``; None when any part is missing."""
    cur: Any = figures
    for part in path.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return None
        cur = cur[part]
    return cur


def nulls(value: Any, path: str = "") -> list[str]:
    """Dotted paths of every None in ``value`` (dicts searched recursively)."""
    if value is None:
        return [path]
    if isinstance(value, dict):
        out: list[str] = []
        for k, v in value.items():
            out += nulls(v, f"{path}.{k}" if path else str(k))
        return out
    return []


def unexplained_nulls(doc: dict[str, Any]) -> list[str]:
    """Nulls among the figures that no entry of ``null_reasons`` explains.

    A reason for ``a`` explains every null under ``a`` (``a.b``, ``a.b.c``).
    """
    reasons: dict[str, str] = doc.get("null_reasons", {})
    missing = []
    for key in (*REQUIRED_KEYS, *EXTRA_KEYS):
        if key in EXTRA_KEYS and key not in doc:
            continue  # extra keys are optional; a missing required key counts as null
        for p in nulls(doc.get(key), key):
            parts = p.split(".")
            if not any(".".join(parts[:i]) in reasons for i in range(1, len(parts) + 1)):
                missing.append(p)
    return missing


# ---------------------------------------------------------------------- table


def _num(x: Any, digits: int = 3) -> str:
    if x is None:
        return "null"
    if isinstance(x, float):
        if abs(x) >= 1000:
            return f"{x:,.0f}"
        return f"{x:.{digits}g}" if abs(x) < 1 else f"{x:.{digits + 1}g}"
    return str(x)


def _hist(h: Any, unit: str = "ms") -> str:
    if not isinstance(h, dict):
        return "null"
    parts = [f"p50 {_num(h.get('p50'))}", f"p99 {_num(h.get('p99'))}", f"max {_num(h.get('max'))}"]
    if "mean" in h:
        parts.insert(0, f"mean {_num(h.get('mean'))}")
    s = " / ".join(parts) + f" {unit}"
    if "n" in h:
        s += f" (n={h['n']})"
    return s


def _rows(figs: dict[str, Any]) -> list[tuple[str, str, list[str]]]:
    """(figure, value text, goal paths) in display order."""
    cpu = figs.get("cpu_percent_one_core") or {}
    rate = figs.get("cpu_packets_per_s") or {}
    age = figs.get("data_age_ms") or {}

    def cpu_text(mode: str) -> str:
        v = cpu.get(mode) if isinstance(cpu, dict) else None
        r = rate.get(mode) if isinstance(rate, dict) else None
        return f"{_num(v)} %" + (f" at {_num(r)} pkt/s" if r is not None else "")

    rows: list[tuple[str, str, list[str]]] = [
        ("decode, batched (pkt/s)", _num(figs.get("decode_pkts_per_s")), []),
        ("decode, per packet (pkt/s)", _num(figs.get("decode_pkts_per_s_per_packet")), []),
        ("velodyne-decoder (pkt/s)", _num(figs.get("velodyne_decoder_pkts_per_s")), []),
        (
            "decode ratio vs velodyne-decoder",
            _num(figs.get("decode_ratio_vs_velodyne_decoder")),
            ["decode_ratio_vs_velodyne_decoder"],
        ),
        ("decode to 3-D points, ours (pkt/s)", _num(figs.get("decode_3d_pkts_per_s")), []),
        (
            "3-D ratio vs velodyne-decoder scan",
            _num(figs.get("decode_3d_ratio_vs_velodyne_decoder")),
            [],
        ),
        (
            "scan -> VESC, in-process",
            _hist(figs.get("latency_scan_to_vesc_ms")),
            ["latency_scan_to_vesc_ms.p50", "latency_scan_to_vesc_ms.p99"],
        ),
        ("HIL lidar -> sim VESC", _hist(figs.get("latency_hil_ms")), ["latency_hil_ms.p99"]),
        (
            "data age, sector trigger",
            _hist(age.get("sector") if isinstance(age, dict) else None),
            ["data_age_ms.sector.mean"],
        ),
        (
            "data age, full rotation",
            _hist(age.get("full_rotation") if isinstance(age, dict) else None),
            [],
        ),
        ("output loop lateness", _hist(figs.get("loop_lateness_ms")), ["loop_lateness_ms.p99"]),
        ("CPU, single return", cpu_text("single"), ["cpu_percent_one_core.single"]),
        ("CPU, dual return", cpu_text("dual"), ["cpu_percent_one_core.dual"]),
        ("peak RSS (MB)", _num(figs.get("rss_mb")), ["rss_mb"]),
        ("VESC encode (us/op)", _num(figs.get("vesc_encode_us")), []),
        ("VESC unframe (us/op)", _num(figs.get("vesc_unframe_us")), []),
        (
            "scan -> VESC, recording on",
            _hist(figs.get("latency_scan_to_vesc_ms_recording")),
            [],
        ),
        ("HIL, recording on", _hist(figs.get("latency_hil_ms_recording")), []),
    ]
    pinned = figs.get("pinned_cpu")
    if pinned is not None:
        pcpu = figs.get("cpu_percent_one_core_pinned") or {}
        rows += [
            (
                f"scan -> VESC, pinned to CPU {pinned}",
                _hist(figs.get("latency_scan_to_vesc_ms_pinned")),
                [],
            ),
            ("HIL, pinned", _hist(figs.get("latency_hil_ms_pinned")), []),
            ("loop lateness, pinned", _hist(figs.get("loop_lateness_ms_pinned")), []),
            ("CPU, single return, pinned", f"{_num(pcpu.get('single'))} %", []),
            ("CPU, dual return, pinned", f"{_num(pcpu.get('dual'))} %", []),
        ]
    if figs.get("latency_scan_to_vesc_ms_uvloop") is not None:
        rows += [
            ("scan -> VESC, uvloop", _hist(figs.get("latency_scan_to_vesc_ms_uvloop")), []),
            ("HIL, uvloop", _hist(figs.get("latency_hil_ms_uvloop")), []),
            ("loop lateness, uvloop", _hist(figs.get("loop_lateness_ms_uvloop")), []),
        ]
    return rows


def table(doc: dict[str, Any]) -> str:
    """The readable table: each figure, its goal and whether the goal is met."""
    goals = {g.path: g for g in GOALS}
    lines = []
    width = 34
    lines.append(f"{'figure':{width}}  {'value':58}  goal")
    lines.append("-" * (width + 2 + 58 + 2 + 40))
    for name, value, paths in _rows(doc):
        verdicts = []
        for p in paths:
            g = goals[p]
            _v, ok = g.check(doc)
            mark = "n/a" if ok is None else "met" if ok else "MISSED"
            verdicts.append(f"{g.text}: {mark}")
        lines.append(f"{name:{width}}  {value:58}  {'; '.join(verdicts)}")
    m = doc.get("machine") or {}
    lines.append("")
    lines.append(
        f"machine: {m.get('cpu_model')}, {m.get('cores')} cores, {m.get('python')}, "
        f"load {m.get('loadavg_at_start')}"
    )
    met = sum(1 for g in GOALS if g.check(doc)[1] is True)
    missed = [g.text for g in GOALS if g.check(doc)[1] is False]
    lines.append(
        f"goals: {met} of {len(GOALS)} met" + (f"; missed: {', '.join(missed)}" if missed else "")
    )
    for note in doc.get("notes", []):
        lines.append(f"note: {note}")
    for key, why in doc.get("null_reasons", {}).items():
        lines.append(f"null: {key}: {why}")
    return "\n".join(lines)


def goal_list(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """The goals with their figures, for the JSON document."""
    out = []
    for g in GOALS:
        value, ok = g.check(doc)
        out.append({"figure": g.path, "goal": f"{g.op} {g.limit:g}", "value": value, "met": ok})
    return out


def write_json(doc: dict[str, Any], path: Path, default: Callable[[Any], Any] = str) -> None:
    """Write the document (no NaN: every missing figure is null with a reason)."""
    path.write_text(json.dumps(doc, indent=2, allow_nan=False, default=default) + "\n")
