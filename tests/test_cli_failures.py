"""Every mistake a user can make ends every `hdqn` command the same way: no traceback, stderr's
last line is the one line `hdqn COMMAND: ...` that names what to do, and the exit code is its
kind's, the same for every command (`hdqn --help`, docs/operations.md).

Log lines may come before that line (a process logs its start); no other line is the
command's own. The mistakes run as real processes, all at once (most of their time is waiting
for what is not there), and a full disk is a 64 KiB tmpfs filled up, mounted in each command's
own mount namespace (`unshare`), so that nothing is left mounted whatever happens.
"""

from __future__ import annotations

import re
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from hdqn.common.cli import EXIT_CODES
from hdqn.common.harness.local_processes import hdqn_command

pytestmark = pytest.mark.xdist_group("cli_failures")

DOCS = Path(__file__).resolve().parents[1] / "docs" / "operations.md"
UNREACHABLE = ("--connect", "tcp/127.0.0.1:1", "--set", "zenoh.connect_timeout_s=1")
ALONE = ("--mode", "peer")  # a session of its own: no router, and no one else in the run
MINIGRID = ("--profile", "test", "--domain", "minigrid")
FULL = "/tmp/hdqn-full-disk"  # where each full-disk command sees its own full tmpfs
PARALLEL = 8
DEADLINE_S = 150.0


@dataclass(frozen=True)
class Mistake:
    name: str
    argv: tuple[str, ...]
    code: int
    says: str  # a phrase of the one line
    full_disk: bool = False


def mistakes(files: Path, held_port: int) -> list[Mistake]:
    """Each command through what a user can get wrong; slow ones first. `files` holds what
    the mistakes need (the `prepare`d run directories), `held_port` is a port in use."""
    foreign, empty, junk = files / "foreign", files / "empty-run", files / "junk"
    metrics = files / "plotted" / "metrics" / "scalars.csv"
    return [
        Mistake("actor-no-replay-server", ("actor", *ALONE, "--run", "alone", *MINIGRID,
                                           "--envs", "1", "--max-steps", "20"),
                6, "no replay server of run alone"),
        Mistake("actor-unreachable-router", ("actor", *UNREACHABLE, "--run", "x"),
                5, "start a router with `hdqn router`"),
        Mistake("learner-unreachable-router", ("learner", *UNREACHABLE, "--run", "x"),
                5, "start a router with `hdqn router`"),
        Mistake("learner-foreign-checkpoint", ("learner", *ALONE, "--run", "foreign", *MINIGRID,
                                               "--set", f"run.run_dir={foreign}",
                                               "--max-updates", "0"),
                4, "written for goals"),
        Mistake("learner-full-disk", ("learner", *ALONE, "--run", "full", *MINIGRID, "--set",
                                      f"run.run_dir={FULL}/run", "--max-updates", "0"),
                8, "no space left", full_disk=True),
        Mistake("replay-unreachable-router", ("replay", *UNREACHABLE, "--run", "x"),
                5, "start a router with `hdqn router`"),
        Mistake("replay-foreign-snapshot", ("replay", *ALONE, "--run", "junk", *MINIGRID,
                                            "--set", f"run.run_dir={junk}"),
                4, "cannot be restored"),
        Mistake("replay-full-disk", ("replay", *ALONE, "--run", "full", *MINIGRID, "--set",
                                     f"run.run_dir={FULL}/run", "--set",
                                     "replay.snapshot_interval_s=0.1"),
                8, "no space left", full_disk=True),
        Mistake("eval-not-a-checkpoint", ("eval", str(junk / "replay" / "snapshot.npz")),
                4, "not a readable checkpoint"),
        Mistake("eval-run-without-checkpoint", ("eval", str(empty)), 4, "wait for it"),
        Mistake("eval-full-disk", ("eval", str(foreign), "--episodes", "1", "--max-steps", "3",
                                   "--video", f"{FULL}/play.mp4"),
                8, "no space left", full_disk=True),
        Mistake("entities-full-disk", ("entities", "--out", f"{FULL}/entities.png"),
                8, "no space left", full_disk=True),
        Mistake("router-port-in-use", ("router", "--listen", f"tcp/127.0.0.1:{held_port}"),
                7, "stop what holds the port"),
        Mistake("router-bad-option", ("router", "--mode", "peer"), 2, "--mode does not apply"),
        Mistake("train-port-in-use", ("train", "--port", str(held_port), "--run-dir",
                                      str(files / "train")),
                7, f"port {held_port} on 127.0.0.1 is in use"),
        Mistake("train-full-disk", ("train", "--profile", "test", "--run-dir", f"{FULL}/run"),
                8, "no space left", full_disk=True),
        Mistake("train-bad-config", ("train", "--set", "replay.nope=1"),
                2, "unknown config key"),
        Mistake("status-unreachable-router", ("status", *UNREACHABLE, "--run", "x"),
                5, "start a router with `hdqn router`"),
        Mistake("status-nothing-alive", ("status", *ALONE, "--run", "nobody", "--timeout",
                                         "0.5"),
                6, "no process alive in run nobody"),
        Mistake("health-unreachable-router", ("health", "learner", *UNREACHABLE, "--run", "x"),
                5, "start a router with `hdqn router`"),
        Mistake("health-not-alive", ("health", "learner", *ALONE, "--run", "nobody",
                                     "--timeout", "0.5"),
                6, "learner/0 is not alive in run nobody"),
        Mistake("plot-not-a-run", ("plot", str(empty)), 2, "no metrics file"),
        Mistake("plot-full-disk", ("plot", str(files / "plotted"), "--out", f"{FULL}/plots"),
                8, "no space left", full_disk=True),
        Mistake("secure-bad-run", ("secure", "init", str(files / "secure"), "--run", "a/b"),
                2, "--run: expected 1-64"),
        Mistake("secure-full-disk", ("secure", "init", f"{FULL}/secure", "--run", "x"),
                8, "no space left", full_disk=True),
        Mistake("mdp-out-is-a-file", ("mdp", "--set", "mdp.seeds=1", "--set",
                                      "mdp.episodes=5", "--out", str(metrics)),
                2, "check the path"),
        Mistake("mdp-full-disk", ("mdp", "--set", "mdp.seeds=1", "--set", "mdp.episodes=5",
                                  "--no-plots", "--out", f"{FULL}/mdp"),
                8, "no space left", full_disk=True),
        Mistake("unknown-option", ("status", "--bogus"), 2, "unrecognized arguments: --bogus"),
    ]


