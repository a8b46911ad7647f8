"""``racecar run`` as a real process on a bad day (issue 20): a closed log pipe, SIGPIPE,
and restarts with the e-stop latched or autonomy enabled.

The runtime logs JSON lines to stdout; under systemd that is a pipe to journald. When the
reader of that pipe goes away, every log write fails (``BrokenPipeError``, since Python
ignores SIGPIPE). The car must not notice: it keeps driving, and stops cleanly (exit 0,
a zero on the wire) when asked.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import anyio
import pytest

from firmware_host.config import replace, to_toml
from tests.hil.runtime_rig import Rig, wait_for
from tests.hil.test_runtime_process import child_env, racecar

pytestmark = pytest.mark.hil


def _setup(tmp_path: Path, script: str = "0.3 hold RB") -> tuple[Rig, Path, Path]:
    """The rig with its joystick ``script``, a JSON-logging config file for it, and an
    empty directory for ``$STATE_DIRECTORY``."""
    rig = Rig(tmp_path, script=script)
    config = tmp_path / "racecar.toml"
    config.write_text(to_toml(replace(rig.cfg, logging={"format": "json"})))
    state = tmp_path / "state"
    state.mkdir()
    return rig, config, state


async def _stop(proc: anyio.abc.Process, rig: Rig) -> tuple[int, float]:
    """SIGTERM; the exit code and the signal's time."""
    t_sig = anyio.current_time()
    proc.send_signal(signal.SIGTERM)
    with anyio.fail_after(10):
        code = await proc.wait()
    await rig.settle()
    return code, t_sig


async def test_closed_log_pipe_does_not_stop_the_car(tmp_path: Path) -> None:
    rig, config, _state = _setup(tmp_path)
    err = (tmp_path / "stderr.txt").open("wb")
    read_end, write_end = os.pipe()
    os.set_blocking(read_end, False)
    try:
        async with rig.running():
            proc = await anyio.open_process(
                racecar("run", "--config", str(config)),
                env=child_env(),
                stdout=write_end,
                stderr=err,
            )
            os.close(write_end)
            try:
                seen = b""
                with anyio.fail_after(60):
                    while b"runtime.ready" not in seen:
                        await anyio.wait_readable(read_end)
                        seen += os.read(read_end, 65536)
                await wait_for(rig.driving, limit=15, what="the car driving")
                os.close(read_end)  # journald gone: every later write fails
                read_end = -1
                t_closed = anyio.current_time()
                # Health lines come every 0.2 s: several writes fail in this time.
                await anyio.sleep(1.5)
                assert proc.returncode is None, "the runtime ended when its log pipe closed"
                # Still driving, a second after the pipe closed or later (a stop for a
                # stalled loop on a loaded machine is allowed: the point is that the
                # process lives on and drives).
                await wait_for(
                    lambda: any(a.erpm > 0 for a in rig.applied_since(t_closed + 1.0)),
                    limit=15,
                    what="the car driving on after the pipe closed",
                )
                assert proc.returncode is None, "the runtime ended when its log pipe closed"
                code, t_sig = await _stop(proc, rig)
            finally:
                if proc.returncode is None:
                    await _kill9(proc)
    finally:
        err.close()
        if read_end >= 0:
            os.close(read_end)
    stderr = (tmp_path / "stderr.txt").read_text()
    assert code == 0, stderr[-3000:]
    last = rig.applied_since(t_sig)
    assert last and last[-1].is_zero
    assert "Traceback" not in stderr, stderr[-3000:]


async def test_sigpipe_does_not_end_the_process(tmp_path: Path) -> None:
    """SIGPIPE is ignored (a failed write raises instead): the car drives on, then stops."""
    rig, config, _state = _setup(tmp_path)
    log = tmp_path / "runtime.jsonl"
    async with rig.running():
        proc = await _start(config, log)
        try:
            await wait_for(rig.driving, limit=15, what="the car driving")
            t_pipe = anyio.current_time()
            proc.send_signal(signal.SIGPIPE)
            await anyio.sleep(0.5)
            assert proc.returncode is None, "SIGPIPE ended the process"
            assert _moved_since(rig, t_pipe + 0.3)
            code, t_sig = await _stop(proc, rig)
        finally:
            if proc.returncode is None:
                await _kill9(proc)
    assert code == 0
    last = rig.applied_since(t_sig)
    assert last and last[-1].is_zero
    # The runtime says which VESC timeout it assumes (the firmware's default here), and
    # that a stall would leave the last command in force that long.
    text = log.read_text()
    assert '"vesc_timeout_assumed_s": 1.0' in text
    assert '"vesc.firmware_timeout_long"' in text


async def _start(config: Path, log: Path, *args: str, **env: str) -> anyio.abc.Process:
    """``racecar run`` with its JSON log in ``log``; returns once it is ready and the
    joystick connected (a press before that would come as INIT: held, not fresh)."""
    start = _size(log)
    out = log.open("ab")
    try:
        proc = await anyio.open_process(
            racecar("run", "--config", str(config), *args),
            env=child_env(**env),
            stdout=out,
            stderr=out,
        )
    finally:
        out.close()

    def ready() -> bool:
        text = log.read_bytes()[start:]
        up = b'"runtime.ready"' in text and b'"joystick.connected"' in text
        return up or proc.returncode is not None

    await wait_for(ready, limit=60, what="runtime.ready")
    assert proc.returncode is None, _tail(log)
    return proc


def _size(path: Path) -> int:
    return path.stat().st_size if path.exists() else 0


