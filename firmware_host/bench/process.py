"""The runtime as its own process: CPU of one core and peak RSS; and the machine.

``racecar run --config FILE`` runs against ``racecar simcar`` (another process, so the
simulated car's ray casting never counts against the runtime), single return (754
packets/s) or dual return (``--return-mode dual``, 1508 packets/s). After the runtime
logs ``runtime.ready`` and a warm-up, the runtime's CPU is ``psutil`` ``cpu_times``
(user + system) over a wall-clock window, in percent of one core. The packet rate it
saw in that window comes from its own health lines (``packets_hz``). Peak RSS is the
kernel's high-water mark (``VmHWM`` in /proc/PID/status) just before the stop, or the
largest RSS sampled where that is unavailable.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_host.bench.latency import LatencySpec, bench_config, simside_command
from firmware_host.child_process import stop_process
from firmware_host.config import to_toml


@dataclass
class CpuResult:
    """One process run's figures (``cpu_percent`` None with ``error`` when it failed)."""

    return_mode: str
    cpu_percent: float | None = None
    packets_per_s: float | None = None
    rss_peak_mb: float | None = None
    window_s: float = 0.0
    error: str | None = None
    notes: list[str] = field(default_factory=list)


def _wait_for(path: Path, text: str, timeout: float, proc: subprocess.Popen[bytes]) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        try:
            if text in path.read_text(errors="replace"):
                return True
        except FileNotFoundError:
            pass
        time.sleep(0.1)
    return False


def _peak_rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 2)  # kB
    except OSError:
        return None
    return None


def _health_rates(lines: list[str]) -> list[float]:
    rates: list[float] = []
    for line in lines:
        if '"health"' not in line:
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("event") == "health" and isinstance(rec.get("packets_hz"), (int, float)):
            rates.append(float(rec["packets_hz"]))
    return rates


def run_cpu(
    return_mode: str, workdir: Path, warmup: float, window: float, cpu: int | None = None
) -> CpuResult:
    """Measure ``racecar run`` against ``racecar simcar``; ``return_mode`` single or dual.

    ``cpu``: pin the runtime to that CPU (as the unit's ``CPUAffinity=``); the simulated
    car stays unpinned.
    """
    import psutil

    from firmware_host.sim_session import free_udp_port

    res = CpuResult(return_mode)
    out = workdir / (f"cpu-{return_mode}" + ("" if cpu is None else f"-pinned{cpu}"))
    out.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    cfg = bench_config(out, port, LatencySpec(f"cpu-{return_mode}"))
    config_path = out / "config.toml"
    config_path.write_text(to_toml(cfg))
    car_cmd = simside_command(cfg, config_path, warmup + window + 60.0, None)
    car_cmd += ["--return-mode", "dual" if return_mode == "dual" else "strongest"]
    run_log = out / "runtime.jsonl"
    with (out / "simcar.jsonl").open("w") as car_log, run_log.open("w") as rt_log:
        car = subprocess.Popen(
            car_cmd, stdout=car_log, stderr=subprocess.STDOUT, start_new_session=True
        )
        rt: subprocess.Popen[bytes] | None = None
        try:
            # The runtime gives the VESC 5 s to answer: start it once the pty is there.
            deadline = time.monotonic() + 30.0
            while not (out / "vesc").exists() and time.monotonic() < deadline:
                if car.poll() is not None:
                    break
                time.sleep(0.05)
            if car.poll() is not None:
                res.error = f"racecar simcar exited at start (see {out / 'simcar.jsonl'})"
                return res
            rt = subprocess.Popen(
                [sys.executable, "-m", "firmware_host", "run", "--config", str(config_path)],
                stdout=rt_log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            if cpu is not None:
                os.sched_setaffinity(rt.pid, {cpu})
            if not _wait_for(run_log, "runtime.ready", 40.0, rt):
                res.error = f"racecar run did not become ready (see {run_log})"
                return res
            time.sleep(warmup)
            proc = psutil.Process(rt.pid)
            offset = run_log.stat().st_size
            c0 = proc.cpu_times()
            t0 = time.monotonic()
            rss_max = proc.memory_info().rss
            while time.monotonic() - t0 < window:
                time.sleep(0.25)
                rss_max = max(rss_max, proc.memory_info().rss)
            c1 = proc.cpu_times()
            t1 = time.monotonic()
            busy = (c1.user - c0.user) + (c1.system - c0.system)
            res.window_s = round(t1 - t0, 2)
            res.cpu_percent = round(100.0 * busy / (t1 - t0), 2)
            peak = _peak_rss_mb(rt.pid)
            res.rss_peak_mb = peak if peak is not None else round(rss_max / 2**20, 2)
            with run_log.open(errors="replace") as fh:
                fh.seek(offset)
                rates = _health_rates(fh.read().splitlines())
            # The first health line of the window covers time before it: leave it out.
            rates = rates[1:] if len(rates) > 1 else rates
            if rates:
                res.packets_per_s = round(sum(rates) / len(rates), 1)
            if car.poll() is not None or rt.poll() is not None:
                res.error = "a process exited during the measurement"
        except psutil.Error as exc:
            res.error = f"could not measure the runtime process: {exc}"
        finally:
            if rt is not None:
                stop_process(rt)
            stop_process(car)
    return res


def machine() -> dict[str, Any]:
    """CPU model, core counts, Python version, OS and the load at the time."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    physical: int | None = None
    try:
        import psutil

        physical = psutil.cpu_count(logical=False)
    except ImportError:
        pass
    load = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    return {
        "cpu_model": model,
        "cores": os.cpu_count(),
        "physical_cores": physical,
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "platform": platform.platform(),
        "loadavg_at_start": load,
    }