def prepare(files: Path) -> None:
    """A Montezuma checkpoint (foreign to a MiniGrid run), a run directory holding none, a
    replay snapshot that is no snapshot, and a learner's metrics file."""
    import torch

    from hdqn.common.agents import agent_named
    from hdqn.common.config import load_config, to_dict
    from hdqn.common.domains import make_domain
    from hdqn.common.model.checkpoint import save_checkpoint
    from hdqn.learner.dqn import make_learners

    config = load_config(profile="test")
    domain = make_domain(config)
    learners = make_learners(agent_named("hdqn"), config.learner, domain, torch.device("cpu"))
    save_checkpoint(files / "foreign" / "checkpoints",
                    networks={name: learner.state_dict() for name, learner in learners.items()},
                    counters={"env_steps": 0, "param_version": 0},
                    schedule={"phase": 1, "epsilon": 1.0}, config=to_dict(config),
                    goal_names=domain.goal_names)
    (files / "empty-run" / "checkpoints").mkdir(parents=True)
    (files / "junk" / "replay").mkdir(parents=True)
    (files / "junk" / "replay" / "snapshot.npz").write_text("not a snapshot\n")
    (files / "plotted" / "metrics").mkdir(parents=True)
    (files / "plotted" / "metrics" / "scalars.csv").write_text(
        "wall_time,step,tag,value\n1.0,1,actors/extrinsic_return,0.0\n")


def namespaces_work() -> bool:
    """Whether this user may mount a tmpfs in a mount namespace of its own."""
    if shutil.which("unshare") is None:
        return False
    done = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs tmpfs /tmp"],
                          capture_output=True, timeout=30)
    return done.returncode == 0


