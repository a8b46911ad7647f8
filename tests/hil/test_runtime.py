"""The runtime (issue 7) in this process, over real transports, against the simulated devices.

The VESC is simulated on a pty, the joystick is a FIFO, the LIDAR streams VLP-16 packets over
loopback UDP, and systemd is a fake ``NOTIFY_SOCKET``. Each test drives ``Runtime.run()``
itself and watches what reaches the simulated VESC.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio
import pytest
from structlog.testing import capture_logs

import firmware_host.teleop
from control.messages import LaserScan
from control.safety import SafetyState
from drivers.vesc.ackermann import VescCommand
from firmware_host.config import replace
from firmware_host.control_cycle import CycleListener
from firmware_host.runtime import Runtime
from firmware_host.steps import OutputStep, Step, TickStep
from tests.hil.runtime_rig import NotifySocket, Rig, percentile_ms, wait_for

pytestmark = pytest.mark.hil


@dataclasses.dataclass
class Started:
    """A runtime running in the test's task group."""

    runtime: Runtime
    done: anyio.Event = dataclasses.field(default_factory=anyio.Event)
    code: int | None = None

    async def wait(self, limit: float = 10.0) -> int:
        with anyio.fail_after(limit):
            await self.done.wait()
        assert self.code is not None
        return self.code


@asynccontextmanager
async def started(rig: Rig, **kwargs: Any) -> AsyncIterator[Started]:
    """The rig's devices and a runtime on them; the runtime is stopped at the end if still up."""
    async with rig.running(), anyio.create_task_group() as tg:
        s = Started(Runtime(rig.cfg, startup_timeout=kwargs.pop("startup_timeout", 10.0), **kwargs))

        async def run() -> None:
            s.code = await s.runtime.run()
            s.done.set()

        tg.start_soon(run)
        try:
            yield s
        finally:
            if not s.done.is_set():
                s.runtime.request_stop("test over")
                await s.wait()
            await rig.settle()  # the device reads the last frames before it goes away


@pytest.fixture
def notify_path(tmp_path: Path) -> Callable[[], NotifySocket]:
    return lambda: NotifySocket(str(tmp_path / "notify"))


# --------------------------------------------------------------------------- sd_notify


