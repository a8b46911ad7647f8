"""``RotationAssembler.quiet_until`` and ``flush``: what lets the LIDAR task sleep, and costs no scan.

The runtime's LIDAR task sleeps until ``quiet_until()`` (less a margin) and reads the
backlog in one batch. That is only free if no packet arriving earlier completes a
scan: then every scan is still read on its completing packet's arrival. Arrival
times here are the packets' emission times plus a random delay (network, scheduling,
bursts), never earlier than the sensor sent them.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from control.messages import LaserScan
from drivers.velodyne.assembly import PACE_RPM, LaserScanProjector, MountPose, RotationAssembler
from firmware_host.config import default_sim_config
from firmware_host.control_stack import ControlStack
from firmware_host.wiring import make_assembler
from tests.unit.velodyne.synth import stream

SECTORS = {
    "follower": (-math.pi / 2, math.radians(30.0)),
    "safety": (-math.radians(20.0), math.radians(20.0)),
    "back": (math.radians(150.0), math.pi),  # touches the +-pi seam
}


def _delays(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.exponential(0.0002, n)
    burst = rng.random(n) < 0.02  # now and then a packet held up for a few ms
    d[burst] += rng.uniform(0.001, 0.006, int(burst.sum()))
    return d


def _check(asm: RotationAssembler, payloads: list[bytes], arrival: np.ndarray) -> list[float]:
    """Feed one packet per call; return the sleep each step would allow.

    Fails if a packet that arrives before the previous step's ``quiet_until`` completes
    a scan (a reader sleeping until then would have read it late).
    """
    allowed: list[float] = []
    due: float | None = None
    completed = 0
    for p, t in zip(payloads, arrival.tolist(), strict=True):
        scans = [s for s in asm.feed(p, t) if s.complete]
        if scans:
            completed += len(scans)
            assert due is None or t >= due, (
                f"a packet arriving at {t:.6f} s completed {[s.sector for s in scans]}, "
                f"but quiet_until said {due:.6f} s"
            )
        due = asm.quiet_until()
        allowed.append(0.0 if due is None else max(due - t, 0.0))
    assert completed > 0
    return allowed


@pytest.mark.parametrize("rpm", [300.0, 600.0, 1200.0])
@pytest.mark.parametrize("return_mode", ["strongest", "dual"])
def test_no_scan_completes_before_quiet_until(rpm: float, return_mode: str) -> None:
    proj = LaserScanProjector(mount=MountPose(x=0.275, z=0.15, yaw=math.radians(60)))
    asm = RotationAssembler(proj)
    for name, (lo, hi) in SECTORS.items():
        asm.add_sector(name, lo, hi)
    per_rotation = int(754 * 60.0 / rpm) * (2 if return_mode == "dual" else 1)
    payloads, sent = stream(per_rotation * 6, rpm=rpm, start_deg=17.0, return_mode=return_mode)
    arrival = sent + 1.0 + _delays(len(sent), int(rpm))
    allowed = _check(asm, payloads, arrival)
    # Four windows close per turn: most steps may sleep, on average for a good part
    # of the time between two closings.
    period = float(np.median(np.diff(sent)))
    steps = np.array(allowed[per_rotation:])
    assert np.mean(steps > 2 * period) > 0.6
    assert np.mean(steps) > 0.25 * (60.0 / rpm) / (len(SECTORS) + 1)


def test_runtime_sectors_on_the_sim_config() -> None:
    cfg = default_sim_config()
    asm = make_assembler(cfg, ControlStack(cfg).sectors)
    payloads, sent = stream(754 * 3, rpm=600.0, start_deg=250.0)
    allowed = _check(asm, payloads, sent + 1.0 + _delays(len(sent), 7))
    assert max(allowed) > 0.01


def test_unknown_pace_means_no_promise() -> None:
    asm = RotationAssembler(LaserScanProjector())
    assert asm.quiet_until() is None
    payloads, sent = stream(3, rpm=600.0)
    asm.feed(payloads[0], float(sent[0]))
    assert asm.quiet_until() is None  # one packet: no rotor speed yet
    asm.feed(payloads[1], float(sent[1]))
    assert asm.quiet_until() is not None
    # A gap of many packets between the last two: the speed is not measured.
    later, t_later = stream(400, rpm=600.0)
    asm.feed(later[-1], float(sent[1] + t_later[-1]))
    assert asm.quiet_until() is None
    # A rotor outside the trusted speeds: no promise.
    slow = RotationAssembler(LaserScanProjector())
    rpm = PACE_RPM[0] / 2
    ps, ts = stream(4, rpm=rpm)
    slow.feed(ps, ts)
    assert slow.quiet_until() is None


def _same(a: list[LaserScan], b: list[LaserScan]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.sector, x.seq, x.complete) == (y.sector, y.seq, y.complete)
        assert (x.stamp, x.oldest, x.received) == (y.stamp, y.oldest, y.received)
        np.testing.assert_array_equal(x.ranges, y.ranges)
        np.testing.assert_array_equal(x.covered, y.covered)


def test_flush_changes_no_scan() -> None:
    """Held packets processed early (``flush``) give the same scans from the same feeds."""
    cfg = default_sim_config()
    payloads, sent = stream(754 * 2, rpm=600.0, start_deg=100.0)
    times = (sent + 1.0).tolist()
    rng = np.random.default_rng(3)
    cuts = np.sort(rng.choice(np.arange(1, len(payloads)), 400, replace=False)).tolist()
    flushes = set(rng.choice(len(cuts), 150, replace=False).tolist())
    runs: list[list[list[LaserScan]]] = []
    for flush in (False, True):
        asm = make_assembler(cfg, ControlStack(cfg).sectors)
        out: list[list[LaserScan]] = []
        for k, (a, b) in enumerate(itertools.pairwise([0, *cuts, len(payloads)])):
            out.append(asm.feed(payloads[a:b], times[a:b]))
            if flush and k in flushes:
                asm.flush()
        runs.append(out)
    assert sum(len(s) for s in runs[0]) > 20
    for a_scans, b_scans in zip(*runs, strict=True):
        _same(a_scans, b_scans)
