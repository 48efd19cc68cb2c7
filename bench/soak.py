"""Soak and chaos: a run under a fault schedule drawn from a seed, every fact read from the
processes' status counters (what `hdqn status --json` prints), the run's files and /proc.

The processes are those of `hdqn train` (its `child_commands`, the router on port 0 and then
on the port it got), but supervised here, since a launcher ends the whole run when one dies:
the soak starts each, kills it (kill -9 or SIGTERM), restarts it, attaches and detaches extra
actors, restarts the router, truncates the learner's newest checkpoint or the replay server's
newest snapshot before that process's restart, and ends every process it started, by PID, on
every exit path. At the end it prints one table and exits 1 when an invariant failed:

- every fault survived: the learner updated again and every actor went again within
  `--recover-s` (published, or, paced, waits on the cadence while the learner samples what
  was held through the fault: marked "paced"), and the restarted process answers its status;
- a restarted learner resumed from the checkpoint expected (the newest, or the one before a
  truncated newest) with that file's counters, and its updates and parameter version never
  went down within an incarnation nor across restarts beyond that checkpoint;
- a restarted replay server restored from the snapshot expected (`snapshot.npz`, or
  `snapshot.prev.npz` after a truncation) and lost, per the snapshot file's own per-actor
  counts, no more than what arrives in the time since that snapshot was written;
- an actor killed with -9 had at most its unsent segments (envs x segment steps) unsent;
- D1's per-actor counts (the replay server's final snapshot) equal the steps the actors
  report sent, minus the replay losses measured and the refused rest of open episodes, within
  the steps unseen by the last status before each actor ended;
- no process stuck: each live process answers its status within `STUCK_S`;
- each process incarnation's RSS (/proc/PID/status VmRSS; the replay server's net of its
  tables' filled share, a learner's net of the table files it maps) grows at most 10% after
  warm-up (a minute after its start, and not before the run's phase 2 has run 30 s); the
  series go to rss.csv and rss.png.

Run: .venv/bin/python -m bench.soak --domain minigrid --minutes 30 --seed 1 [--profile test]
(`make soak`). Exit 0: every invariant held; 1: one failed; 2: a bad option.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdqn.common.cli import config_from_args
from hdqn.common.commands import train as launcher
from hdqn.common.config import Config
from hdqn.common.harness.local_processes import Processes
from hdqn.common.model.checkpoint import checkpoints_newest_first, load_checkpoint
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.session import ZenohSettings, collect_status, open_session
from hdqn.replay_server.service import SNAPSHOT_NAME
from hdqn.replay_server.snapshot import previous_path

STOP_ORDER = launcher.STOP_ORDER
SAMPLE_EVERY_S = 2.0
STUCK_S = 30.0  # a live process whose status has not answered this long is stuck
STATUS_GRACE_S = 90.0  # after a start or a router restart, before answering is required
RSS_GROWTH = 0.10
RSS_WARMUP_S = 60.0
PHASE2_WARMUP_S = 30.0
RSS_MIN_JUDGED_S = 90.0  # an incarnation shorter than this after warm-up is not judged
CHECKPOINT_EVERY_S = 15
SNAPSHOT_EVERY_S = 15
EXTRA_ACTORS = 2  # actors attached and detached besides the run's own
FAULTS = ("kill9", "sigterm")
# A publisher does not see a replay server or router go at once: what actors publish in this
# window after a crash (and two segments each in flight) is the allowance for in-flight loss.
IN_FLIGHT_S = 3.0


@dataclass
class Incarnation:
    """One start of one process: its PID, what it last said, its RSS over time."""

    role: str
    ident: str
    number: int
    process: subprocess.Popen
    started: float
    last_status: dict[str, Any] = field(default_factory=dict)
    last_answer: float = 0.0
    # seconds, /proc's memory figures (MiB), and the MiB judged (`Soak._judged_rss`)
    rss: list[tuple[float, dict[str, float], float]] = field(default_factory=list)
    ended_by: str = ""
    ended_at: float = 0.0
    steps_per_s: float = 0.0  # an actor's D1 steps sent per second, from its last statuses

    @property
    def name(self) -> str:
        return f"{self.role}/{self.ident}"

    @property
    def label(self) -> str:
        return f"{self.name}#{self.number}"

    def alive(self) -> bool:
        return self.process.poll() is None


@dataclass
class Fault:
    at: float
    kind: str  # kill9, sigterm, router-restart, truncated-checkpoint, truncated-snapshot,
    #            attach, detach
    target: str = ""
    restarted_at: float = 0.0
    learner_again_s: float | None = None
    actors_again_s: float | None = None
    actors_paced: bool = False  # some actor went again by waiting on the cadence, not sending
    baseline: dict[str, int] = field(default_factory=dict)  # updates and per-actor sent
    lost: int | None = None  # env steps, or updates for a learner fault (`unit`)
    bound: int | None = None
    unit: str = "steps"
    in_flight: int = 0  # the allowance for messages in flight lost with a crashed process
    problems: list[str] = field(default_factory=list)

    @property
    def recovered(self) -> bool:
        return self.learner_again_s is not None and self.actors_again_s is not None


MEMORY_FIELDS = ("VmRSS", "RssAnon", "RssFile", "RssShmem")


def memory_mib(pid: int) -> dict[str, float] | None:
    """VmRSS of a live PID and its parts (anonymous, file-backed, shared memory) in MiB, from
    /proc/PID/status; None once it is gone."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return None
    found = {}
    for line in lines:
        name, _, value = line.partition(":")
        if name in MEMORY_FIELDS:
            found[name] = int(value.split()[0]) / 1024
    return found if "VmRSS" in found else None


