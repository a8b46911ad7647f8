"""``racecar bench``: the smoke run (every key, numbers or explained nulls) and its parts.

No timing threshold is asserted anywhere: the figures are the benchmark's output.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_host.bench import report
from firmware_host.bench.latency import hil_latency

HIST_KEYS = ("p50", "p99", "max", "n")


def _numbers_or_null(value: Any) -> bool:
    if value is None:
        return True
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_numbers_or_null(v) for v in value.values())
    return False


@pytest.mark.hil
@pytest.mark.slow
def test_bench_quick_writes_every_key(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "firmware_host",
            "bench",
            "--quick",
            "--json",
            str(out),
            "--workdir",
            str(tmp_path / "work"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.exists(), proc.stdout + proc.stderr
    doc = json.loads(out.read_text())
    for key in report.REQUIRED_KEYS:
        assert key in doc, key
    for key in report.REQUIRED_KEYS + report.EXTRA_KEYS:
        if key == "machine":
            continue
        assert _numbers_or_null(doc[key]), (key, doc[key])
    assert report.unexplained_nulls(doc) == []
    for key in ("latency_scan_to_vesc_ms", "latency_hil_ms"):
        if doc[key] is not None:
            assert set(HIST_KEYS) <= set(doc[key]), key
    assert set(doc["data_age_ms"]) == {"sector", "full_rotation"}
    assert {"p50", "p99", "max"} <= set(doc["loop_lateness_ms"])
    assert set(doc["cpu_percent_one_core"]) == {"single", "dual"}
    m = doc["machine"]
    assert m["cpu_model"] and isinstance(m["cores"], int) and m["python"]
    assert doc["quick"] is True
    # The table goes to stdout with every goal's verdict.
    for goal in report.GOALS:
        assert goal.text in proc.stdout


def test_unexplained_nulls_are_found() -> None:
    doc: dict[str, Any] = {k: 1.0 for k in report.REQUIRED_KEYS}
    doc["latency_hil_ms"] = {"p50": None, "p99": None, "max": None, "n": 0}
    doc["null_reasons"] = {}
    assert report.unexplained_nulls(doc) == [
        "latency_hil_ms.p50",
        "latency_hil_ms.p99",
        "latency_hil_ms.max",
    ]
    doc["null_reasons"] = {"latency_hil_ms": "no frames"}
    assert report.unexplained_nulls(doc) == []


def test_goals_compare_the_right_way() -> None:
    figs: dict[str, Any] = {
        "latency_scan_to_vesc_ms": {"p50": 0.4, "p99": 2.5},
        "decode_ratio_vs_velodyne_decoder": 6.0,
        "rss_mb": None,
    }
    verdicts = {g.path: g.check(figs)[1] for g in report.GOALS}
    assert verdicts["latency_scan_to_vesc_ms.p50"] is True
    assert verdicts["latency_scan_to_vesc_ms.p99"] is False
    assert verdicts["decode_ratio_vs_velodyne_decoder"] is True
    assert verdicts["rss_mb"] is None


def test_hil_latency_pairs_each_frame_with_its_command_read(tmp_path: Path) -> None:
    timing = tmp_path / "t.npz"
    # Commands 0, 1 and 2 read (motor and servo frame each) in wire order; command 1's
    # read (1.0125) comes before its write returned, which a match by time would miss.
    np.savez(
        timing,
        send_ts=np.array([100, 200, 300], dtype=np.int64),
        send_t=np.array([1.000, 1.010, 1.020]),
        cmd_t=np.array([1.0035, 1.0035, 1.0125, 1.0126, 1.0300, 1.0301]),
    )
    # (sensor ts, output computed, command number); packet 999 was never sent.
    frames = [(100, 1.002, 0), (200, 1.012, 1), (300, 1.025, 2), (999, 1.026, 2)]
    values, unmatched, by_number = hil_latency(frames, timing)
    assert by_number and unmatched == 1
    assert np.allclose(values, [0.0035, 0.0025, 0.010])
    # A read earlier than its output: the numbering is off, so matched by time.
    frames = [(100, 1.002, 0), (300, 1.025, 1)]
    values, unmatched, by_number = hil_latency(frames, timing)
    assert not by_number and unmatched == 0
    assert np.allclose(values, [0.0035, 0.010])


def test_sim_lidar_dual_return_packets_decode_as_dual() -> None:
    from drivers.sim.lidar import SimLidarSender
    from drivers.sim.lidar_model import VLP16Model
    from drivers.sim.world import load_world
    from drivers.velodyne.codec import decode_packet

    world = load_world("open_room")
    start = world.start
    pose = (start.x, start.y, start.yaw)
    src = VLP16Model(world, pose=lambda _t: pose, seed=3).next_packets(4)
    model = VLP16Model(world, pose=lambda _t: pose, seed=3)
    sender = SimLidarSender(model, return_mode="dual")
    out = sender.datagrams(model.next_packets(4))
    assert len(out) == 2 * len(src)
    (t_a, ts_a, first), (t_b, ts_b, second) = out[0], out[1]
    assert ts_b - ts_a == round(0.5 * model.period * 1e6)
    assert t_b > t_a
    assert all(b[0] <= a[0] for a, b in zip(out[1:], out[:-1], strict=True))
    a = decode_packet(first)
    b = decode_packet(second)
    assert a.return_mode == "dual" and b.return_mode == "dual"
    # Each pair repeats one block of the single-return packet (both returns equal).
    d_a = a.distance.reshape(12, 32)
    want = np.where(src.distance_m[0, :6] > 0, src.distance_m[0, :6], np.nan)
    assert np.allclose(d_a[0::2], want, atol=0.003, equal_nan=True)
    assert np.allclose(d_a[1::2], want, atol=0.003, equal_nan=True)
    d_b = b.distance.reshape(12, 32)
    want_b = np.where(src.distance_m[0, 6:] > 0, src.distance_m[0, 6:], np.nan)
    assert np.allclose(d_b[0::2], want_b, atol=0.003, equal_nan=True)
    single = SimLidarSender(VLP16Model(world, pose=lambda _t: pose, seed=3))
    sent = single.datagrams(single.model.next_packets(4))
    assert [decode_packet(d).packet_timestamp_us[0] for _, _, d in sent] == list(src.timestamp_us)
    with pytest.raises(ValueError):
        SimLidarSender(model, return_mode="both")
    with pytest.raises(ValueError):
        SimLidarSender(model, packets_per_cast=0)
