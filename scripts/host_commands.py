"""Commands on this host for `make test-compose`, each bounded in time, failures that say
which, and the timed phases: what the setup (scripts/compose_setup.py) and the checks
(scripts/compose_checks.py) both run their docker, apt-get and debootstrap commands with."""

from __future__ import annotations

import shlex
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

REPO = Path(__file__).resolve().parents[1]
LOG_DIR = REPO / "runs" / "compose-test"
T = TypeVar("T")


class Failure(Exception):
    """A check that did not hold, or a command that failed; the message says which."""


class Phases:
    """Wall-clock seconds of each phase, for the summary."""

    def __init__(self) -> None:
        self.seconds: list[tuple[str, float]] = []

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        print(f"== {name}", flush=True)
        start = time.monotonic()
        try:
            yield
        finally:
            self.seconds.append((name, time.monotonic() - start))
            print(f"   {name}: {self.seconds[-1][1]:.1f} s", flush=True)

    def summary(self) -> str:
        width = max(len(name) for name, _ in self.seconds)
        lines = [f"  {name:<{width}}  {s:7.1f} s" for name, s in self.seconds]
        total = sum(s for _, s in self.seconds)
        return "\n".join(["timings:", *lines, f"  {'total':<{width}}  {total:7.1f} s"])


class CommandFailed(Failure):
    """A command that exited non-zero or ran too long (a wait retries those)."""


def sh(argv: list[str], timeout_s: float, env: dict[str, str] | None = None,
       log: Path | None = None, stdin: int | None = None) -> str:
    """Runs argv; its stdout (or its whole output into log), or CommandFailed naming the command
    and the end of what it printed."""
    out = open(log, "w") if log else subprocess.PIPE  # noqa: SIM115
    try:
        done = subprocess.run(argv, stdout=out, stderr=subprocess.STDOUT if log else
                              subprocess.PIPE, stdin=stdin, text=True, timeout=timeout_s, env=env)
    except subprocess.TimeoutExpired:
        raise CommandFailed(f"{shlex.join(argv)} did not finish in {timeout_s:.0f} s") from None
    finally:
        if log:
            out.close()
    if done.returncode == 0:
        return "" if log else done.stdout
    text = log.read_text(errors="replace") if log else done.stderr + done.stdout
    tail = "\n    ".join(text.splitlines()[-25:])
    where = f" (whole output: {log})" if log else ""
    raise CommandFailed(f"{shlex.join(argv)} exited with {done.returncode}{where}:\n    {tail}")


def poll(probe: Callable[[], T], timeout_s: float, what: str, every_s: float = 3.0) -> T:
    """probe()'s first truthy result, a failed command counting as "not yet"; Failure naming
    `what` and the last result (or error) after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            result = probe()
            if result:
                return result
            last = repr(result)
        except CommandFailed as error:
            last = f"error: {error}"
        if time.monotonic() > deadline:
            raise Failure(f"not within {timeout_s:.0f} s: {what}; last: {last}")
        time.sleep(every_s)


def succeeds(argv: list[str], timeout_s: float = 20) -> bool:
    """Whether argv exits 0 within timeout_s (a missing program counts as no)."""
    try:
        return subprocess.run(argv, capture_output=True, timeout=timeout_s).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False
