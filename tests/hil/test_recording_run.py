"""Recording a real run: the runtime against the simulated car, over real transports.

One short recorded run (the runtime beside the simulated car's own process, the
recorder and the live view wired as ``racecar run|sim --record --viz`` wire them, a
WebSocket client watching) serves three checks: the file reopens with the ``mcap``
reader, a WebSocket client saw scans, and replaying the file reproduces the recorded
commands exactly. A fourth test stops a ``racecar run`` process with SIGTERM and reads
the recording it left.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import signal
import struct
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import anyio
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("mcap")
pytest.importorskip("websockets")

import websockets
from mcap.reader import make_reader
from websockets.typing import Subprotocol

from firmware_host.commands.run import open_outputs
from firmware_host.config import Config, config_from_dict, default_sim_config, replace, to_toml
from firmware_host.recording.channels import (
    CONFIG_METADATA,
    PACKET_SCHEMA_NAME,
    TOPIC_CONE,
    TOPIC_HEALTH,
    TOPIC_INPUT_PREFIX,
    TOPIC_JOYSTICK,
    TOPIC_OUTPUT,
    TOPIC_PACKETS,
    TOPIC_SAFETY_STATE,
    TOPIC_SCAN,
    TOPIC_STEPS,
    TOPIC_TELEMETRY,
    TOPIC_WALL,
)
from firmware_host.recording.reader import (
    decode_packet,
    read_json,
    read_metadata,
    read_recorded_packets_with_seq,
    recording_files,
    summarize_recording,
)
from firmware_host.recording.replay import (
    ReplayResult,
    compare_outputs,
    outputs_from_messages,
    replay_steps,
)
from firmware_host.sim_session import (
    CarProcess,
    free_udp_port,
    runs_as_deployed,
    sim_config,
    simcar_command,
    simulated_car_session,
    wait_for,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

pytestmark = pytest.mark.hil

DRIVE_S = 6.0  # seconds of driving after the runtime is ready
REPO = Path(__file__).resolve().parents[2]


def simulated_car(cfg: Config, out: Path, script: str = "0.5 hold RB") -> CarProcess:
    """``racecar simcar`` as ``cfg`` (a ``sim_config``) expects it: pty, FIFO, loopback UDP."""
    config_path = out / "simcar.toml"
    config_path.write_text(to_toml(cfg))
    return CarProcess(
        simcar_command(cfg, config_path, script=script, out=out), out / "simcar.jsonl"
    )


async def watch_scans(url: str, got: dict[str, Any]) -> None:
    """A Foxglove WebSocket client: subscribe to /scan and count the messages."""
    async with websockets.connect(
        url,
        subprotocols=[Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")],
        open_timeout=10,
    ) as ws:
        channels: dict[str, dict[str, Any]] = {}
        while TOPIC_SCAN not in channels:
            msg = json.loads(await ws.recv())
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        got["channel"] = channels[TOPIC_SCAN]
        sub = {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": got["channel"]["id"]}]}
        await ws.send(json.dumps(sub))
        while True:
            frame = await ws.recv()
            if isinstance(frame, bytes) and frame[0] == 0x01:  # message data
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                if sub_id == 7:
                    got["scans"] = got.get("scans", 0) + 1
                    got.setdefault("first", frame[13:])


@dataclasses.dataclass
class RecordedRun:
    cfg: Config
    recording: Path
    exit_code: int
    ws: dict[str, Any]
    latency: dict[str, float]


async def _recorded_run(
    out: Path, script: str = "0.5 hold RB", drive_s: float = DRIVE_S
) -> RecordedRun:
    cfg = sim_config(default_sim_config(), out, free_udp_port(), None, None, None)
    # The wiring of racecar run/sim: --record DIR --viz 127.0.0.1:0 (any free port).
    outputs = open_outputs(cfg, str(out / "rec"), "127.0.0.1:0")
    assert outputs.recorder is not None and outputs.view is not None
    assert outputs.view.channels is outputs.recorder  # one set of channels, two sinks
    ws: dict[str, Any] = {}
    code = -1
    try:
        async with simulated_car_session(
            outputs.cfg,
            simulated_car(cfg, out, script),
            listeners=outputs.listeners,
            on_exit=outputs.on_exit,
        ) as session:
            runtime = session.runtime
            assert await session.ready(30.0), "the runtime did not start"
            async with anyio.create_task_group() as tg:
                tg.start_soon(watch_scans, outputs.view.url, ws)
                await anyio.sleep(drive_s)
                session.request_stop("test over")
                await session.done.wait()
                tg.cancel_scope.cancel()
        code = session.exit_code if session.exit_code is not None else -1
    finally:
        outputs.close()
    return RecordedRun(outputs.cfg, out / "rec", code, ws, dict(runtime.stats.latency.summary_ms()))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> RecordedRun:
    out = tmp_path_factory.mktemp("recorded-run")
    with runs_as_deployed():  # a module's fixture: the per-test priority is not set yet
        run: RecordedRun = anyio.run(_recorded_run, out)
    return run


def _replay(run: RecordedRun, cfg: Config | None = None) -> ReplayResult:
    return replay_steps(
        cfg or run.cfg,
        read_recorded_packets_with_seq(run.recording),
        read_json(run.recording, TOPIC_STEPS),
        read_json(run.recording, TOPIC_OUTPUT),
    )


# --------------------------------------------------------------------------- the file


def test_recorded_run_reopens_with_the_mcap_reader(recorded: RecordedRun) -> None:
    assert recorded.exit_code == 0
    (file,) = recording_files(recorded.recording)
    counts: Counter[str] = Counter()
    schemas: dict[str, tuple[str, str, str]] = {}
    with open(file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None  # finished cleanly
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            counts[channel.topic] += 1
            schemas[channel.topic] = (schema.name, schema.encoding, channel.message_encoding)
            if channel.message_encoding == "json":
                body = json.loads(message.data)
                assert isinstance(body["t"], float)
                assert message.log_time > 1_000_000_000 * 10**9  # wall-clock nanoseconds
        stats_counts = {
            summary.channels[cid].topic: n
            for cid, n in summary.statistics.channel_message_counts.items()
        }
    assert {t: n for t, n in stats_counts.items() if n} == dict(counts)

    # Every channel of the issue, with messages, in the schema it advertises.
    for topic in (
        TOPIC_PACKETS,
        TOPIC_SCAN,
        TOPIC_WALL,
        TOPIC_CONE,
        TOPIC_SAFETY_STATE,
        TOPIC_INPUT_PREFIX + "navigation",
        TOPIC_OUTPUT,
        TOPIC_TELEMETRY,
        TOPIC_JOYSTICK,
        TOPIC_HEALTH,
        TOPIC_STEPS,
    ):
        assert counts[topic] > 0, topic
    assert schemas[TOPIC_PACKETS] == (PACKET_SCHEMA_NAME, "protobuf", "protobuf")
    assert schemas[TOPIC_SCAN] == ("foxglove.LaserScan", "protobuf", "protobuf")
    assert schemas[TOPIC_WALL] == ("foxglove.SceneUpdate", "protobuf", "protobuf")
    assert schemas[TOPIC_CONE] == ("foxglove.SceneUpdate", "protobuf", "protobuf")
    for topic in (TOPIC_OUTPUT, TOPIC_SAFETY_STATE, TOPIC_TELEMETRY, TOPIC_STEPS):
        assert schemas[topic][1:] == ("jsonschema", "json"), topic

    # The counts agree with what the runtime did: a VLP-16 sends about 754 packets/s,
    # and every follower scan led to one /wall message and one "side" step.
    assert counts[TOPIC_PACKETS] > 300 * DRIVE_S
    steps = Counter(d["kind"] for d in read_json(file, TOPIC_STEPS))
    assert steps["side"] == counts[TOPIC_WALL]
    assert steps["cone"] == counts[TOPIC_CONE] == counts[TOPIC_SAFETY_STATE]
    assert counts[TOPIC_INPUT_PREFIX + "navigation"] <= steps["side"]
    assert steps["gate"] >= 1  # the script pressed RB

    # Packets: decodable, in sequence, with the arrival times the runtime saw.
    seqs = [seq for _t, seq, _p in read_recorded_packets_with_seq(file)]
    assert seqs == list(range(len(seqs)))
    t_first, _, payload = next(iter(read_recorded_packets_with_seq(file)))
    assert len(payload) == 1206 and isinstance(t_first, float)
    with open(file, "rb") as f:
        raw = next(m for _s, c, m in make_reader(f).iter_messages(topics=[TOPIC_PACKETS]))
    assert decode_packet(raw.data)[2] == payload

    # The run's config is in the file, for replay.
    (meta,) = read_metadata(file, CONFIG_METADATA)
    assert meta["toml"] == to_toml(recorded.cfg)


# --------------------------------------------------------------------------- the live view


def test_websocket_client_receives_scans_during_the_run(recorded: RecordedRun) -> None:
    from google.protobuf import (  # type: ignore[import-untyped]
        descriptor_pb2,
        descriptor_pool,
        message_factory,
    )

    ws = recorded.ws
    assert ws.get("scans", 0) >= 1, "the WebSocket client received no /scan message"
    channel = ws["channel"]
    assert channel["schemaName"] == "foxglove.LaserScan" and channel["encoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
    scan = cls.FromString(ws["first"])
    assert scan.frame_id == "base_link"
    assert len(scan.ranges) > 100  # a whole rotation of bins


# --------------------------------------------------------------------------- replay


def test_replaying_the_recording_reproduces_the_recorded_commands_exactly(
    recorded: RecordedRun,
) -> None:
    recorded_outputs = outputs_from_messages(read_json(recorded.recording, TOPIC_OUTPUT))
    by_cause = Counter(o.cause for o in recorded_outputs)
    assert by_cause["side"] > 10 and by_cause["cone"] > 10 and by_cause["tick"] > 50
    # Which input won depends on how loaded the machine was (a starved loop drops
    # packets and safety holds the car); the comparison holds either way.
    assert {o.active for o in recorded_outputs} & {"navigation", "safety"}

    result = _replay(recorded)
    assert result.notes == [] and result.stamp_mismatches == 0
    # Bit-exact speed and steering, the same active input, in the same order; the
    # scan-caused ones also carry the same scan.
    assert [(o.op, o.cause, o.seq) for o in result.outputs] == [
        (o.op, o.cause, o.seq) for o in recorded_outputs
    ]
    assert [(o.speed, o.steering, o.active) for o in result.outputs] == [
        (o.speed, o.steering, o.active) for o in recorded_outputs
    ]
    assert compare_outputs(recorded_outputs, result.outputs).exact
    # And the follower's own commands, whether or not navigation won with them.
    nav = [
        (d["t"], d["speed"], d["steering"])
        for d in read_json(recorded.recording, TOPIC_INPUT_PREFIX + "navigation")
    ]
    assert nav and result.follower == nav
    assert result.side_scans == summarize_recording(recorded.recording).counts[TOPIC_WALL]


def test_replay_reproduces_teleop_gates_and_the_estop_exactly(tmp_path: Path) -> None:
    # Teleop drives with the sticks (its 50 Hz repeats), hands back to navigation, then
    # B latches the e-stop: the steps from the joystick replay in order too.
    script = (
        "0.3 hold RB; 0.8 hold LB; 0.9 axis LY -0.4; 1.1 axis RX 0.3; 2.0 axis RX 0.0;"
        " 2.4 release LB; 3.2 tap B"
    )
    run: RecordedRun = anyio.run(_recorded_run, tmp_path, script, 4.5)
    assert run.exit_code == 0
    steps = Counter(d["kind"] for d in read_json(run.recording, TOPIC_STEPS))
    assert steps["submit"] > 20 and steps["gate"] >= 3 and steps["estop"] >= 1
    recorded_outputs = outputs_from_messages(read_json(run.recording, TOPIC_OUTPUT))
    assert {o.active for o in recorded_outputs} >= {"teleop"}
    assert any(o.cause == "joystick" for o in recorded_outputs)
    result = _replay(run)
    assert result.notes == []
    assert [(o.op, o.speed, o.steering, o.active) for o in result.outputs] == [
        (o.op, o.speed, o.steering, o.active) for o in recorded_outputs
    ]
    assert result.outputs[-1].active is None  # latched: zero over everything


def test_replay_with_other_gains_commands_differently(recorded: RecordedRun) -> None:
    # The comparison can fail: the same scans through other gains steer differently
    # (the pursuit law's gain is its look-ahead).
    la = recorded.cfg.follower.lookahead_min
    result = _replay(recorded, replace(recorded.cfg, follower={"lookahead_min": la * 0.5}))
    nav = [
        (d["t"], d["speed"], d["steering"])
        for d in read_json(recorded.recording, TOPIC_INPUT_PREFIX + "navigation")
    ]
    assert len(result.follower) == len(nav) and result.follower != nav
    assert [t for t, _, _ in result.follower] == [t for t, _, _ in nav]  # the same scans
    assert result.side_scans == summarize_recording(recorded.recording).counts[TOPIC_WALL]
    recorded_outputs = outputs_from_messages(read_json(recorded.recording, TOPIC_OUTPUT))
    if any(o.active == "navigation" and o.steering != 0.0 for o in recorded_outputs):
        assert not compare_outputs(recorded_outputs, result.outputs).exact


# --------------------------------------------------------------------------- SIGTERM


async def test_sigterm_on_racecar_run_leaves_a_readable_recording(tmp_path: Path) -> None:
    out = tmp_path
    cfg = sim_config(default_sim_config(), out, free_udp_port(), None, None, None)
    cfg = replace(cfg, logging={"format": "json"})
    config_path = out / "car.toml"
    config_path.write_text(to_toml(cfg))
    car = simulated_car(cfg, out)
    ready = anyio.Event()
    lines: list[str] = []
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    car.start()
    try:
        await wait_for(Path(cfg.vesc.port).exists, 20.0, "the simulated car's pty")
        cmd = [sys.executable, "-m", "firmware_host", "run", "--config", str(config_path)]
        async with (
            anyio.create_task_group() as tg,
            await anyio.open_process(
                [*cmd, "--record", str(out / "rec")], stdout=-1, stderr=-2, env=env
            ) as proc,
        ):

            async def read_logs() -> None:
                assert proc.stdout is not None
                buf = b""
                async for chunk in proc.stdout:
                    buf += chunk
                    *done, buf = buf.split(b"\n")
                    for line in done:
                        text = line.decode(errors="replace")
                        lines.append(text)
                        if "runtime.ready" in text:
                            ready.set()

            tg.start_soon(read_logs)
            with anyio.fail_after(60):
                await ready.wait()
            # Drive a little: the navigation gate opens at 0.5 s of sim time.
            await anyio.sleep(2.5)
            proc.send_signal(signal.SIGTERM)
            with anyio.fail_after(30):
                code = await proc.wait()
            tg.cancel_scope.cancel()
    finally:
        await car.stop(10.0)
    logs = "\n".join(lines)
    assert code == 0, logs[-3000:]
    assert "runtime.stopping" in logs and "recording_closed" in logs

    s = summarize_recording(out / "rec")
    assert s.truncated == []  # finished: summary and index written
    assert s.counts[TOPIC_PACKETS] > 500 and s.counts[TOPIC_OUTPUT] > 20
    assert s.counts.get(TOPIC_STEPS, 0) > 0
    # The recording the process left replays to the same commands.
    (meta,) = read_metadata(out / "rec", CONFIG_METADATA)
    assert "[recording]\nenabled = true" in meta["toml"]
    run_cfg = config_from_dict(tomllib.loads(meta["toml"]))
    run = RecordedRun(cfg=run_cfg, recording=out / "rec", exit_code=code, ws={}, latency={})
    recorded_outputs = outputs_from_messages(read_json(out / "rec", TOPIC_OUTPUT))
    assert compare_outputs(recorded_outputs, _replay(run).outputs).exact
