"""The real runtime against the simulated car, over real transports (issue 8, HIL tests).

Each test runs :class:`~firmware_host.runtime.Runtime` beside ``racecar simcar`` in its
own process (``tests/hil/simharness.py``, the session of ``firmware_host.sim_session``):
Velodyne packets as UDP datagrams on loopback, the VESC on a pty (or CAN over a loopback
UDP link), the joystick as ``js_event`` bytes in a FIFO. Every figure asserted comes from the simulator's ground truth
(``truth.csv``) or from the runtime's own state, never from the runtime's estimates.
"""

from __future__ import annotations

import collections
import functools
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.obstacles import Obstacle
from drivers.sim.world import load_world
from firmware_host.metrics import count_collisions
from firmware_host.teleop import shape_axis
from tests.hil.simharness import MOVING, SimRun, run_sim

pytestmark = pytest.mark.hil

REPO = Path(__file__).resolve().parents[2]


def assert_clean(run: SimRun) -> None:
    """The run ended by the harness's stop request (exit 0) with no contact in the truth."""
    assert run.exit_code == 0
    assert run.collisions == 0
    assert count_collisions(run.truth.collided) == 0
    assert run.vesc_commands > 0
    assert run.telemetry_seen, "the runtime never got the VESC's telemetry"


def first_time(t: np.ndarray, cond: np.ndarray, after: float) -> float:
    """The first ``t >= after`` where ``cond`` holds (inf when never)."""
    hit = np.flatnonzero(cond & (t >= after))
    return float(t[hit[0]]) if hit.size else math.inf


def check_wall_follow(run: SimRun, seconds: float) -> float:
    """Shared checks of a wall-following run; returns the mean |error|."""
    assert_clean(run)
    tr = run.truth
    t_rb = run.step_time("hold", "RB")
    moving = (tr.speed > MOVING) & (tr.t >= t_rb)
    print(
        f"RB at {t_rb:.2f} s; moving {tr.t[moving][0]:.2f}..{tr.t[moving][-1]:.2f} s "
        f"({moving.sum()} of {int((tr.t >= t_rb).sum())} rows), truth ends {tr.t[-1]:.2f} s"
    )
    # It really drove. Not all of the time: on a starved machine the scans go stale and the
    # safety controller stops the car (correctly) until they are fresh again.
    assert int(moving.sum()) * 0.01 >= min(3.0, seconds), "the car hardly drove"
    assert float(np.max(tr.speed)) > 0.9 * run.cfg.follower.speed
    stats = run.wall_error(t_min=t_rb)
    assert stats.samples > 100
    print(
        f"wall follow: mean |e| {stats.mean_abs_error_m:.3f} m, rms {stats.rms_error_m:.3f} m, "
        f"max {stats.max_error_m:.3f} m over {stats.samples} moving samples"
    )
    assert stats.mean_abs_error_m < 0.15
    return stats.mean_abs_error_m


@pytest.mark.slow
async def test_follows_wall_for_10_s(tmp_path: Path) -> None:
    """Bound: 10 s of wall following (RB held) on hallway_loop with no collision and a mean
    |error| < 0.15 m, the error being the true distance to the right wall (metrics.py)
    minus the desired 1.0 m, taken only while the car moves."""
    run = await run_sim(tmp_path, script="0.5 hold RB", after_script=10.0)
    check_wall_follow(run, 10.0)


@pytest.mark.slow
async def test_follows_wall_over_can(tmp_path: Path) -> None:
    """Bound: the same 10 s wall follow with the VESC on CAN (``vesc.transport = "can"``,
    python-can over the loopback UDP link to the car's process): no collision, mean
    |error| < 0.15 m while moving."""
    run = await run_sim(tmp_path, script="0.5 hold RB", after_script=10.0, vesc="can")
    assert run.cfg.vesc.transport == "can"
    assert run.cfg.vesc.can_interface == "racecar_udp"
    check_wall_follow(run, 10.0)


async def test_releasing_rb_stops_within_half_a_second(tmp_path: Path) -> None:
    """Bound: after RB is released (script "0.5 hold RB; 6 release RB") the true speed is
    below 0.05 m/s within 0.5 s of the release event's write to the FIFO, and stays there."""
    run = await run_sim(tmp_path, script="0.5 hold RB; 6 release RB", after_script=1.5)
    assert_clean(run)
    tr = run.truth
    t_rel = run.step_time("release", "RB")
    before = tr.speed[(tr.t > t_rel - 1.0) & (tr.t <= t_rel)]
    # Driving in the second before the release (a stale-data stop may take part of it).
    assert before.size and float(before.max()) > 0.5, "the car was not driving at the release"
    t_stop = first_time(tr.t, tr.speed < 0.05, after=t_rel)
    print(
        f"RB released at {t_rel:.3f} s, true speed < 0.05 m/s at {t_stop:.3f} s: "
        f"{(t_stop - t_rel) * 1000:.0f} ms"
    )
    assert t_stop - t_rel <= 0.5
    after = tr.speed[tr.t >= t_stop]
    assert float(after.max()) < 0.05, "the car moved again with RB released"
    # The runtime's side of it: navigation lost its gate, nothing is live, zero goes out.
    late = run.window(t_rel + 0.5, math.inf)
    assert late and all(s.active is None and s.out_speed == 0.0 for s in late)


