"""End to end (issue 20): ``racecar run`` against ``racecar simcar``, the LIDAR's packets
passing through a UDP relay in the test that drops or adds them.

The simulated car stands in ``long_corridor`` with a post in its path 0.95 m ahead, and
autonomy enabled: the follower (the lab report's law, which does not steer around a post)
would drive, and safety holds it. (Starting there, not driving there, keeps the test's
set-up independent of how well a loaded machine keeps up.) Then the relay makes the post invisible:

- it drops the packets that look ahead (those whose rotor azimuth is within 15 degrees
  of the car's forward direction, about 63 of 753 a second): the hole reads ``inf``;
- or it adds a second stream from the same address and port, a clear corridor with
  timestamps 0.25 s ahead of the sensor's.

The car must stay short of the post: the ground truth (``truth.csv``) shows how far it
went after the relay began, and whether it hit anything.
"""

from __future__ import annotations

import csv
import socket
import subprocess
from dataclasses import dataclass
from pathlib import Path

import anyio
import pytest

from firmware_host.child_process import stop_process
from firmware_host.config import default_sim_config, replace, to_toml
from firmware_host.sim_session import (
    free_udp_port,
    raise_car_priority,
    sim_config,
    simcar_command,
)
from tests.faults.harness import HOUR_US, TIMESTAMP_OFFSET, corridor_packets, stamp
from tests.hil.runtime_rig import wait_for
from tests.hil.test_runtime_process import child_env, racecar

pytestmark = pytest.mark.hil

POST_X = 3.0  # m along the corridor; the car starts at x = 0, 1 m left of the right wall
WATCH_S = 6.0  # how long the relay's fault lasts: longer than safety.hold_max (4 s)

WORLD = f"""
name = "corridor_with_post"
description = "long_corridor with a post in the car's path"
wall_height = 0.6
walls = [
  [-1.0, -1.2, 49.0, -1.2],
  [-1.0, 1.2, 49.0, 1.2],
  [-1.0, -1.2, -1.0, 1.2],
  [49.0, -1.2, 49.0, 1.2],
]
[start]
x = {POST_X - 0.95}
y = -0.2
yaw = 0.0
[[obstacles]]
radius = 0.1
height = 1.0
x = {POST_X}
y = -0.2
name = "post"
"""


@dataclass
class Relay:
    """Forwards the simulated LIDAR's datagrams to the runtime; ``mode`` says how."""

    listen: socket.socket
    target: tuple[str, int]
    forward_az_cdeg: int  # the sensor azimuth that looks straight ahead of the car
    replay: tuple[bytes, ...] = ()
    mode: str = "pass"  # "pass", "drop_ahead" or "second_stream"
    dropped: int = 0
    added: int = 0
    forwarded: int = 0
    fault_ts_us: int | None = None  # the sensor time when the mode first changed
    _i: int = 0

    def _ahead(self, payload: bytes) -> bool:
        az = int.from_bytes(payload[2:4], "little")  # the first block's azimuth
        off = (az - self.forward_az_cdeg + 18000) % 36000 - 18000
        return -1500 - 480 <= off <= 1500  # the packet spans about 4.8 deg after az

    async def run(self) -> None:
        sock = self.listen
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
            out.bind(("127.0.0.1", 0))
            while True:
                await anyio.wait_readable(sock)
                while True:
                    try:
                        payload = sock.recv(65536)
                    except BlockingIOError:
                        break
                    self._send(out, payload)

    def _send(self, out: socket.socket, payload: bytes) -> None:
        if self.mode != "pass" and self.fault_ts_us is None and len(payload) == 1206:
            self.fault_ts_us = int.from_bytes(
                payload[TIMESTAMP_OFFSET : TIMESTAMP_OFFSET + 4], "little"
            )
        if self.mode == "drop_ahead" and len(payload) == 1206 and self._ahead(payload):
            self.dropped += 1
            return
        out.sendto(payload, self.target)
        self.forwarded += 1
        if self.mode == "second_stream" and len(payload) == 1206:
            ts = int.from_bytes(payload[TIMESTAMP_OFFSET : TIMESTAMP_OFFSET + 4], "little")
            fake = stamp(self.replay[self._i % len(self.replay)], (ts + 250_000) % HOUR_US)
            self._i += 1
            out.sendto(fake, self.target)
            self.added += 1


def _truth(path: Path) -> list[dict[str, float]]:
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _events(log: Path, name: str) -> list[str]:
    return [ln for ln in log.read_text().splitlines() if f'"event": "{name}"' in ln]