@pytest.mark.parametrize("kind", ["path", "abstract"])
async def test_notify_ready_watchdog_status_and_stopping_on_sigterm(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    sd = NotifySocket(str(tmp_path / "notify")) if kind == "path" else NotifySocket.abstract()
    monkeypatch.setenv("NOTIFY_SOCKET", sd.address)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # ping every 0.1 s
    rig = Rig(tmp_path, with_lidar=False)
    try:
        async with anyio.create_task_group() as tg:
            tg.start_soon(sd.run)
            async with started(rig) as s:
                await s.runtime.ready.wait()
                await wait_for(lambda: len(sd.times("WATCHDOG=1")) >= 4, what="4 WATCHDOG=1")
                await wait_for(
                    lambda: any(m.startswith("STATUS=") for m in sd.texts()), what="STATUS="
                )
                t_sig = anyio.current_time()
                os.kill(os.getpid(), signal.SIGTERM)
                code = await s.wait()
            tg.cancel_scope.cancel()
    finally:
        sd.close()

    assert code == 0
    texts = sd.texts()
    assert texts.count("READY=1") == 1
    ready = texts.index("READY=1")
    first_ping = texts.index("WATCHDOG=1")
    assert ready < first_ping, "READY=1 must come before the first WATCHDOG=1"
    status = next(m for m in texts if m.startswith("STATUS="))
    assert "active=" in status and "safety=" in status
    assert "STOPPING=1" in texts
    assert texts.index("STOPPING=1") > first_ping
    # The stop left the motor commanded to zero after the signal.
    after = rig.applied_since(t_sig)
    assert after and after[-1].is_zero


async def test_watchdog_withheld_while_the_output_loop_is_wedged(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, notify_path: Callable[[], NotifySocket]
) -> None:
    """The event loop is alive (STATUS lines keep coming) but the control loop is stuck."""
    sd = notify_path()
    monkeypatch.setenv("NOTIFY_SOCKET", sd.address)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    rig = Rig(tmp_path, with_lidar=False)
    wedge = anyio.Event()
    release = anyio.Event()

    try:
        with capture_logs() as logs:
            async with anyio.create_task_group() as tg:
                tg.start_soon(sd.run)
                async with started(rig) as s:
                    # The fault: a VESC write that hangs (the output loop waits on it).
                    send = s.runtime.vesc.send

                    async def wedged_send(command: VescCommand) -> float | None:
                        if wedge.is_set() and not release.is_set():
                            await release.wait()
                        return await send(command)

                    monkeypatch.setattr(s.runtime.vesc, "send", wedged_send)
                    await wait_for(lambda: len(sd.times("WATCHDOG=1")) >= 3, what="pings")
                    sd.mark("X-WEDGE")
                    wedge.set()
                    await anyio.sleep(1.2)

                    # Wedged until the live event loop has said so three times, however
                    # slowly a loaded machine lets it (a longer wedge withholds longer).
                    def status_while_wedged() -> int:
                        texts = sd.texts()
                        during = texts[texts.index("X-WEDGE") + 1 :]
                        return sum(m.startswith("STATUS=") for m in during)

                    await wait_for(lambda: status_while_wedged() >= 3, what="STATUS, wedged")
                    sd.mark("X-RELEASE")
                    release.set()
                    n = len(sd.messages)
                    await wait_for(
                        lambda: "WATCHDOG=1" in sd.texts()[n:], what="pings after release"
                    )
                tg.cancel_scope.cancel()
    finally:
        sd.close()

    texts = sd.texts()
    i, j = texts.index("X-WEDGE"), texts.index("X-RELEASE")
    during = texts[i + 1 : j]
    # A ping already due when the wedge began may still go out; after that, none.
    assert during.count("WATCHDOG=1") <= 1
    assert "WATCHDOG=1" not in during[2:]
    assert sum(m.startswith("STATUS=") for m in during) >= 3, "the event loop kept running"
    assert "WATCHDOG=1" in texts[j + 1 :]
    assert any(e["event"] == "watchdog.withheld" for e in logs)


async def test_watchdog_stops_while_the_event_loop_is_blocked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, notify_path: Callable[[], NotifySocket]
) -> None:
    """The fault matrix's "event loop blocked 2 s": no ping during it, nor before a new tick."""
    sd = notify_path()
    monkeypatch.setenv("NOTIFY_SOCKET", sd.address)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    rig = Rig(tmp_path, with_lidar=False)
    state = {"block": False, "blocked": False, "ticks_after": 0}

    class BlockAtTick(CycleListener):
        def on_step(self, step: Step) -> None:
            if not isinstance(step, TickStep):
                return
            if state["block"] and not state["blocked"]:
                state["blocked"] = True
                sd.mark("X-BLOCK")
                time.sleep(2.0)  # blocks the whole event loop on purpose
                sd.mark("X-UNBLOCK")
            elif state["blocked"] and state["ticks_after"] < 3:
                state["ticks_after"] += 1
                sd.mark("X-TICK")

    try:
        async with anyio.create_task_group() as tg:
            tg.start_soon(sd.run)
            async with started(rig) as s:
                s.runtime.cycle.listeners.add(BlockAtTick())
                await wait_for(lambda: len(sd.times("WATCHDOG=1")) >= 3, what="pings")
                state["block"] = True
                await wait_for(lambda: state["ticks_after"] >= 3, what="ticks after the block")
                n = len(sd.messages)
                await wait_for(lambda: "WATCHDOG=1" in sd.texts()[n:], what="pings again")
            tg.cancel_scope.cancel()
    finally:
        sd.close()

    texts = sd.texts()
    b, u = texts.index("X-BLOCK"), texts.index("X-UNBLOCK")
    first_tick = texts.index("X-TICK")
    assert "WATCHDOG=1" not in texts[b:u]
    # The watchdog task wakes first after the block: the loop's last tick is 2 s old.
    assert "WATCHDOG=1" not in texts[u:first_tick]
    assert "WATCHDOG=1" in texts[first_tick:]


# --------------------------------------------------------------------------- crashes


def _boom(where: str, hit: list[float]) -> Callable[..., Any]:
    def boom(*_args: object, **_kwargs: object) -> Any:
        hit.append(anyio.current_time())
        raise RuntimeError(f"injected fault in the {where} task")

    return boom


def _inject(task: str, runtime: Runtime, monkeypatch: pytest.MonkeyPatch, hit: list[float]) -> None:
    """Make the controller call of ``task`` raise."""
    boom = _boom(task, hit)
    if task == "lidar":
        monkeypatch.setattr(runtime.assembler, "feed", boom)
    elif task == "follower":
        monkeypatch.setattr(runtime.stack, "on_side_scan", boom)
    elif task == "safety":
        monkeypatch.setattr(runtime.stack, "on_cone_scan", boom)
    elif task == "teleop":
        monkeypatch.setattr(firmware_host.teleop, "apply_actions", boom)
    elif task == "output":
        monkeypatch.setattr(runtime.stack, "on_tick", boom)
    elif task == "health":
        monkeypatch.setattr(runtime, "summary", boom)
    else:  # pragma: no cover
        raise ValueError(task)


