"""hdqn processes on loopback, started and always ended by PID, and bounded waits on them.

The tests, the benches and scripts/compose_run.py start routers and processes the same way: on
127.0.0.1 (a router on port 0 reports the port it got), in their own session, each ended by the
one that started it and killed with it when it dies.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path


def free_port() -> int:
    """A TCP port of 127.0.0.1 free at the time of asking."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(check: Callable[[], object], timeout_s: float, what: str,
               every_s: float = 0.02) -> object:
    """check()'s first truthy result; fails naming `what` and the last result after timeout_s."""
    deadline = time.monotonic() + timeout_s
    result = None
    while time.monotonic() < deadline:
        result = check()
        if result:
            return result
        time.sleep(every_s)
    raise AssertionError(f"not within {timeout_s:.0f} s: {what}; last: {result}")


_PR_SET_PDEATHSIG = 1


def dies_with_parent() -> None:
    """A `preexec_fn`: the child gets SIGKILL when the process that started it dies, so a test
    run killed from outside (a timeout, Ctrl-C twice) leaves no process behind on a shared host."""
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def reported_port(port_file: Path, process: subprocess.Popen, timeout_s: float = 60) -> int:
    """The port a router (`hdqn router --port-file`) or `hdqn train` started on port 0 wrote."""
    def written() -> int:
        assert process.poll() is None, f"exited with code {process.returncode}, no port"
        return port_file.is_file() and int(port_file.read_text())
    return wait_until(written, timeout_s, f"the router's port in {port_file}", every_s=0.05)


def hdqn_command(*args: str) -> list[str]:
    """`hdqn ARGS` run by this interpreter (its installed package, no PATH lookup)."""
    return [sys.executable, "-m", "hdqn.common.cli", *args]


class Processes:
    """Starts processes in their own session; ends every one it started, by PID."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen] = []

    def start(self, argv: list[str], log_path: str | Path | None = None,
              env: dict[str, str] | None = None) -> subprocess.Popen:
        out = open(log_path, "ab") if log_path else subprocess.DEVNULL  # noqa: SIM115
        process = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, start_new_session=True,
                                   preexec_fn=dies_with_parent,
                                   env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.started.append(process)
        return process

    def end_all(self, timeout_s: float = 30) -> None:
        """SIGTERM to every one still running, then SIGKILL to any not gone in timeout_s."""
        for process in self.started:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in self.started:
            try:
                process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=10)
