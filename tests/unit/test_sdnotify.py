"""sd_notify: path and abstract sockets, non-blocking sends, the watchdog interval."""

from __future__ import annotations

import os
import socket
import uuid
from pathlib import Path

import pytest

from firmware_host.sdnotify import SdNotifier, watchdog_interval


def receiver(address: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + address[1:] if address.startswith("@") else address)
    sock.settimeout(1.0)
    return sock


@pytest.mark.parametrize("abstract", [False, True])
def test_messages_arrive(tmp_path: Path, abstract: bool) -> None:
    addr = f"@racecar-test-{uuid.uuid4().hex}" if abstract else str(tmp_path / "notify.sock")
    with receiver(addr) as rx:
        n = SdNotifier(addr)
        assert n.ready() and n.status("ok: 10 Hz") and n.watchdog() and n.stopping()
        got = [rx.recv(4096).decode() for _ in range(4)]
    assert got == ["READY=1", "STATUS=ok: 10 Hz", "WATCHDOG=1", "STOPPING=1"]


def test_full_receiver_never_blocks(tmp_path: Path) -> None:
    addr = str(tmp_path / "full.sock")
    with receiver(addr):
        n = SdNotifier(addr)
        results = [n.watchdog() for _ in range(200)]  # nobody reads: the queue fills
    assert results[0] and not all(results)
    assert n.failed > 0


def test_disabled_without_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = SdNotifier()
    assert not n.enabled and not n.ready()


def test_watchdog_interval() -> None:
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "1000000"}) == 0.5
    assert watchdog_interval({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}) == 0.5
    assert watchdog_interval({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "junk"}) is None