def command_line(mistake: Mistake) -> list[str]:
    argv = hdqn_command(*mistake.argv)
    if not mistake.full_disk:
        return argv
    fill = (f"mount -t tmpfs -o size=64k tmpfs {FULL} && "
            f"(head -c 1048576 /dev/zero > {FULL}/filler 2>/dev/null; true) && exec \"$@\"")
    return ["unshare", "-rm", "sh", "-c", fill, "sh", *argv]


@dataclass
class Outcome:
    mistake: Mistake
    code: int | None  # None: it did not end in time (and was killed)
    stderr: str = ""


def run_all(all_mistakes: list[Mistake], logs: Path) -> dict[str, Outcome]:
    """Every mistake's outcome, PARALLEL at a time, each ended by its PID if still running at
    the deadline."""
    pending, running, outcomes = list(all_mistakes), {}, {}
    by_name = {mistake.name: mistake for mistake in all_mistakes}
    deadline = time.monotonic() + DEADLINE_S
    try:
        while (pending or running) and time.monotonic() < deadline:
            while pending and len(running) < PARALLEL:
                mistake = pending.pop(0)
                with open(logs / f"{mistake.name}.err", "wb") as err:
                    running[mistake.name] = subprocess.Popen(
                        command_line(mistake), stdout=subprocess.DEVNULL, stderr=err,
                        stdin=subprocess.DEVNULL, start_new_session=True)
            for name, process in list(running.items()):
                if process.poll() is not None:
                    outcomes[name] = Outcome(by_name[name], process.returncode)
                    del running[name]
            time.sleep(0.05)
    finally:
        for name, process in running.items():
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=10)
            outcomes[name] = Outcome(by_name[name], None)
    for name, outcome in outcomes.items():
        outcome.stderr = (logs / f"{name}.err").read_text(errors="replace")
    return outcomes


@pytest.fixture(scope="module")
def held_port() -> Iterator[int]:
    """A port of 127.0.0.1 that something listens on."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        yield holder.getsockname()[1]


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory, held_port) -> dict[str, Outcome]:
    files = tmp_path_factory.mktemp("mistakes")
    logs = tmp_path_factory.mktemp("stderr")
    prepare(files)
    Path(FULL).mkdir(exist_ok=True)
    full_disks = namespaces_work()
    chosen = [m for m in mistakes(files, held_port) if full_disks or not m.full_disk]
    return run_all(chosen, logs)


@pytest.mark.parametrize("name", [m.name for m in mistakes(Path("/files"), 0)])
def test_a_mistake_is_one_line_and_its_kinds_exit_code(name, outcomes):
    if name not in outcomes:
        pytest.skip("a full disk needs a tmpfs mounted in a mount namespace (unshare -rm)")
    outcome = outcomes[name]
    mistake, command = outcome.mistake, outcome.mistake.argv[0]
    assert outcome.code is not None, f"it never ended; stderr:\n{outcome.stderr}"
    assert "Traceback" not in outcome.stderr, outcome.stderr
    lines = outcome.stderr.strip().splitlines()
    own = [line for line in lines if line.startswith(f"hdqn {command}:")]
    assert own == lines[-1:], outcome.stderr  # one line of its own, the last
    assert mistake.says in own[0], own[0]
    assert outcome.code == mistake.code, outcome.stderr


def test_every_kind_is_one_exit_code_in_help_and_docs():
    shown = subprocess.run(hdqn_command("--help"), capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0
    codes = [item.code for item in EXIT_CODES]
    assert len(set(codes)) == len(codes)
    helped = {int(code) for code in re.findall(r"^  (\d+) ", shown.stdout, re.MULTILINE)}
    section = DOCS.read_text().split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    documented = {int(code) for code in re.findall(r"^\| (\d+) \|", section, re.MULTILINE)}
    assert helped == documented == set(codes)
    kinds = [kind for item in EXIT_CODES for kind in item.kinds]
    assert len(set(kinds)) == len(kinds)  # a kind has one code
    assert {m.code for m in mistakes(Path("/files"), 0)} == set(codes) - {0, 1, 3, 130}
