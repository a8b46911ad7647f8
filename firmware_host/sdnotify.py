"""A small, non-blocking sd_notify sender.

systemd's notify protocol is one datagram per message to ``$NOTIFY_SOCKET``
(a leading ``@`` means the Linux abstract namespace). The socket is
non-blocking on purpose: a receiver that stops reading fills its queue after
about ten datagrams, and a blocking send would then freeze the event loop,
which is exactly when the watchdog must be allowed to fire.
"""

from __future__ import annotations

import os
import socket

import structlog

log = structlog.get_logger(__name__)


class SdNotifier:
    """Sends READY=1, STATUS=..., WATCHDOG=1 and STOPPING=1 to systemd, if it is listening."""

    def __init__(self, address: str | None = None) -> None:
        addr = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address: str | None = addr or None
        self.sent = 0
        self.failed = 0
        self._warned = False

    @property
    def enabled(self) -> bool:
        """Whether there is a notify socket to talk to."""
        return self.address is not None

    def _target(self) -> str:
        assert self.address is not None
        # Abstract namespace: '@name' in the environment is '\0name' on the wire.
        return "\0" + self.address[1:] if self.address.startswith("@") else self.address

    def notify(self, message: str) -> bool:
        """Send one message; never blocks and never raises. Returns whether it went out."""
        if self.address is None:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                sock.setblocking(False)
                sock.sendto(message.encode("utf-8", "replace"), self._target())
        except OSError as exc:
            self.failed += 1
            if not self._warned:
                self._warned = True
                log.warning("sdnotify.failed", address=self.address, error=str(exc))
            return False
        self.sent += 1
        return True

    def ready(self) -> bool:
        """Tell systemd start-up is complete."""
        return self.notify("READY=1")

    def status(self, text: str) -> bool:
        """Set the one-line status shown by ``systemctl status``."""
        return self.notify("STATUS=" + text.replace("\n", " ")[:200])

    def watchdog(self) -> bool:
        """Ping the service watchdog."""
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        """Tell systemd the service is shutting down."""
        return self.notify("STOPPING=1")


def watchdog_interval(environ: dict[str, str] | None = None) -> float | None:
    """Seconds between watchdog pings (half of ``WATCHDOG_USEC``), or None when not requested.

    ``WATCHDOG_PID``, when set, must name this process (sd_watchdog_enabled(3)).
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("sdnotify.bad_watchdog_usec", value=usec)
        return None
    return value / 2e6 if value > 0 else None