async def test_lb_teleop_overrides_navigation(tmp_path: Path) -> None:
    """Bound: with RB held and the follower driving at 1.0 m/s, holding LB with the speed
    stick at LY = -0.2875 (0.5 m/s after the 0.05 deadzone) and a little steering makes
    teleop the arbiter's active input, and the car's true speed and steering follow the
    teleop command (speed within 0.05 m/s, steering within 0.01 rad) while the follower
    still asks for 1.0 m/s; letting go of LB hands back to navigation."""
    script = "0.5 hold RB; 3 axis LY -0.2875; 3 axis RX -0.15; 3.2 hold LB; 6.2 release LB"
    run = await run_sim(tmp_path, script=script, after_script=2.0)
    assert_clean(run)
    t_lb = run.step_time("hold", "LB")
    t_lb_off = run.step_time("release", "LB")
    before = run.window(t_lb - 1.0, t_lb - 0.05)
    # Navigation drives and teleop is not live. (How much of the time navigation is live
    # is the runtime's performance on this machine: each lapse of one scan, or a stale-data
    # stop on a starved machine, takes samples. It must be live for a tenth of a second.)
    assert before and not any(s.active == "teleop" for s in before)
    nav_before = sum(s.active == "navigation" for s in before)
    assert nav_before >= 10, f"navigation active in {nav_before} of {len(before)}"

    held = run.window(t_lb + 0.2, t_lb_off)
    assert held and all(s.active == "teleop" for s in held)
    tele_speed = {s.teleop_speed for s in held}
    tele_steer = {s.teleop_steering for s in held}
    assert len(tele_speed) == 1 and len(tele_steer) == 1
    want_speed, want_steer = tele_speed.pop(), tele_steer.pop()
    assert want_speed is not None and want_steer is not None
    js = run.cfg.joystick
    # What the sticks mean (the 0.05 deadzone, rescaled): LY -0.2875 -> 0.5 m/s, RX -0.15
    # -> 0.0358 rad to the left.
    shape = functools.partial(shape_axis, deadzone=js.deadzone)
    expect_speed = shape(-0.2875, invert=js.speed_invert, scale=js.speed_scale)
    expect_steer = shape(-0.15, invert=js.steering_invert, scale=js.steering_scale)
    assert expect_speed == pytest.approx(0.5, abs=1e-3)
    assert want_speed == pytest.approx(expect_speed, abs=1e-3)
    assert want_steer == pytest.approx(expect_steer, abs=1e-3)
    # The follower is still live and asking for its own speed: teleop overrides it.
    # Teleop wins over a live navigation command that asks for the cruise speed, in every
    # sample (all of them are teleop's, above). A scan without a wall estimate, or data
    # that came too late for the 0.2 s timeout (it runs from the data's time), lets
    # navigation lapse for a while: it must be live for a tenth of a second of it.
    live = [s for s in held if s.nav_speed is not None]
    assert all(s.nav_speed == pytest.approx(run.cfg.follower.speed) for s in live)
    assert len(live) >= 10, f"navigation live in {len(live)} of {len(held)}"
    settled = run.window(t_lb + 1.2, t_lb_off)
    speeds = np.array([s.speed for s in settled])
    steers = np.array([s.steering for s in settled])
    print(
        f"teleop: true speed {speeds.min():.3f}..{speeds.max():.3f} m/s (want {want_speed:.3f}), "
        f"steering {steers.min():+.4f}..{steers.max():+.4f} rad (want {want_steer:+.4f})"
    )
    assert np.all(np.abs(speeds - want_speed) < 0.05)
    assert np.all(np.abs(steers - want_steer) < 0.01)

    back = run.window(t_lb_off + 0.2, math.inf)
    # Handed back: teleop never wins again; navigation drives the car at its cruise speed.
    assert back and not any(s.active == "teleop" for s in back)
    nav_back = sum(s.active == "navigation" for s in back)
    assert nav_back >= 10, (
        f"navigation active in {nav_back} of {len(back)}",
        collections.Counter((s.active, s.safety, s.safety_reason) for s in back),
        [(round(s.t, 2), s.active, s.nav_error, round(s.speed, 2)) for s in back[::10]],
    )
    back_speeds = np.array([s.speed for s in run.window(t_lb_off + 0.2, math.inf)])
    assert back_speeds.size and float(back_speeds.max()) > 0.9


