"""Stopping a child process (the simulated car, a runtime under benchmark) for sure."""

from __future__ import annotations

import os
import signal
import subprocess


def stop_process(proc: subprocess.Popen[bytes], timeout: float = 15.0) -> None:
    """SIGTERM, wait ``timeout`` s, then SIGKILL its process group if it has not exited.

    The child must have been started with ``start_new_session=True``, so that its
    process group is its own and the SIGKILL reaches nothing else.
    """
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


__all__ = ["stop_process"]
