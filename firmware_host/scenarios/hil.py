"""HIL mode: the real runtime against the simulated car, over real transports, in real time.

The simulated car of the scenario runs as its own process
(``firmware_host.scenarios.hil_car``, in the simulated-car session of
``firmware_host.sim_session``, as ``racecar sim`` runs ``racecar simcar``): it
streams Velodyne datagrams to a free loopback UDP port, serves its VESC on a pty and
plays ``"<run.enable_at> hold RB"`` into a joystick FIFO, all in a temporary directory,
and ends itself at the goal or when the run's time is up. The
:class:`~firmware_host.runtime.Runtime` runs here, with its ordinary drivers, and is
stopped (it sends its zero) when the car's process ends. A separate process, because
on a loaded 2-core machine one event loop carrying both the car's 754 packets/s and the
runtime falls behind real time (the sensor stalls and safety stops the car for stale
scans); that is a limit of the test rig, not something the runtime should be judged on.

Sim time is the car's clock; ``car.json`` gives its zero on the (system-wide) monotonic
clock, so the time the runtime's navigation gate opened is converted to sim time. The
joystick script starts when the runtime opens the FIFO, so autonomy starts a little
after ``enable_at``; the metrics count from the recorded time in both modes.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import anyio

from firmware_host.arbiter import NAVIGATION
from firmware_host.config import Config, replace, to_toml
from firmware_host.metrics import read_truth
from firmware_host.scenarios.record import CommandLog, Progress, RunRecord
from firmware_host.scenarios.schema import Scenario, ScenarioError
from firmware_host.scenarios.setup import run_limit
from firmware_host.sim_session import CarProcess, free_udp_port, simulated_car_session

MONITOR_PERIOD = 0.02


def read_commands(path: Path) -> CommandLog:
    """``commands.csv`` back into a :class:`CommandLog`."""
    import csv

    log = CommandLog()
    if not path.exists():
        return log
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            log.t.append(float(row["t"]))
            log.mode.append(row["mode"])
            log.speed.append(float(row["speed"]))
            log.steering.append(float(row["steering"]))
    return log


def _prepare(scenario: Scenario, out_dir: Path) -> None:
    if not scenario.source or not Path(scenario.source).is_file():
        raise ScenarioError(["HIL mode needs the scenario as a file"], scenario.source or "?")
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("car.json", "truth.csv", "commands.csv"):
        (out_dir / stale).unlink(missing_ok=True)


def _car_command(
    scenario: Scenario, config_path: Path, seed: int, out_dir: Path, cfg: Config
) -> list[str]:
    """The scenario's simulated car process, on the transports ``cfg`` points at."""
    return [
        sys.executable,
        "-m",
        "firmware_host.scenarios.hil_car",
        "--scenario",
        str(scenario.source),
        "--config",
        str(config_path),
        "--seed",
        str(seed),
        "--out",
        str(out_dir),
        "--lidar-port",
        str(cfg.lidar.port),
        "--vesc",
        cfg.vesc.port,
        "--joystick",
        cfg.joystick.device,
    ]


def _read_t0(out_dir: Path) -> float | None:
    try:
        return float(json.loads((out_dir / "car.json").read_text())["t0"])
    except (OSError, ValueError, KeyError):
        return None


async def run_hil(
    scenario: Scenario,
    cfg: Config,
    *,
    seed: int,
    out_dir: Path,
    trial: int = 0,
    progress: Progress | None = None,
    startup_timeout: float = 20.0,
) -> RunRecord:
    """Run one trial of ``scenario`` in real time; truth goes to ``out_dir``."""
    _prepare(scenario, out_dir)
    limit = run_limit(scenario)
    with tempfile.TemporaryDirectory(prefix="racecar-hil-") as tmp:
        port = free_udp_port()
        config_path = out_dir / "config.toml"
        config_path.write_text(to_toml(cfg))
        run_cfg = replace(
            cfg,
            lidar={"host": "127.0.0.1", "port": port, "sensor_ip": "127.0.0.1"},
            vesc={"transport": "serial", "port": str(Path(tmp) / "vesc")},
            joystick={"device": str(Path(tmp) / "joystick")},
        )
        # The car's FIFO must exist before the runtime's joystick driver looks for it.
        os.mkfifo(run_cfg.joystick.device)
        car = CarProcess(
            _car_command(scenario, config_path, seed, out_dir, run_cfg), out_dir / "simcar.stderr"
        )
        enable_mono = math.nan
        wall0 = time.perf_counter()
        async with simulated_car_session(
            run_cfg, car, startup_timeout=startup_timeout, settle=0.0
        ) as session:
            runtime = session.runtime
            t0: float | None = None
            next_progress = 0.0
            deadline = anyio.current_time() + limit + startup_timeout + 10.0
            while session.car_running() and anyio.current_time() < deadline:
                await anyio.sleep(MONITOR_PERIOD)
                now = anyio.current_time()
                if math.isnan(enable_mono) and runtime.stack.arbiter.gate(NAVIGATION):
                    enable_mono = now
                if t0 is None:
                    t0 = _read_t0(out_dir)
                if progress is not None and t0 is not None and now - t0 >= next_progress:
                    progress(scenario.name, trial, now - t0, time.perf_counter() - wall0)
                    next_progress = now - t0 + 0.25
                if session.done.is_set():
                    break
            session.request_stop("scenario over")
            with anyio.move_on_after(5.0):  # the runtime's clean stop: its zero goes out
                await session.done.wait()
        code = session.exit_code if session.exit_code is not None else 1
    wall = time.perf_counter() - wall0
    try:
        info = json.loads((out_dir / "car.json").read_text())
    except (OSError, ValueError) as exc:
        raise RuntimeError(
            f"the simulated car wrote no car.json; see {out_dir / 'simcar.stderr'}"
        ) from exc
    t0f = float(info["t0"])
    sim_time = float(info.get("sim_time") or 0.0)
    if not sim_time and (out_dir / "truth.csv").exists():
        tr = read_truth(out_dir / "truth.csv")
        sim_time = float(tr.t[-1]) if len(tr) else 0.0
    record = RunRecord(
        scenario=scenario.name,
        trial=trial,
        seed=seed,
        mode="hil",
        out_dir=out_dir,
        commands=read_commands(out_dir / "commands.csv"),
        enable_time=(enable_mono - t0f) if math.isfinite(enable_mono) else scenario.run.enable_at,
        sim_time=sim_time,
        wall_time=wall,
        goal_time=info.get("goal_time"),
        exit_code=code,
        stale_stops=runtime.stats.lidar_stale,
    )
    if not math.isfinite(enable_mono):
        record.notes.append("the navigation gate never opened (did the runtime start?)")
    if progress is not None:
        progress(scenario.name, trial, sim_time, wall)
    return record


def run_hil_sync(
    scenario: Scenario,
    cfg: Config,
    *,
    seed: int,
    out_dir: Path,
    trial: int = 0,
    progress: Progress | None = None,
) -> RunRecord:
    """:func:`run_hil` on a fresh event loop."""

    async def main() -> RunRecord:
        return await run_hil(
            scenario, cfg, seed=seed, out_dir=out_dir, trial=trial, progress=progress
        )

    return anyio.run(main)