async def _run_past_the_post(tmp_path: Path, mode: str) -> tuple[list[dict[str, float]], Relay]:
    """Safety holds the car at the post; then the relay turns to ``mode`` for ``WATCH_S``."""
    world = tmp_path / "corridor_with_post.toml"
    world.write_text(WORLD)
    port = free_udp_port()
    cfg = replace(
        sim_config(default_sim_config(), tmp_path, port, None, None, None),
        logging={"format": "json", "summary_interval": 0.5},
        # The lab report's wall follower drives straight at the post (the pursuit law
        # steers around a free-standing post); then only safety stands between them.
        follower={"law": "report"},
    )
    config = tmp_path / "racecar.toml"
    config.write_text(to_toml(cfg))
    # Clear corridor data for the second stream, ray-cast before anything runs.
    replay = corridor_packets(cfg) if mode == "second_stream" else ()
    listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listen.bind(("127.0.0.1", 0))
    listen.setblocking(False)
    relay = Relay(
        listen,
        ("127.0.0.1", port),
        forward_az_cdeg=round(cfg.lidar.mount_yaw_deg * 100) % 36000,
        replay=replay,
    )
    sim_log = (tmp_path / "simcar.jsonl").open("w")
    run_log = tmp_path / "runtime.jsonl"
    out = run_log.open("w")
    simcar = subprocess.Popen(  # noqa: ASYNC220 - returns at once; the test polls it
        # The car sends to the relay; the runtime listens on the config's port.
        simcar_command(
            replace(cfg, lidar={"port": listen.getsockname()[1]}),
            config,
            world=str(world),
            duration=120.0,
            out=tmp_path,
        ),
        stdout=sim_log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env=child_env(),
    )
    raise_car_priority(simcar.pid)  # as the sim session does: it stands for hardware
    runtime = subprocess.Popen(  # noqa: ASYNC220 - returns at once; the test polls it
        racecar("run", "--config", str(config)),
        stdout=out,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env=child_env(),
    )
    try:
        async with anyio.create_task_group() as tg:
            tg.start_soon(relay.run)

            def held_at_post() -> bool:
                assert runtime.poll() is None, run_log.read_text()[-3000:]
                # Slowed by the cap, the car stops where not even a creep fits (no_path).
                return any(
                    '"safety": "stop"' in ln
                    and any(f'"safety_reason": "{r}"' in ln for r in ("obstacle", "ttc", "no_path"))
                    and '"active": "safety"' in ln
                    for ln in _events(run_log, "health")
                )

            await wait_for(held_at_post, limit=120, what="safety holding the car at the post")
            await anyio.sleep(1.0)  # stopped
            relay.mode = mode
            await anyio.sleep(WATCH_S)
            tg.cancel_scope.cancel()
    finally:
        stop_process(runtime, timeout=10.0)
        stop_process(simcar, timeout=10.0)
        out.close()
        sim_log.close()
        listen.close()
    return _truth(tmp_path / "truth.csv"), relay


def _travel_after(
    truth: list[dict[str, float]], t_fault: float
) -> tuple[float, float, float, bool]:
    """From the truth rows: where the car was when the fault began (sim time ``t_fault``,
    the simulated sensor's clock), its speed then, the furthest it got afterwards, and
    whether it hit anything."""
    before = [r for r in truth if r["t"] <= t_fault]
    after = [r for r in truth if r["t"] > t_fault]
    assert before and after, (t_fault, truth[0]["t"], truth[-1]["t"])
    x0 = before[-1]["x"]
    return x0, before[-1]["speed"], max(r["x"] for r in after), any(r["collided"] for r in truth)


@pytest.mark.parametrize("mode", ["drop_ahead", "second_stream"])
async def test_the_car_stays_short_of_a_post_it_cannot_see(tmp_path: Path, mode: str) -> None:
    truth, relay = await _run_past_the_post(tmp_path, mode)
    assert relay.fault_ts_us is not None
    x0, v0, x1, hit = _travel_after(truth, relay.fault_ts_us / 1e6)
    print(
        f"{mode}: at rest at x={x0:.3f} (speed {v0:.3f}; post at {POST_X}); furthest after "
        f"the fault x={x1:.3f} (+{x1 - x0:.3f} m); dropped {relay.dropped}, added "
        f"{relay.added}, collided={hit}"
    )
    assert abs(v0) < 0.05 and x0 < POST_X, "the car was not at rest before the post"
    assert relay.dropped > 100 or relay.added > 1000, "the relay did not act"
    assert not hit, "the car hit something"
    assert x1 - x0 < 0.05, f"the car went on {x1 - x0:.2f} m towards the post it cannot see"
    log = (tmp_path / "runtime.jsonl").read_text()
    if mode == "second_stream":
        assert '"velodyne_second_stream"' in log
