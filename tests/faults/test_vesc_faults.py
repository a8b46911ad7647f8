"""VESC faults against the real runtime: unplug, line noise, a silent VESC, CAN send errors."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any, cast

import anyio
import anyio.lowlevel
import can
import pytest
from structlog.testing import capture_logs

from drivers.sim.vesc import SimVescCan
from drivers.vesc import protocol
from drivers.vesc.can_transport import VescCanTransport
from drivers.vesc.protocol import CommPacketId, Unframer
from drivers.vesc.serial_transport import VescSerialTransport
from firmware_host.control_stack import conversion
from tests.faults.harness import RecordingSimVesc, events, record_figure, rig, wait_for

pytestmark = pytest.mark.hil

#: The issue's bound: reconnected within 1 s of the replug.
RECONNECT_BOUND = 1.0


async def test_vesc_serial_unplugged_mid_drive(tmp_path: Path) -> None:
    with capture_logs() as logs:
        async with rig(tmp_path) as r:
            vesc = r.runtime.vesc
            await r.driving()
            dropped = r.runtime.stats.commands_dropped
            r.pty.unplug()
            await wait_for(lambda: not vesc.connected, 5.0)
            # Commands sent meanwhile are dropped and counted, never raised.
            await wait_for(lambda: r.runtime.stats.commands_dropped >= dropped + 10, 5.0)
            await anyio.sleep(0.5)  # several reconnect attempts against a missing device
            assert not r.done.is_set(), "the runtime survives the unplug"
            r.pty.open()  # the replug: a new pty, the /dev/vesc link re-pointed
            replug = anyio.current_time()
            await wait_for(lambda: vesc.connected, 5.0)
            reconnected = anyio.current_time()
            assert reconnected - replug <= RECONNECT_BOUND, reconnected - replug
            record_figure("vesc-unplug", "reconnect_after_replug_s", reconnected - replug)
            # Commands resume: the follower's command reaches the new pty.
            await wait_for(lambda: r.log.first_moving_after(replug) is not None, 5.0)
            assert vesc.counters.reconnects == 1
            assert vesc.counters.commands_dropped >= 10
    # Logged once for the outage (the retries stay quiet), and once for the reconnect.
    assert len(events(logs, "vesc.serial.disconnected")) == 1
    assert len(events(logs, "vesc.serial.unavailable")) == 0
    connected = events(logs, "vesc.serial.connected")
    assert [e["reconnect"] for e in connected] == [False, True]


class LineNoise:
    """Corrupts the host -> VESC byte stream on its way into the simulated VESC.

    The host's frames are re-cut from the stream; between them goes junk (with a fake
    frame header now and then), every frame is delivered in random-sized pieces, and every
    ``crc_every``-th command frame gets a bad CRC. What it did is counted, so the test can
    tell exactly which frames the VESC must have decoded.
    """

    def __init__(self, core: RecordingSimVesc, seed: int = 7, crc_every: int = 9) -> None:
        self.core = core
        self.rng = random.Random(seed)
        self.crc_every = crc_every
        self.cut = Unframer()
        self.frames = 0
        self.corrupted_motor = 0
        self.corrupted_servo = 0
        self.corrupted_other = 0
        self.junk_bytes = 0
        self._commands = 0
        self._handle = core.handle_bytes

    def install(self) -> None:
        """Put the noise between the pty and the simulated VESC."""
        self.core.handle_bytes = self.handle  # type: ignore[method-assign]

    def handle(self, data: bytes, now: float) -> bytes:
        out = bytearray()
        rng = self.rng
        for payload in self.cut.feed(data):
            self.frames += 1
            frame = bytearray(protocol.frame(payload))
            kind = payload[0]
            is_command = kind in (CommPacketId.SET_RPM, CommPacketId.SET_SERVO_POS)
            if is_command:
                self._commands += 1
                if self._commands % self.crc_every == 0:
                    frame[-3] ^= 0x5A  # a CRC byte: the frame must be dropped, once
                    if kind == CommPacketId.SET_RPM:
                        self.corrupted_motor += 1
                    else:
                        self.corrupted_servo += 1
            junk = bytes(rng.choice(b"\x00\x01\x04\x55\xaa\xff") for _ in range(rng.randrange(4)))
            if is_command and rng.random() < 0.2:
                # A short fake header: it eats the next 7 bytes, fails its CRC, and the
                # parser resyncs onto the real frame. (Only before a command frame, 8 or
                # 10 bytes long: before a 6-byte poll it would hold that frame back until
                # more bytes came, as the simulated VESC has no byte timeout.)
                junk += b"\x02\x04"
            self.junk_bytes += len(junk)
            piece = bytes(junk) + bytes(frame)
            # Partial frames: hand the VESC the bytes in pieces.
            while piece:
                n = rng.randrange(1, len(piece) + 1)
                out += self._handle(piece[:n], now)
                piece = piece[n:]
        return bytes(out)


async def test_vesc_garbage_partial_frames_bad_crc(tmp_path: Path) -> None:
    noises: list[LineNoise] = []

    def prepare(core: RecordingSimVesc) -> None:
        # Installed before the handshake: every frame of the run goes through the noise.
        noises.append(LineNoise(core))
        noises[0].install()
        # And noise the other way: junk before every reply the VESC sends.
        core.garbage = b"\x00\xff\x02\x07\x11"

    # Every tick writes (no unchanged command held back): the simulated VESC, unlike the
    # firmware, has no byte timeout, so a partial fake header holds the polls behind it
    # until the next command's bytes arrive, and the test counts frames through the noise.
    # The polls at 50 Hz, so 1.5 s carries enough replies through the noise to count.
    every_tick = {"vesc": {"resend_interval": 0.01, "poll_hz": 50.0}}
    async with rig(tmp_path, prepare=prepare, sections=every_tick) as r:
        noise = noises[0]
        vesc = r.runtime.vesc
        assert isinstance(vesc, VescSerialTransport)
        await r.driving()
        telemetry0 = vesc.counters.telemetry_received
        await anyio.sleep(1.5)
        # The host resynced through the reply noise: telemetry kept coming, garbage counted.
        assert vesc.counters.telemetry_received >= telemetry0 + 20
        assert vesc.counters.garbage > 0 and vesc.counters.decode_errors == 0
        # Compare at a quiet moment, not at shutdown (a pty may drop the tail of the last
        # write when its slave closes): hold the transport's write lock, so nothing is in
        # flight, and let the simulated VESC read what is still in the pty.
        lock = vesc._lock
        assert lock is not None
        async with lock:
            await anyio.sleep(0.2)
            # The bytes after a corrupted CRC can look like a long-frame header, which holds
            # the frames behind it until that many bytes came: give up on the partial frame
            # as the firmware's byte timeout would; the frames behind it are then decoded.
            now = anyio.current_time()
            for payload in r.core.unframer.expire():
                r.core.handle_payload(payload, now)
            assert noise.cut.buffered == 0 and r.core.unframer.buffered == 0
            await anyio.sleep(0.2)
            c = vesc.counters
            # Nothing lost, nothing twice: every command frame the transport says it
            # wrote was applied exactly once, except the ones the test corrupted.
            assert c.commands_sent > 50 and noise.corrupted_motor > 0
            assert len(r.log.commands) == c.commands_sent - noise.corrupted_motor
            assert r.log.servo_commands == c.commands_sent - noise.corrupted_servo
            # Every frame was decoded once: the VESC's frame count is the transport's,
            # less the corrupted; the CRC errors include every injected one.
            assert noise.frames == c.frames_sent
            corrupted = noise.corrupted_motor + noise.corrupted_servo
            assert r.core.unframer.frames == c.frames_sent - corrupted
            assert r.core.unframer.bad_crc >= corrupted
            record_figure("vesc-garbage", "commands_sent", c.commands_sent)
            record_figure("vesc-garbage", "corrupted_frames", corrupted)
            record_figure("vesc-garbage", "host_garbage_events", c.garbage)
    assert r.exit_code == 0


async def test_vesc_silent(tmp_path: Path) -> None:
    async with rig(tmp_path) as r:
        rt = r.runtime
        vesc = rt.vesc
        await r.driving()
        await wait_for(lambda: vesc.telemetry is not None)
        seen: list[tuple[bool, float, float]] = []
        update = rt.stack.safety.update

        def spy(
            scan: Any, line: Any, now: float, measured: float, fresh: bool, cmd: float, **kw: Any
        ) -> Any:
            status = update(scan, line, now, measured, fresh, cmd, **kw)
            seen.append((fresh, status.speed, kw.get("sent_speed", cmd)))
            return status

        with capture_logs() as logs:
            rt.stack.safety.update = spy  # type: ignore[method-assign,assignment]
            timeouts = vesc.counters.reply_timeouts
            r.core.mute = True
            muted = anyio.current_time()
            stale_after = r.cfg.vesc.telemetry_stale
            await wait_for(lambda: not vesc.telemetry_fresh(anyio.current_time(), stale_after), 5.0)
            n = len(seen)
            await wait_for(lambda: len(seen) >= n + 5, 5.0)
            # Telemetry is stale (marked, counted, logged) and safety judges the speed the
            # runtime last sent.
            # Consecutive misses, not the running total: on a loaded machine a reply can
            # miss its timeout before the mute, and the total then runs ahead of the streak.
            await wait_for(lambda: vesc.missed_replies >= vesc.silent_after, 5.0, "silent")
            assert vesc.counters.reply_timeouts - timeouts >= vesc.silent_after
            recent = seen[n:]
            assert all(not fresh for fresh, _v, _c in recent)
            assert all(v == cmd for _f, v, cmd in recent)
            assert any(v > 0.5 for _f, v, _c in recent)  # 1 m/s sent, 0 measured
            # Commands still go out to the silent VESC.
            assert r.log.first_moving_after(muted + stale_after) is not None
            r.core.mute = False
            await wait_for(lambda: vesc.telemetry_fresh(anyio.current_time(), stale_after))
            # The poller logs the resumption when a reply comes within its timeout, and
            # then clears its count of missed replies: wait for that (the limit only
            # guards against a hang; a starved machine's replies may miss a few timeouts).
            await wait_for(lambda: vesc.missed_replies == 0, 30.0, "a reply in time")
    assert len(events(logs, "vesc.serial.silent")) == 1
    assert len(events(logs, "vesc.serial.replies_resumed")) == 1


class FlakyBus:
    """A python-can bus whose ``send`` raises ``CanOperationError`` when told to."""

    def __init__(self, bus: can.BusABC, plan: FailPlan) -> None:
        self._bus = bus
        self._plan = plan

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._plan.fail_next():
            raise can.CanOperationError("injected: transmit buffer full")
        self._bus.send(msg, timeout)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


class FailPlan:
    """Which sends fail: every ``every``-th, or all of them while ``outage`` is set."""

    def __init__(self) -> None:
        self.every = 0
        self.outage = False
        self.sends = 0
        self.failed = 0

    def fail_next(self) -> bool:
        self.sends += 1
        fail = self.outage or (self.every > 0 and self.sends % self.every == 0)
        self.failed += fail
        return fail


async def test_can_send_errors(tmp_path: Path) -> None:
    channel = f"faults-{tmp_path.name}"
    plan = FailPlan()
    buses: list[can.BusABC] = []

    def factory() -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=channel)
        buses.append(bus)
        return cast(can.BusABC, FlakyBus(bus, plan))

    transport = VescCanTransport("virtual", channel, bus_factory=factory)
    with capture_logs() as logs:
        async with rig(
            tmp_path, sections={"vesc": {"transport": "can"}}, runtime_kwargs={"vesc": transport}
        ) as r:
            core = RecordingSimVesc(conversion=conversion(r.cfg))
            sim_bus = can.Bus(interface="virtual", channel=channel)
            sim_scope = anyio.CancelScope()

            async def serve() -> None:
                with sim_scope:
                    await SimVescCan(core, sim_bus).run()

            try:
                r.tg.start_soon(serve)
                await wait_for(core.log.moving, 10.0)
                c = transport.counters
                # Isolated errors: counted, and the next tick's command goes out anyway.
                plan.every = 7
                await wait_for(lambda: c.send_errors >= 5, 5.0)
                assert c.reconnects == 0
                t_err = anyio.current_time()
                await wait_for(lambda: core.log.first_moving_after(t_err) is not None, 5.0)
                # An outage: errors in a row until the bus is rebuilt.
                plan.every = 0
                plan.outage = True
                await wait_for(lambda: c.reconnects >= 1 or len(buses) >= 2, 5.0)
                plan.outage = False
                recovered = anyio.current_time()
                await wait_for(lambda: transport.connected, 5.0)
                await wait_for(lambda: core.log.first_moving_after(recovered) is not None, 5.0)
                assert c.send_errors == plan.failed
                assert c.commands_dropped >= plan.failed
                assert len(buses) >= 2  # rebuilt
                record_figure("can", "send_errors", c.send_errors)
                record_figure("can", "bus_rebuilds", len(buses) - 1)
            finally:
                sim_scope.cancel()
                await anyio.lowlevel.checkpoint()
                sim_bus.shutdown()
    assert len(events(logs, "vesc.can.send_error")) >= 1
    assert len(events(logs, "vesc.can.bus_failed")) >= 1
    assert len(events(logs, "vesc.can.connected")) >= 2