def _tail(path: Path) -> str:
    return path.read_text()[-3000:]


async def _kill9(proc: anyio.abc.Process) -> None:
    proc.kill()
    await proc.wait()


def _moved_since(rig: Rig, t: float) -> bool:
    return any(a.erpm > 0 for a in rig.applied_since(t))


async def test_estop_latch_survives_a_restart(tmp_path: Path) -> None:
    """B latched, the process killed and restarted after 1 s (as Restart=on-failure does):
    the new process starts latched, a fresh RB press does not drive; START releases."""
    rig, config, state = _setup(tmp_path, script="0 release B")  # the test presses
    log = tmp_path / "runtime.jsonl"
    async with rig.running():
        proc = await _start(config, log, STATE_DIRECTORY=str(state))
        try:
            await rig.pad.hold("RB")
            await wait_for(rig.driving, limit=15, what="the car driving")
            await rig.pad.hold("B")
            await rig.pad.release("B")
            await wait_for(lambda: not rig.driving(), limit=5, what="the e-stop's zero")
            await _kill9(proc)
            await anyio.sleep(1.0)
            proc = await _start(config, log, STATE_DIRECTORY=str(state))
            await rig.pad.release("RB")
            await anyio.sleep(0.2)
            t_press = anyio.current_time()
            await rig.pad.hold("RB")  # a fresh press: would drive if not latched
            await anyio.sleep(1.5)
            assert not _moved_since(rig, t_press), "the restarted runtime forgot the e-stop"
            await rig.pad.release("RB")
            await anyio.sleep(0.1)
            await rig.pad.hold("START")
            await rig.pad.release("START")
            await anyio.sleep(0.1)
            await rig.pad.hold("RB")
            await wait_for(rig.driving, limit=5, what="driving after START")
            code, _t = await _stop(proc, rig)
        finally:
            if proc.returncode is None:
                await _kill9(proc)
    assert code == 0
    text = log.read_text()
    assert '"teleop.estop_latched_at_start"' in text, text[-3000:]


async def test_unclean_exit_with_autonomy_enabled_starts_latched(tmp_path: Path) -> None:
    """A clean stop while driving restarts unlatched; a kill -9 while driving does not."""
    rig, config, state = _setup(tmp_path, script="0 release B")  # the test presses
    log = tmp_path / "runtime.jsonl"

    async def fresh_rb_drives() -> bool:
        await rig.pad.release("RB")
        await anyio.sleep(0.2)
        t = anyio.current_time()
        await rig.pad.hold("RB")
        with anyio.move_on_after(1.5):
            await wait_for(lambda: _moved_since(rig, t), limit=2.0)
        return _moved_since(rig, t)

    async with rig.running():
        proc = await _start(config, log, STATE_DIRECTORY=str(state))
        try:
            assert await fresh_rb_drives()
            code, _t = await _stop(proc, rig)  # SIGTERM with RB held: a clean exit
            assert code == 0
            proc = await _start(config, log, STATE_DIRECTORY=str(state))
            assert await fresh_rb_drives(), "a clean exit must not latch"
            await _kill9(proc)  # an unclean exit while autonomy is enabled
            await anyio.sleep(1.0)
            proc = await _start(config, log, STATE_DIRECTORY=str(state))
            assert not await fresh_rb_drives(), "restarted after kill -9 and drove at once"
            code, _t = await _stop(proc, rig)
        finally:
            if proc.returncode is None:
                await _kill9(proc)
    assert '"teleop.estop_latched_at_start"' in log.read_text()


def _read_all(path: Path, reader: str) -> int:
    """Messages read from ``path`` by the ``mcap`` package's ``make_reader`` (the summary
    and index: what Foxglove uses for a file) or ``NonSeekingReader``; raises as they do."""
    from mcap.reader import NonSeekingReader, make_reader

    with path.open("rb") as f:
        r = make_reader(f) if reader == "make_reader" else NonSeekingReader(f)
        return sum(1 for _ in r.iter_messages())


async def test_a_killed_recording_is_recovered_for_standard_tools(tmp_path: Path) -> None:
    """kill -9 of a recording ``racecar run``; the file then opens in neither of the
    ``mcap`` package's readers. ``racecar recording recover`` makes it one that both read,
    with every message the cut file held and the run's config kept."""
    from firmware_host.cli import main
    from firmware_host.recording.reader import iter_messages

    rig, config, _state = _setup(tmp_path)
    rec = tmp_path / "rec"
    async with rig.running():
        proc = await _start(config, tmp_path / "runtime.jsonl", "--record", str(rec))
        try:
            await wait_for(rig.driving, limit=15, what="the car driving")
            await anyio.sleep(2.0)  # recording
        finally:
            await _kill9(proc)
    (crashed,) = sorted(rec.glob("*.mcap"))
    held = sum(1 for _ in iter_messages(crashed))  # what the cut file holds, read linearly
    assert held > 100
    for reader in ("make_reader", "NonSeekingReader"):
        with pytest.raises(Exception):  # noqa: B017 - the point: the standard readers refuse it
            _read_all(crashed, reader)
    assert main(["recording", "recover", str(crashed)]) == 0
    assert _read_all(crashed, "make_reader") == held
    assert _read_all(crashed, "NonSeekingReader") == held
    assert crashed.with_name(crashed.name + ".crashed").exists()  # the original is kept
    from mcap.reader import make_reader

    with crashed.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == held
        names = {m.name for m in reader.iter_metadata()}
    assert {"racecar.config", "racecar.recording"} <= names, names