@pytest.mark.parametrize(
    ("task", "stop_mode"),
    [
        ("lidar", "rpm"),
        ("follower", "rpm"),
        ("safety", "brake"),
        ("teleop", "rpm"),
        ("output", "brake"),
        ("health", "rpm"),
    ],
)
async def test_a_crash_in_any_task_ends_in_a_zero_command_and_exit_1(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, task: str, stop_mode: str
) -> None:
    rig = Rig(tmp_path, vesc={"stop_mode": stop_mode})
    hit: list[float] = []
    with capture_logs() as logs:
        async with started(rig) as s:
            await wait_for(rig.driving, what="the car driving on navigation")
            _inject(task, s.runtime, monkeypatch, hit)
            code = await s.wait()
            # The rig keeps serving a moment: nothing but the zero may follow.
            await anyio.sleep(0.1)

    assert code == 1
    assert hit, "the fault was not hit"
    after = rig.applied_since(hit[0])
    assert after, "no command reached the VESC after the crash"
    assert after[-1].is_zero
    if stop_mode == "brake":
        assert after[-1].mode == "brake"
        assert after[-1].brake_current == rig.cfg.vesc.brake_current
    else:
        assert after[-1].mode == "rpm" and after[-1].erpm == 0.0
    crashed = [e for e in logs if e["event"] == "runtime.crashed"]
    assert len(crashed) == 1
    assert f"injected fault in the {task} task" in crashed[0]["traceback"]
    assert "Traceback" in crashed[0]["traceback"]
    zero = [e for e in logs if e["event"] == "runtime.zero_sent"]
    assert zero and zero[0]["connected"] is True


# --------------------------------------------------------------------------- the command path


async def test_a_scan_command_reaches_the_vesc_before_the_next_tick(tmp_path: Path) -> None:
    """At a 5 Hz output loop, each follower scan's command is written on the scan's own path.

    The property is the event-driven command path, not a latency: every scan that gave a
    command is the scan of a frame written (a tick's frame has no scan), on any machine.
    How long it took is printed (the figure belongs to ``racecar bench``).
    """
    rig = Rig(
        tmp_path,
        arbiter={"rate_hz": 5.0, "navigation_timeout": 1.0, "safety_timeout": 1.0},
        safety={"stale_age": 1.0},
        lidar={"timeout": 1.0},
    )
    commanded: dict[int, float] = {}  # id(scan) -> received, for scans that gave a command
    framed: dict[int, float] = {}  # id(scan) -> written, for frames a scan caused
    ticks: list[float] = []
    held: list[LaserScan] = []  # keeps the scans alive, so their ids stay theirs

    class Frames(CycleListener):
        def on_step(self, step: Step) -> None:
            if isinstance(step, TickStep):
                ticks.append(step.t)

        def on_output(
            self, output: OutputStep, scan: LaserScan | None, written: float | None
        ) -> None:
            if scan is not None and written is not None:
                framed.setdefault(id(scan), written)

    async with started(rig) as s:
        s.runtime.cycle.listeners.add(Frames())
        side = s.runtime.stack.on_side_scan

        def on_side_scan(scan: LaserScan, now: float) -> Any:
            drive = side(scan, now)
            if drive is not None:
                held.append(scan)
                commanded[id(scan)] = scan.received
            return drive

        s.runtime.stack.on_side_scan = on_side_scan  # type: ignore[method-assign]
        await wait_for(rig.driving, what="driving")
        n0 = len(commanded)
        await wait_for(lambda: len(commanded) >= n0 + 12, what="12 follower scans")
        # The last scan's frame may be in the write when the wait ends.
        await wait_for(lambda: set(commanded) <= set(framed), 2.0, "every scan's frame")

    missing = [k for k in commanded if k not in framed]
    assert not missing, f"{len(missing)} of {len(commanded)} commands waited for a tick"
    latencies = [framed[k] - r for k, r in commanded.items()]
    period = 1.0 / rig.cfg.arbiter.rate_hz
    print(
        f"scan -> frame written: p50 {percentile_ms(latencies, 50):.2f} ms, "
        f"max {max(latencies) * 1e3:.2f} ms over {len(latencies)} scans "
        f"(ticks every {period * 1e3:.0f} ms, {len(ticks)} of them)"
    )


# --------------------------------------------------------------------------- startup


