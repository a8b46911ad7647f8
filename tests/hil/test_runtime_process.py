"""``racecar run --config FILE`` as a real process, against the simulated devices in this one.

What systemd sees: the exit code, the notify socket, and what the motor was told last.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import anyio
import pytest

from firmware_host.config import replace, to_toml
from tests.hil.runtime_rig import NotifySocket, Rig, wait_for

pytestmark = pytest.mark.hil

REPO = Path(__file__).resolve().parents[2]


def racecar(*args: str) -> list[str]:
    return [sys.executable, "-m", "firmware_host", *args]


def run_with_config(config: Path) -> subprocess.CompletedProcess[str]:
    """``racecar run --config CONFIG`` to its end (at most 60 s), output captured."""
    return subprocess.run(
        racecar("run", "--config", str(config)),
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )


def child_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    env["PYTHONPATH"] = str(REPO)
    env.update(extra)
    return env


async def test_sigterm_zeroes_the_motor_sends_stopping_and_exits_0_within_1_s(
    tmp_path: Path,
) -> None:
    rig = Rig(tmp_path)
    config = tmp_path / "racecar.toml"
    config.write_text(to_toml(replace(rig.cfg, logging={"format": "json"})))
    sd = NotifySocket(str(tmp_path / "notify"))
    env = child_env(NOTIFY_SOCKET=sd.address, WATCHDOG_USEC="400000")
    log = (tmp_path / "runtime.jsonl").open("wb")
    try:
        async with rig.running(), anyio.create_task_group() as tg:
            tg.start_soon(sd.run)
            proc = await anyio.open_process(
                racecar("run", "--config", str(config)), env=env, stdout=log, stderr=log
            )
            try:
                await wait_for(lambda: "READY=1" in sd.texts(), limit=30, what="READY=1")
                await wait_for(rig.driving, limit=15, what="the car driving")
                await wait_for(lambda: "WATCHDOG=1" in sd.texts(), what="a ping")
                t_sig = anyio.current_time()
                proc.send_signal(signal.SIGTERM)
                with anyio.fail_after(5):
                    code = await proc.wait()
                t_exit = anyio.current_time()
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            await anyio.sleep(0.1)  # the rig keeps serving: nothing may follow the zero
            tg.cancel_scope.cancel()
    finally:
        log.close()
        sd.close()

    output = (tmp_path / "runtime.jsonl").read_text()
    assert code == 0, output[-3000:]
    assert t_exit - t_sig < 1.0, f"exit took {t_exit - t_sig:.3f} s"
    texts = sd.texts()
    assert "STOPPING=1" in texts
    assert texts.index("READY=1") < texts.index("STOPPING=1")
    after = rig.applied_since(t_sig)
    assert after, "no command reached the VESC after SIGTERM"
    assert after[-1].is_zero
    assert after[-1].mode == ("brake" if rig.cfg.vesc.stop_mode == "brake" else "rpm")
    assert '"runtime.zero_sent"' in output and '"SIGTERM"' in output
    print(
        f"SIGTERM -> zero at the VESC +{1e3 * (after[-1].t - t_sig):.0f} ms, "
        f"exit 0 +{1e3 * (t_exit - t_sig):.0f} ms"
    )


def test_bad_config_exits_2_naming_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[lidar]\nport = 70000\n[vesc]\nstop_mod = "rpm"\n')
    res = run_with_config(bad)
    assert res.returncode == 2
    assert "lidar.port" in res.stderr and "65535" in res.stderr
    assert "stop_mod" in res.stderr and "stop_mode" in res.stderr  # unknown key, allowed names


def test_missing_vesc_exits_1_naming_the_device(tmp_path: Path) -> None:
    rig = Rig(tmp_path, with_lidar=False)
    missing = tmp_path / "no-vesc"
    config = tmp_path / "racecar.toml"
    config.write_text(to_toml(replace(rig.cfg, vesc={"port": str(missing)})))
    res = run_with_config(config)
    assert res.returncode == 1
    assert "VESC" in res.stderr and str(missing) in res.stderr
    assert "USB cable" in res.stderr and "dialout" in res.stderr


def test_taken_lidar_port_exits_1_naming_the_port(tmp_path: Path) -> None:
    rig = Rig(tmp_path, with_lidar=False)
    config = tmp_path / "racecar.toml"
    config.write_text(to_toml(rig.cfg))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("127.0.0.1", rig.port))
        res = run_with_config(config)
    assert res.returncode == 1
    assert f"LIDAR: cannot bind UDP 127.0.0.1:{rig.port}" in res.stderr
    assert "in use" in res.stderr.lower()