def table_mappings_mib(pid: int) -> float:
    """The resident MiB of the replay server's table files a process maps (a learner on its
    host: `hdqn+<run>+...` in /dev/shm or the run directory), from /proc/PID/smaps; 0 if gone."""
    try:
        text = Path(f"/proc/{pid}/smaps").read_text()
    except OSError:
        return 0.0
    total, counting = 0, False
    for line in text.splitlines():
        if not line[:1].isupper():  # a mapping's header: address range ... path
            counting = "/hdqn+" in line
        elif counting and line.startswith("Rss:"):
            total += int(line.split()[1])
    return total / 1024


def truncate(path: Path) -> None:
    """A copy cut short: the first half of the file stays."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def snapshot_actor_steps(path: Path) -> dict[str, int]:
    """The per-actor D1 steps a snapshot file holds (its manifest)."""
    with np.load(path, allow_pickle=False) as archive:
        manifest = json.loads(archive["manifest"].tobytes().decode())
    return {str(k): int(v) for k, v in manifest["extra"].get("actor_steps", {}).items()}


def schedule(rng: random.Random, minutes: float, fault_every_s: float, warmup_s: float
             ) -> list[tuple[float, str, str]]:
    """(time, kind, role) of every fault: each kind the soak promises at least once, then
    kill -9 and SIGTERM of random roles, in a seeded order."""
    slots = max(1, int((minutes * 60 - warmup_s - fault_every_s) // fault_every_s))
    required = [("router-restart", "router"), ("truncated-checkpoint", "learner"),
                ("truncated-snapshot", "replay"), ("attach", "actor"), ("detach", "actor")]
    rng.shuffle(required)
    kinds = [kind for kind, _ in required]  # a detach needs an attached actor before it
    first, second = kinds.index("attach"), kinds.index("detach")
    if second < first:
        required[first], required[second] = required[second], required[first]
    extra = [(rng.choice(FAULTS), rng.choice(STOP_ORDER)) for _ in range(slots)]
    chosen = (required + extra)[:slots]
    return [(warmup_s + i * fault_every_s, kind, role) for i, (kind, role) in enumerate(chosen)]


class Soak:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.root = Path(args.out).resolve()
        self.run_dir = self.root / "run"
        self.log_dir = self.root / "logs"
        self.processes = Processes()
        self.incarnations: list[Incarnation] = []
        self.current: dict[tuple[str, str], Incarnation] = {}
        self.faults: list[Fault] = []
        self.failures: list[str] = []
        self.port = 0
        self.started = time.monotonic()
        self.router_restarted_at = 0.0
        self.stored_seen: dict[str, int] = {}  # the replay server's per-actor D1 steps
        self.replay_losses: list[int] = []
        self.rejected_segments = 0  # d1.inconsistent: the rest of an episode open at a loss
        self.stored_rate: list[tuple[float, int]] = []
        self.learner_resumes: list[dict[str, int]] = []
        self.phase2_at: float | None = None  # when the learner was first seen in phase 2
        self.config = self._config(0)

    # --- processes -------------------------------------------------------------------
    def _config_args(self, port: int) -> argparse.Namespace:
        parser = argparse.ArgumentParser()
        launcher.add_arguments(parser)
        a = self.args
        sets = [f"run.name={a.run}", f"run.run_dir={self.run_dir}", f"run.seed={a.seed}",
                f"learner.checkpoint_every_s={CHECKPOINT_EVERY_S}",
                f"replay.snapshot_interval_s={SNAPSHOT_EVERY_S}",
                f"replay.d1_capacity={a.d1_capacity}", *a.overrides]
        parsed = parser.parse_args(["--profile", a.profile, "--domain", a.domain, "--port",
                                    str(port), "--actors", str(a.actors),
                                    *[part for item in sets for part in ("--set", item)]])
        parsed.log_level = "INFO"
        return parsed

    def _config(self, port: int) -> Config:
        return config_from_args(self._config_args(port))

    def command(self, role: str, ident: str) -> list[str]:
        parsed = self._config_args(self.port)
        commands = {(r, i): argv for r, i, argv in
                    launcher.child_commands(parsed, config_from_args(parsed), self.port)}
        if (role, ident) in commands:
            return commands[(role, ident)]
        argv = list(commands[("actor", "actor-0")])  # an extra actor: another --id
        argv[argv.index("--id") + 1] = ident
        return argv

    def start(self, role: str, ident: str) -> Incarnation:
        number = sum(1 for i in self.incarnations if (i.role, i.ident) == (role, ident))
        log_path = self.log_dir / f"{role}-{ident}.{number}.log"
        process = self.processes.start(self.command(role, ident), log_path=log_path)
        incarnation = Incarnation(role, ident, number, process, time.monotonic())
        self.incarnations.append(incarnation)
        self.current[(role, ident)] = incarnation
        return incarnation

    def start_router(self) -> None:
        port_file = self.run_dir / launcher.ROUTER_PORT_FILE
        port_file.unlink(missing_ok=True)
        router = self.start("router", "0")
        deadline = time.monotonic() + launcher.ROUTER_START_S
        while not port_file.is_file():
            if router.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the router did not report its port; see {self.log_dir}")
            time.sleep(0.05)
        self.port = int(port_file.read_text())

    def end(self, group: list[Incarnation], sig: signal.Signals, why: str) -> None:
        """Signal incarnations by PID together, then wait for each (kill -9 past its grace)."""
        for incarnation in group:
            incarnation.ended_by = incarnation.ended_by or why
            if incarnation.alive():
                incarnation.process.send_signal(sig)
        for incarnation in group:
            try:
                incarnation.process.wait(timeout=launcher.GRACE_S[incarnation.role])
            except subprocess.TimeoutExpired:
                incarnation.process.kill()
                incarnation.ended_by += " (then killed: past its grace)"
                incarnation.process.wait(timeout=10)
            incarnation.ended_at = incarnation.ended_at or time.monotonic()

    def end_everything(self) -> None:
        """By role in the launcher's order, SIGTERM and each role's grace, then kill -9."""
        for role in STOP_ORDER:
            self.end([i for i in self.current.values() if i.role == role], signal.SIGTERM,
                     "the end")
        self.processes.end_all()  # anything else it started, by PID

    # --- status ----------------------------------------------------------------------
    @contextlib.contextmanager
    def session(self) -> Iterator[Any]:
        settings = ZenohSettings(run=self.args.run, connect=(f"tcp/127.0.0.1:{self.port}",),
                                 connect_timeout_s=15.0, explicit_connect=True)
        with open_session(settings) as session:
            yield session

    def sample(self, session: Any) -> dict[str, dict]:
        """One status round: each answer goes to its live incarnation, RSS of each PID."""
        status = collect_status(session, Keys(self.args.run), timeout_s=1.0)
        now = time.monotonic()
        for (role, ident), incarnation in self.current.items():
            counters = status.get(f"{role}/{ident}")
            if incarnation.alive() and counters is not None:
                self._check_monotone(incarnation, counters)
                if "d1_steps_sent" in counters and incarnation.last_answer:
                    incarnation.steps_per_s = max(0.0, (
                        counters["d1_steps_sent"] - incarnation.last_status["d1_steps_sent"])
                        / max(now - incarnation.last_answer, 1e-3))
                incarnation.last_status, incarnation.last_answer = counters, now
            memory = memory_mib(incarnation.process.pid) if incarnation.alive() else None
            if memory is not None:
                incarnation.rss.append((now - self.started, memory, self._judged_rss(
                    incarnation, memory["VmRSS"])))
        if self.phase2_at is None and status.get("learner/0", {}).get("phase") == 2:
            self.phase2_at = now - self.started
        replay = status.get("replay/0")
        if replay is not None:
            self.stored_seen.update({k: int(v) for k, v in replay.get("actors", {}).items()})
            self.stored_rate.append((now, sum(self.stored_seen.values())))
            self.stored_rate = self.stored_rate[-30:]
        self._check_stuck(now)
        return status

    def _judged_rss(self, incarnation: Incarnation, rss: float) -> float:
        """The replay server's RSS net of its tables' filled share (they grow as they fill),
        and a learner's net of the table files it maps (the server's, judged there: a
        restarted server's new files fill as the old ones did)."""
        if incarnation.role == "learner":
            return rss - table_mappings_mib(incarnation.process.pid)
        counters = incarnation.last_status
        if incarnation.role != "replay" or not counters:
            return rss
        tables = sum(counters[t]["nbytes"] * min(1.0, counters[t]["size"] /
                                                 max(1, counters[t]["capacity"]))
                     for t in ("d1", "d2") if t in counters)
        return rss - tables / 2**20

    def _check_monotone(self, incarnation: Incarnation, counters: dict) -> None:
        if incarnation.role != "learner":
            return
        for name in ("updates", "param_version"):
            before, now = incarnation.last_status.get(name), counters.get(name)
            if before is not None and now is not None and now < before:
                self.failures.append(f"{incarnation.label}: {name} went down {before} -> {now}")

    def _check_stuck(self, now: float) -> None:
        """A live process that answered nothing for STUCK_S (STATUS_GRACE_S after its start or
        a router restart) is stuck; the router answers no status of its own."""
        for incarnation in self.current.values():
            if not incarnation.alive() or incarnation.role == "router":
                continue
            fresh = max(incarnation.started, self.router_restarted_at)
            since = max(incarnation.last_answer, fresh)
            allowed = STUCK_S if incarnation.last_answer > fresh else STATUS_GRACE_S
            if now - since > allowed:
                self.failures.append(f"{incarnation.label} (pid {incarnation.process.pid}) "
                                     f"answered no status for {now - since:.0f} s")
                incarnation.last_answer = now  # said once per stretch

    # --- faults ------------------------------------------------------------------------
    def inject(self, session: Any, kind: str, role: str) -> Fault:
        fault = Fault(time.monotonic() - self.started, kind)
        status = self.sample(session)  # the facts just before the fault
        fault.baseline = {"updates": self._updates(status)}
        rng = self.rng
        if kind != "sigterm" and (kind == "kill9" or role in ("router", "replay")):
            segment = self.config.actor.segment_steps
            fault.in_flight = int(sum(
                i.steps_per_s * IN_FLIGHT_S + 2 * int(i.last_status.get("envs", 1)) * segment
                for i in self.current.values() if i.role == "actor" and i.alive()))
        if kind in ("attach", "detach"):
            self._attach_or_detach(fault, kind)
        elif kind == "router-restart" or role == "router":
            router = self.current[("router", "0")]
            fault.target = router.name
            self.end([router], signal.SIGKILL if kind == "kill9" else signal.SIGTERM, kind)
            self.start("router", "0")
            self.router_restarted_at = time.monotonic()
        elif kind == "truncated-checkpoint" or role == "learner":
            self._learner_fault(fault, kind)
        elif kind == "truncated-snapshot" or role == "replay":
            self._replay_fault(fault, kind, status)
        else:
            actors = [i for i in self.current.values() if i.role == "actor" and i.alive()]
            victim = rng.choice(actors)
            fault.target = victim.name
            counters = victim.last_status
            if kind == "kill9" and counters:
                fault.lost = int(counters["env_steps"]) - int(counters["d1_steps_sent"])
                fault.bound = int(counters["envs"]) * self.config.actor.segment_steps
            self.end([victim], signal.SIGKILL if kind == "kill9" else signal.SIGTERM, kind)
            self.start(victim.role, victim.ident)
        fault.restarted_at = time.monotonic()
        self.faults.append(fault)
        return fault

    def _attach_or_detach(self, fault: Fault, kind: str) -> None:
        extra = [f"extra-{n}" for n in range(EXTRA_ACTORS)]
        running = [i for i in extra if ("actor", i) in self.current
                   and self.current[("actor", i)].alive()]
        if kind == "attach":
            free = [i for i in extra if i not in running]
            ident = self.rng.choice(free) if free else None
            if ident is not None:
                self.start("actor", ident)
        else:
            ident = self.rng.choice(running) if running else None
            if ident is not None:
                self.end([self.current.pop(("actor", ident))], signal.SIGTERM, "detach")
        fault.target = f"actor/{ident}" if ident else "(none to do)"

    def _learner_fault(self, fault: Fault, kind: str) -> None:
        learner = self.current[("learner", "0")]
        fault.target = learner.name
        before = int(learner.last_status.get("updates", 0))
        sig = signal.SIGTERM if kind == "sigterm" else signal.SIGKILL
        self.end([learner], sig, kind)
        newest_first = checkpoints_newest_first(self.run_dir / "checkpoints")
        expected = newest_first[0] if newest_first else None
        if kind == "truncated-checkpoint" and len(newest_first) >= 2:
            truncate(newest_first[0])
            expected = newest_first[1]
        elif kind == "truncated-checkpoint":
            fault.problems.append(f"{len(newest_first)} checkpoint(s): none to fall back to")
        self.start("learner", "0")
        if expected is not None:
            counters = load_checkpoint(expected)["counters"]
            updates = sum(v for k, v in counters.items() if k.endswith("_updates"))
            # The documented loss: the updates since that checkpoint, at the rate seen.
            age = time.time() - expected.stat().st_mtime
            rate = float(learner.last_status.get("updates_per_s", 0.0))
            fault.lost, fault.unit = before - updates, "updates"
            fault.bound = int(rate * (age + 2 * SAMPLE_EVERY_S) + 1)
            self.pending_resume = (expected.name, counters, kind)

    def _replay_fault(self, fault: Fault, kind: str, status: dict) -> None:
        replay = self.current[("replay", "0")]
        fault.target = replay.name
        sig = signal.SIGTERM if kind == "sigterm" else signal.SIGKILL
        self.end([replay], sig, kind)
        newest = self.run_dir / "replay" / SNAPSHOT_NAME
        expected = newest
        if kind == "truncated-snapshot" and previous_path(newest).is_file():
            truncate(newest)
            expected = previous_path(newest)
        elif kind == "truncated-snapshot":
            fault.problems.append("no previous snapshot to fall back to")
        if expected.is_file():
            restored = snapshot_actor_steps(expected)
            fault.lost = sum(max(0, seen - restored.get(ident, 0))
                             for ident, seen in self.stored_seen.items())
            self.replay_losses.append(fault.lost)
            if sig == signal.SIGKILL:
                age = time.time() - expected.stat().st_mtime
                fault.bound = int(self._stored_per_s() * (age + 2 * SAMPLE_EVERY_S)) + 1
            else:
                fault.bound = 0  # the final snapshot holds all it took
            self.stored_seen = dict(restored)
            self.pending_restore = (expected.name, int(expected != newest))
        self.rejected_segments += int(
            status.get("replay/0", {}).get("rejected", {}).get("d1.inconsistent", 0))
        self.start("replay", "0")

    def _stored_per_s(self) -> float:
        if len(self.stored_rate) < 2:
            return 0.0
        (t0, s0), (t1, s1) = self.stored_rate[0], self.stored_rate[-1]
        return max(0.0, (s1 - s0) / max(t1 - t0, 1e-9))

    @staticmethod
    def _updates(status: dict) -> int:
        return int(status.get("learner/0", {}).get("updates", -1))

    def follow(self, fault: Fault, status: dict) -> None:
        """Mark when the learner updated and every actor went again after the fault: it
        published, or, once the learner updates again, it waits on the cadence (paced, a
        burst held through the fault is the learner's to sample first: `held_s` grows while
        the replay server asks it to hold)."""
        now = time.monotonic() - self.started
        learner = status.get("learner/0")
        if fault.learner_again_s is None and learner is not None:
            if "updates_after" not in fault.baseline:
                fault.baseline["updates_after"] = int(learner["updates"])
            elif int(learner["updates"]) > fault.baseline["updates_after"]:
                fault.learner_again_s = now - fault.at
        if fault.actors_again_s is None:
            actors = [i for i in self.current.values() if i.role == "actor" and i.alive()]
            again, paced = [], False
            for actor in actors:
                counters = status.get(actor.name)
                sent, held = f"sent:{actor.label}", f"held_s:{actor.label}"
                if counters is None:
                    again.append(False)
                    continue
                if sent not in fault.baseline:
                    fault.baseline[sent] = int(counters["d1_steps_sent"])
                    fault.baseline[held] = int(1000 * float(counters.get("held_s", 0.0)))
                if int(counters["d1_steps_sent"]) > fault.baseline[sent]:
                    again.append(True)
                    continue
                waits = (fault.learner_again_s is not None and counters.get("holding") is True
                         and int(1000 * float(counters.get("held_s", 0.0)))
                         > fault.baseline[held])
                paced = paced or waits
                again.append(waits)
            if again and all(again):
                fault.actors_again_s, fault.actors_paced = now - fault.at, paced
        self._check_restarts(status)

    def _check_restarts(self, status: dict) -> None:
        pending = getattr(self, "pending_resume", None)
        learner = status.get("learner/0")
        if pending and learner is not None:
            name, counters, kind = pending
            resumed = learner.get("resumed_from", {})
            fault = self.faults[-1]
            if resumed.get("checkpoint") != name:
                fault.problems.append(f"resumed from {resumed.get('checkpoint')}, not {name}")
            if int(resumed.get("fallbacks", 0)) != int(kind == "truncated-checkpoint"):
                fault.problems.append(f"{resumed.get('fallbacks')} checkpoint fallbacks")
            updates = {k: int(v) for k, v in counters.items() if k.endswith("_updates")}
            if any(int(resumed.get(k, -1)) != v for k, v in updates.items()):
                fault.problems.append(f"resumed updates {resumed} are not the file's {updates}")
            previous = self.learner_resumes[-1] if self.learner_resumes else {}
            if any(v < previous.get(k, 0) for k, v in updates.items()):
                fault.problems.append(f"updates went back past an earlier resume: {previous} "
                                      f"-> {updates}")
            self.learner_resumes.append(updates)
            self.pending_resume = None
        pending = getattr(self, "pending_restore", None)
        replay = status.get("replay/0")
        if pending and replay is not None:
            name, fallbacks = pending
            fault = self.faults[-1]
            if replay.get("restored_from") != name or replay.get("fallbacks") != fallbacks:
                fault.problems.append(f"restored from {replay.get('restored_from')!r} with "
                                      f"{replay.get('fallbacks')} fallbacks, not {name!r}")
            self.pending_restore = None

    # --- the run -----------------------------------------------------------------------
    def run(self) -> int:
        args = self.args
        self.rng = random.Random(args.seed)
        if self.root.exists():
            shutil.rmtree(self.root)
        self.log_dir.mkdir(parents=True)
        self.pending_resume = self.pending_restore = None
        plan = schedule(self.rng, args.minutes, args.fault_every, args.warmup)
        end_at = self.started + args.minutes * 60
        try:
            self.start_router()
            for role, ident, _ in launcher.child_commands(self._config_args(self.port),
                                                          self.config, self.port)[1:]:
                self.start(role, ident)
            with self.session() as session:
                self._loop(session, plan, end_at)
                self.final_status = self.sample(session)
        finally:
            self.end_everything()
        self._final_accounting()
        self._check_rss()
        self.write_rss()
        print(self.table())
        return 1 if self.failures or any(f.problems or not f.recovered for f in self.faults) \
            else 0

    def _loop(self, session: Any, plan: list[tuple[float, str, str]], end_at: float) -> None:
        fault: Fault | None = None
        rounds = int((self.args.minutes * 60 + self.args.recover_s) / SAMPLE_EVERY_S) + 10
        for _ in range(rounds):  # bounded in count, and in time by end_at and recover_s
            if time.monotonic() >= end_at and (fault is None or fault.recovered
                                               or fault.problems):
                return
            status = self.sample(session)
            if fault is not None:
                self.follow(fault, status)
                overdue = time.monotonic() - self.started - fault.at > self.args.recover_s
                if overdue and not fault.recovered:
                    fault.problems.append(f"not recovered in {self.args.recover_s:.0f} s")
            ready = fault is None or fault.recovered or fault.problems
            learning = self._updates(status) > 0
            due = plan and time.monotonic() - self.started >= plan[0][0]
            if due and ready and learning and self._possible(plan[0][1]) \
                    and time.monotonic() < end_at:
                _, kind, role = plan.pop(0)
                fault = self.inject(session, kind, role)
                print(f"[{fault.at:6.0f}s] {fault.kind} {fault.target}", file=sys.stderr,
                      flush=True)
            time.sleep(SAMPLE_EVERY_S)

    def _possible(self, kind: str) -> bool:
        """A truncation waits for a file to fall back to: two checkpoints, two snapshots."""
        if kind == "truncated-checkpoint":
            return len(checkpoints_newest_first(self.run_dir / "checkpoints")) >= 2
        if kind == "truncated-snapshot":
            return previous_path(self.run_dir / "replay" / SNAPSHOT_NAME).is_file()
        return True

    def _final_accounting(self) -> None:
        """Per-actor D1 steps in the replay server's final snapshot against what the actors
        said they sent, less the replay losses and the refused rest of open episodes."""
        snapshot = self.run_dir / "replay" / SNAPSHOT_NAME
        if not snapshot.is_file():
            self.failures.append("no final replay snapshot to account D1 from")
            return
        stored = snapshot_actor_steps(snapshot)
        replay = self.final_status.get("replay/0", {})
        self.rejected_segments += int(replay.get("rejected", {}).get("d1.inconsistent", 0))
        actors = [i for i in self.incarnations if i.role == "actor"]
        sent = sum(int(i.last_status.get("d1_steps_sent", 0)) for i in actors)
        segment = self.config.actor.segment_steps
        # What the last status before an actor ended did not see: the steps it sent after,
        # at its rate, and its flush of the unfinished segments.
        unseen = int(sum(i.steps_per_s * max(0.0, i.ended_at - i.last_answer)
                         + 2 * int(i.last_status.get("envs", 1)) * segment for i in actors))
        refused = self.rejected_segments * segment
        in_flight = sum(f.in_flight for f in self.faults)
        missing = sent - sum(stored.values()) - sum(self.replay_losses)
        self.per_actor = {ident: (sum(int(i.last_status.get("d1_steps_sent", 0))
                                      for i in actors if i.ident == ident), steps)
                          for ident, steps in stored.items()}
        self.accounting = {"sent": sent, "stored": sum(stored.values()),
                           "replay_losses": sum(self.replay_losses), "refused_bound": refused,
                           "in_flight_bound": in_flight, "unseen_bound": unseen,
                           "missing": missing}
        if not -unseen <= missing <= refused + in_flight:
            self.failures.append(f"D1 accounting: {missing} steps unaccounted for, outside "
                                 f"[-{unseen}, {refused + in_flight}]")

    def _check_rss(self) -> None:
        """Growth from the end of each incarnation's warm-up: RSS_WARMUP_S after its start,
        and not before the run's phase 2 has run PHASE2_WARMUP_S (the meta-controller's first
        greedy choices load code the actors had not run: +33 MiB of file pages, once)."""
        self.rss_rows = []
        phase2_done = (self.phase2_at or 0.0) + PHASE2_WARMUP_S
        for incarnation in self.incarnations:
            points = [(t, judged) for t, _, judged in incarnation.rss]
            if not points:
                continue
            start = max(points[0][0] + RSS_WARMUP_S, phase2_done)
            after = [v for t, v in points if t >= start]
            lived = points[-1][0] - start
            if lived < RSS_MIN_JUDGED_S or len(after) < 10:
                self.rss_rows.append((incarnation.label, points[-1][1], None, "too short", {}))
                continue
            tenth = max(3, len(after) // 10)
            first, last = float(np.median(after[:tenth])), float(np.median(after[-tenth:]))
            growth = (last - first) / max(first, 1.0)
            verdict = "ok" if growth <= RSS_GROWTH else "GREW"
            if growth > RSS_GROWTH:
                self.failures.append(f"{incarnation.label}: RSS grew {growth:.0%} after warm-up")
            # Which memory grew: private (RssAnon), mapped files, or shared memory.
            parts = [memory for t, memory, _ in incarnation.rss if t >= start]
            change = {name: float(np.median([m.get(name, 0.0) for m in parts[-tenth:]])
                                  - np.median([m.get(name, 0.0) for m in parts[:tenth]]))
                      for name in MEMORY_FIELDS[1:]}
            self.rss_rows.append((incarnation.label, last, growth, verdict, change))

    def write_rss(self) -> None:
        with open(self.root / "rss.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["seconds", "process", "pid", *(f"{name}_mib" for name in
                                                           MEMORY_FIELDS), "judged_mib"])
            for i in self.incarnations:
                for t, memory, judged in i.rss:
                    writer.writerow([f"{t:.1f}", i.label, i.process.pid,
                                     *(f"{memory.get(name, 0.0):.1f}" for name in MEMORY_FIELDS),
                                     f"{judged:.1f}"])
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        figure, axes = plt.subplots(figsize=(10, 5))
        for i in self.incarnations:
            if i.rss:
                axes.plot([t for t, _, _ in i.rss], [m["VmRSS"] for _, m, _ in i.rss],
                          label=i.label)
        for fault in self.faults:
            axes.axvline(fault.at, color="grey", linewidth=0.5)
        axes.set_xlabel("seconds (grey: faults)")
        axes.set_ylabel("VmRSS, MiB")
        axes.set_title(f"soak {self.args.domain}, seed {self.args.seed}")
        axes.legend(fontsize=6, ncol=3)
        figure.tight_layout()
        figure.savefig(self.root / "rss.png", dpi=100)
        plt.close(figure)

    def table(self) -> str:
        def seconds(value: float | None) -> str:
            return "-" if value is None else f"{value:.0f}"

        rows = [f"soak: {self.args.domain}, {self.args.minutes:g} min, seed {self.args.seed}, "
                f"{len(self.faults)} faults, {len(self.incarnations)} process starts",
                "| t (s) | fault | target | learner again (s) | actors again (s) | lost / bound "
                "| survived |", "|---|---|---|---|---|---|---|"]
        for f in self.faults:
            lost = "-" if f.lost is None else f"{f.lost} / {f.bound} {f.unit}"
            if f.lost is not None and f.bound is not None and f.lost > f.bound:
                f.problems.append(f"lost {f.lost} > bound {f.bound}")
            verdict = "yes" if f.recovered and not f.problems else "NO: " + "; ".join(
                f.problems or ["not recovered"])
            actors = seconds(f.actors_again_s) + (" (paced)" if f.actors_paced else "")
            rows.append(f"| {f.at:.0f} | {f.kind} | {f.target} | {seconds(f.learner_again_s)} | "
                        f"{actors} | {lost} | {verdict} |")
        rows.append("")
        accounting = getattr(self, "accounting", None)
        if accounting:
            rows.append("D1 accounting (steps): " + ", ".join(
                f"{k} {v}" for k, v in accounting.items()) + "; per actor (sent, stored): "
                + ", ".join(f"{k} {v}" for k, v in self.per_actor.items()))
        rows.append("RSS after warm-up (MiB, growth; change of RssAnon/RssFile/RssShmem, MiB): "
                    + ", ".join(
                        f"{label} {mib:.0f} ({'-' if growth is None else f'{growth:+.1%}'} "
                        f"{verdict}" + ("; " + "/".join(f"{v:+.0f}" for v in change.values())
                                        if change else "") + ")"
                        for label, mib, growth, verdict, change in self.rss_rows))
        survived = sum(1 for f in self.faults if f.recovered and not f.problems)
        rows.append(f"faults survived: {survived}/{len(self.faults)}; invariants: "
                    + ("all held" if not self.failures else "FAILED: " + "; ".join(
                        self.failures)))
        rows.append(f"files: {self.root / 'rss.csv'}, {self.root / 'rss.png'}, logs "
                    f"{self.log_dir}")
        return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", choices=("montezuma", "minigrid"), default="minigrid")
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=0, help="draws the fault schedule")
    parser.add_argument("--profile", default="test")
    parser.add_argument("--actors", type=int, default=2, help="the run's own actors")
    parser.add_argument("--fault-every", type=float,
                        help="seconds between faults (default: minutes*60/12, 30 to 300)")
    parser.add_argument("--warmup", type=float, default=60.0, help="seconds before the first")
    parser.add_argument("--recover-s", type=float, default=150.0)
    parser.add_argument("--d1-capacity", type=int, default=5000,
                        help="small, so that D1 fills in the warm-up and RSS can be judged")
    parser.add_argument("--run", default="soak")
    parser.add_argument("--out", default="runs/soak", help="run directory, logs, rss.csv/png")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.actors < 1:
        parser.error("--minutes must be positive and --actors at least 1")
    if args.fault_every is None:
        args.fault_every = min(300.0, max(30.0, args.minutes * 60 / 12))
    try:
        return Soak(args).run()
    except RuntimeError as error:  # the run could not start: every process is ended already
        print(f"soak: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