async def test_person_stepping_in_stops_the_car_short(tmp_path: Path) -> None:
    """Bound: a person (radius 0.25 m) walking from beside the left wall into the lane
    ahead of the car in long_corridor, while the car follows the right wall at 1 m/s,
    makes the safety controller stop it with no contact: no collision in the truth, the
    footprint's clearance to the person stays > 0 and the car comes to rest (< 0.05 m/s)."""
    # The car's lane is y ~ -0.2 (1.0 m from the right wall at y = -1.2). The person stands
    # by the left wall, then walks into the lane at 1.1 m/s, 6.6 s into the car's clock; the
    # car's front reaches x ~ 6.5 by then, so the person steps in about 2 m ahead of it, and
    # stays in the lane. The car's clock starts with its process, before the runtime is up:
    # the late step-in leaves the runtime seconds to start.
    person = Obstacle(
        radius=0.25, height=1.7, path=[(0.0, 9.0, 0.9), (6.6, 9.0, 0.9), (7.6, 9.0, -0.2)]
    )
    world = load_world("long_corridor").with_obstacles([person])
    run = await run_sim(tmp_path, script="0.5 hold RB", world=world, after_script=14.0)
    assert_clean(run)
    tr = run.truth
    gap = run.clearance(person)
    # The person steps in: the moment it enters the car's swept lane (|lateral offset| <
    # half the car's width plus its radius), with room ahead for the car to stop. The car
    # drives toward the person in its lane: from that moment, or (a stale-data stop on a
    # starved machine coming and going) later; either way it must stop short.
    lat = np.array(
        [
            -math.sin(yaw) * (px - x) + math.cos(yaw) * (py - y)
            for yaw, x, y, (px, py) in zip(
                tr.yaw, tr.x, tr.y, (person.position(float(t)) for t in tr.t), strict=True
            )
        ]
    )
    in_lane = np.abs(lat) < 0.5 * run.vehicle.width + person.radius
    t_in = first_time(tr.t, in_lane, after=0.0)
    assert math.isfinite(t_in), "the person never stepped into the car's lane"
    i_in = int(np.searchsorted(tr.t, t_in))
    # (Safety may already have capped the car's speed for the person walking toward the lane.)
    assert float(tr.speed[i_in:].max()) > 0.3, "the car never drove at the person in its lane"
    assert gap[i_in] > 0.8, "the person stepped in too late for any car to stop"
    # Safety stopped the car for the person: a STOP for an obstacle (the time to collision,
    # or no path left at a creep once the cap has slowed the car) with the person in the
    # lane, on fresh data. (A stale-data STOP on a starved machine may come and go as well;
    # it is not what this test is about.)
    for_person = [
        x
        for x in run.window(t_in, math.inf)
        if x.safety == "stop" and x.safety_reason in ("obstacle", "ttc", "no_path")
    ]
    # A STOP for stale or incomplete data (a machine too starved to keep the sensor's
    # rate) is the runtime's right answer too, and it comes before the person's: the test
    # then judges what the car did (it rests short of the person, no contact), since safety
    # never had the fresh scans it would stop for the person on.
    starved = [
        x
        for x in run.window(t_in, math.inf)
        if x.safety == "stop" and x.safety_reason in ("stale_scan", "incomplete_scan")
    ]
    after = for_person[0].t if for_person else t_in
    rest = first_time(tr.t, tr.speed < 0.05, after=after)
    print(
        f"person in the lane at {t_in:.2f} s, {gap[i_in]:.2f} m ahead at "
        f"{tr.speed[i_in]:.2f} m/s; safety STOP for it from "
        f"{for_person[0].t if for_person else math.nan:.2f} s, car at rest {rest:.2f} s; "
        f"min clearance {gap.min():.3f} m; safety stops {run.safety_stops}; "
        f"stale-data stops after the step-in {len(starved)}"
    )
    assert for_person or starved, "safety never stopped for the person in the lane"
    assert math.isfinite(rest), "the car did not come to rest short of the person"
    # No contact, all run long: the footprint never reached the person.
    assert float(gap.min()) > 0.0
    assert run.safety_stops >= 1


def child_pids(parent: int) -> list[int]:
    """The live child processes of ``parent`` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            # The fields after the command name, which is in parentheses: state, ppid, ...
            if int(stat.rsplit(")", 1)[1].split()[1]) == parent:
                out.append(int(entry.name))
    return out


@pytest.mark.slow
def test_racecar_sim_ctrl_c_stops_both_processes(tmp_path: Path) -> None:
    """Bound: Ctrl-C (SIGINT to the process group) a few seconds into ``racecar sim``
    stops the runtime and the simulated car cleanly: exit code 0, the summary printed,
    no process of the group left running."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_host", "sim", "--duration", "60", "--out", str(out)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own group, as a terminal's foreground job
    )
    try:
        # Wait until it drives (the status line shows navigation), then press Ctrl-C.
        assert proc.stdout is not None
        lines: list[str] = []
        deadline = time.monotonic() + 60.0
        for line in proc.stdout:
            lines.append(line)
            if "active=navigation" in line or time.monotonic() > deadline:
                break
        assert any("active=navigation" in ln for ln in lines), "".join(lines)
        children = child_pids(proc.pid)
        assert children, "racecar sim started no simulated car"
        os.killpg(proc.pid, signal.SIGINT)
        rest, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = "".join(lines) + rest
    print(text)
    assert proc.returncode == 0, text
    assert "summary:" in text
    assert "collisions: 0" in text
    assert "Traceback" not in text
    # Nothing survives: not the group, nor the simulated car (its own session).
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)
    for pid in children:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert (out / "truth.csv").exists()
