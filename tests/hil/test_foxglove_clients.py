"""The live view and the recordings against Foxglove's own reference libraries, in Node.

``@foxglove/ws-protocol``'s ``FoxgloveClient`` (with its default subprotocol
``foxglove.websocket.v1``, and with ``foxglove.sdk.v1``) connects to ``racecar sim --viz``,
subscribes to every advertised channel and decodes the first message of each with its
schema (``tests/foxglove/live_client.cjs``); every channel must deliver within 2 s of the
subscription. ``@mcap/core``, the reader the Foxglove and Lichtblick apps use, reads the
run's finished recording, one whose process was killed with SIGKILL, and that one after
``racecar recording recover`` (``tests/foxglove/read_mcap.cjs``). Skipped, with the reason, where Node.js or npm is
missing or the npm install fails; the install is done once per test session.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from firmware_host.sim_session import runs_as_deployed

pytestmark = pytest.mark.hil

SCRIPTS = Path(__file__).resolve().parents[1] / "foxglove"
DELIVERY_LIMIT_MS = 2000
# Every channel a sim run with the wall follower driving publishes.
EXPECTED_TOPICS = {
    "/velodyne/packets",
    "/scan",
    "/wall",
    "/safety/cone",
    "/safety/state",
    "/arbiter/input/navigation",
    "/arbiter/output",
    "/control/steps",
    "/vesc/telemetry",
    "/joystick",
    "/health",
}


@pytest.fixture(scope="session")
def node_modules(tmp_path_factory: pytest.TempPathFactory) -> Path:
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("Node.js and npm are needed for the Foxglove reference clients")
    root = tmp_path_factory.mktemp("foxglove-node")
    shutil.copy(SCRIPTS / "package.json", root / "package.json")
    try:
        proc = subprocess.run(
            [npm, "install", "--no-audit", "--no-fund", "--loglevel=error"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=180,
        )
    except subprocess.TimeoutExpired:
        pytest.skip("npm install of the Foxglove reference clients took over 180 s")
    if proc.returncode != 0:
        pytest.skip(f"npm install of the Foxglove reference clients failed: {proc.stderr[-500:]}")
    return root / "node_modules"


def run_node(node_modules: Path, script: str, *args: str, timeout: float = 60.0) -> Any:
    env = dict(os.environ, NODE_PATH=str(node_modules))
    proc = subprocess.run(
        ["node", str(SCRIPTS / script), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


class SimRun:
    """``racecar sim`` as a child process, its stdout read line by line."""

    def __init__(self, out: Path, *args: str) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_host", "sim", "--out", str(out), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for(self, text: str, timeout: float = 60.0) -> str:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for line in self.lines:
                    if text in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"no {text!r} from racecar sim: {self.lines[-20:]}")
                self._cond.wait(min(left, 0.2))

    def recordings(self) -> list[Path]:
        return sorted(self.out.glob("*.mcap"))


@pytest.fixture(scope="module")
def viz_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[SimRun, str]]:
    out = tmp_path_factory.mktemp("viz-sim")
    with runs_as_deployed():  # a module's fixture: racecar sim inherits the priority
        run = SimRun(out, "--viz", "127.0.0.1:0", "--record", "--duration", "10")
    try:
        url = run.wait_for("live view: ws://").split("live view: ", 1)[1].split()[0]
        # A viewer that joins late: the runtime is up and the wall follower drives.
        run.wait_for("active=navigation")
        yield run, url
    finally:
        try:
            run.proc.wait(timeout=60)
        finally:
            if run.proc.poll() is None:
                run.proc.kill()
                run.proc.wait()


def test_reference_client_gets_every_channel_within_2_s(
    node_modules: Path, viz_run: tuple[SimRun, str]
) -> None:
    _run, url = viz_run
    env = dict(os.environ, NODE_PATH=str(node_modules))
    # Both subprotocol names at once: the client's default (foxglove.websocket.v1) and the SDK's.
    procs = {
        name: subprocess.Popen(
            ["node", str(SCRIPTS / "live_client.cjs"), url, name, "7000"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name in ("default", "foxglove.sdk.v1")
    }
    results = {}
    for name, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 0, stderr
        results[name] = json.loads(stdout.strip().splitlines()[-1])
    assert results["default"]["requested"] == "foxglove.websocket.v1"
    for name, res in results.items():
        assert res["error"] is None, (name, res["error"])
        assert res["subprotocol"] == res["requested"], name
        assert res["serverInfo"]["name"] == "racecar"
        by_topic = {c["topic"]: c for c in res["channels"]}
        assert set(by_topic) >= EXPECTED_TOPICS, (name, sorted(by_topic))
        for topic, c in by_topic.items():
            assert c["error"] is None, (name, topic, c["error"])
            assert c["latencyMs"] is not None, (name, topic, "no message")
            assert c["latencyMs"] <= DELIVERY_LIMIT_MS, (name, topic, c["latencyMs"])
            assert c["fields"], (name, topic)
        assert {"connected", "axes", "buttons"} <= set(by_topic["/joystick"]["fields"])
        assert "ranges" in by_topic["/scan"]["fields"]
        assert by_topic["/scan"]["schemaName"] == "foxglove.LaserScan"
        assert "entities" in by_topic["/wall"]["fields"]


def _check_topics(result: dict[str, Any]) -> None:
    topics = result["topics"]
    assert set(topics) >= EXPECTED_TOPICS, sorted(topics)
    for topic, t in topics.items():
        assert t["count"] > 0 and t["error"] is None, (topic, t)
        assert t["fields"], topic


def test_finished_recording_reads_with_mcap_core(
    node_modules: Path, viz_run: tuple[SimRun, str]
) -> None:
    run, _url = viz_run
    assert run.proc.wait(timeout=90) == 0, run.lines[-20:]
    files = run.recordings()
    assert files
    for result in run_node(node_modules, "read_mcap.cjs", *map(str, files)):
        assert result["reader"] == "indexed", result["indexedError"]
        assert result["done"] and result["error"] is None
        _check_topics(result)


def test_killed_recording_reads_with_mcap_core(node_modules: Path, tmp_path: Path) -> None:
    psutil = pytest.importorskip("psutil")
    run = SimRun(tmp_path, "--record", "--duration", "60")
    children: list[Any] = []
    try:
        run.wait_for("active=navigation")
        run.wait_for("t=  3.")  # a few seconds of driving on file
        children = psutil.Process(run.proc.pid).children(recursive=True)
        # SIGKILL: no cleanup at all, as in a power loss or the OOM killer.
        run.proc.send_signal(signal.SIGKILL)
        run.proc.wait(timeout=10)
    finally:
        for child in children:  # the simulated car, in its own session: SIGKILL'd too
            with contextlib.suppress(psutil.NoSuchProcess):
                child.kill()
        if run.proc.poll() is None:
            run.proc.kill()
            run.proc.wait()
    files = run.recordings()
    assert files and files[-1].stat().st_size > 0
    killed = files[-1]
    recovered = tmp_path / "recovered.mcap"
    proc = subprocess.run(
        [
            *(sys.executable, "-m", "firmware_host", "recording", "recover"),
            *(str(killed), "--output", str(recovered)),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    as_killed, as_recovered = run_node(node_modules, "read_mcap.cjs", str(killed), str(recovered))
    # A killed writer leaves no summary: the indexed reader refuses the file, and the
    # streaming reader reads every whole record up to where the writing stopped.
    assert as_killed["indexedError"], "a killed file unexpectedly has an index"
    assert as_killed["reader"] == "stream" and as_killed["error"] is None, as_killed
    assert not as_killed["done"]
    _check_topics(as_killed)
    # racecar recording recover makes it a complete file: the indexed reader opens it, with
    # every message the streaming reader saw.
    assert as_recovered["reader"] == "indexed", as_recovered["indexedError"]
    assert as_recovered["done"] and as_recovered["error"] is None
    _check_topics(as_recovered)
    counts = {t: v["count"] for t, v in as_recovered["topics"].items()}
    assert counts == {t: v["count"] for t, v in as_killed["topics"].items()}