async def test_missing_vesc_fails_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = Rig(tmp_path, with_lidar=False)
    cfg = replace(rig.cfg, vesc={"port": str(tmp_path / "no-such-vesc")})
    with capture_logs() as logs:
        async with rig.running():
            code = await Runtime(cfg, startup_timeout=0.3).run()
    assert code == 1
    err = capsys.readouterr().err
    assert "VESC" in err and str(tmp_path / "no-such-vesc") in err
    assert "dialout" in err and "99-racecar.rules" in err  # what to check
    assert any(e["event"] == "runtime.device_error" for e in logs)


async def test_taken_udp_port_fails_clearly_and_still_zeroes_the_vesc(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = Rig(tmp_path, with_lidar=False)
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", rig.port))
    try:
        async with rig.running():
            code = await Runtime(rig.cfg, startup_timeout=2.0).run()
            await rig.settle()  # the device reads the zero before it goes away
    finally:
        squatter.close()
    assert code == 1
    err = capsys.readouterr().err
    assert "LIDAR" in err and f"127.0.0.1:{rig.port}" in err
    assert "in use" in err.lower() and "no other racecar" in err
    # The zero command stays armed: the VESC that did answer was told to stop.
    assert rig.applied and rig.applied[-1].is_zero


# --------------------------------------------------------------------------- sensor watchdog


async def test_silent_lidar_stops_then_drives_again_after_the_hold_time(tmp_path: Path) -> None:
    timeout, hold = 0.15, 0.4
    rig = Rig(
        tmp_path,
        # lidar.timeout differs from safety.stale_age, so the test sees which one is used;
        # navigation outlives the silence, so only safety can stop the car.
        lidar={"timeout": timeout},
        safety={"stale_age": 0.25, "hold_time": hold},
        arbiter={"navigation_timeout": 1.0},
    )
    last_scan = [0.0, 0.0]  # received, stamp of the newest cone scan
    ticks: list[float] = []
    # Every safety verdict with its time, from scans and from the output loop's watchdog.
    verdicts: list[tuple[float, SafetyState, str]] = []
    async with started(rig) as s:
        rt = s.runtime
        cone, tick = rt.stack.on_cone_scan, rt.stack.on_tick

        def note(now: float, status: Any) -> Any:
            if not verdicts or verdicts[-1][1] is not status.state:
                verdicts.append((now, status.state, status.reason.value))
            return status

        def on_cone(scan: LaserScan, now: float, *a: Any) -> Any:
            # Safety's watchdog runs on its own input, the front-cone scans.
            if scan.received > last_scan[0]:
                last_scan[:] = [scan.received, scan.stamp]
            return note(now, cone(scan, now, *a))

        def on_tick(now: float) -> Any:
            ticks.append(now)
            return note(now, tick(now))

        rt.stack.on_cone_scan = on_cone  # type: ignore[method-assign, assignment]
        rt.stack.on_tick = on_tick  # type: ignore[method-assign]
        await wait_for(rig.driving, what="driving")
        t_silent = await rig.stop_lidar()

        def stopped() -> bool:
            return any(t > t_silent and v is SafetyState.STOP for t, v, _ in verdicts)

        await wait_for(stopped, what="safety STOP")
        stop_at, _, reason = next(x for x in verdicts if x[0] > t_silent)
        silence_start, last_stamp = last_scan  # the last cone scan before the silence
        await wait_for(lambda: rig.applied[-1].is_zero, limit=1.0, what="the zero at the VESC")
        t_zero = rig.applied[-1].t
        await anyio.sleep(0.3)
        t_resume = await rig.start_lidar()
        await wait_for(rig.driving, what="driving again")
        t_drive = next(a.t for a in rig.applied_since(t_resume) if a.erpm > 0)

    assert 0.0 < silence_start <= t_silent
    assert reason == "stale_scan"
    # lidar.timeout is the bound: the first output tick past it stops the car, none before.
    deadline = last_stamp + timeout
    assert stop_at == min(t for t in ticks if t > deadline)
    # The bound, on the wire: the zero within lidar.timeout + 50 ms of the last scan.
    assert t_zero - silence_start <= timeout + 0.05
    assert t_zero >= stop_at
    # Fresh scans plus the hold time before it drives again.
    assert t_drive - t_resume >= hold
    # Navigation never reached the VESC while safety was in STOP (at start-up or after).
    for a in rig.applied:
        if a.mode == "rpm" and a.erpm > 0:
            state = [v for t, v, _ in verdicts if t <= a.t]
            assert state and state[-1] is SafetyState.DRIVE, f"drive command at {a.t} in STOP"
    print(
        f"silent LIDAR: STOP {1e3 * (stop_at - silence_start):.1f} ms after the last scan, "
        f"zero at the VESC +{1e3 * (t_zero - silence_start):.1f} ms; "
        f"driving {1e3 * (t_drive - t_resume):.0f} ms after the LIDAR resumed"
    )
