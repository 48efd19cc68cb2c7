"""A running `--profile test` run survives its processes joining, dying and coming back.

One run (router, replay, learner, actor-0) is shared by the tests of this module to save start
time; each test checks its own fault from the outside (status queries, exit codes, the run
directory; never a log's wording) and leaves the run as it found it: a learner, a replay server
and actor-0 alive. The processes are started with the command lines `hdqn train` gives them
(`child_commands`), the router on port 0 (it reports the port it got).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from hdqn.actors.outbox import OUTBOX_LIMIT
from hdqn.common.algo.exploration import LinearSchedule
from hdqn.common.cli import config_from_args
from hdqn.common.commands import train as launcher
from hdqn.common.config import load_config
from hdqn.common.model.checkpoint import latest_checkpoint, load_checkpoint
from hdqn.common.transport.keys import Keys, host_actor_prefix
from hdqn.common.transport.session import ZenohSettings, collect_status, open_session
from hdqn.replay_server.rate_limiter import configured_ratio
from tests.conftest import Processes, hdqn_command, reported_port, wait_until

# One live run per module, on one xdist worker (make test runs --dist loadgroup).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("faults")]

RUN = "faults"
CHECKPOINT_EVERY_S = 5  # so that a SIGKILLed learner has a recent checkpoint to resume from
SNAPSHOT_EVERY_S = 10  # and a SIGKILLed replay server a recent snapshot
# MiniGrid: the faults are the processes', whatever the game, and its learner reaches each
# milestone below in a fraction of the CPU a Montezuma learner takes (the suite runs on 2 cores).
DOMAIN = ("--domain", "minigrid")
TEST_PROFILE = load_config(None, ["run.domain=minigrid"], "test")
# Short segments keep the burst an actor holds while the replay server or the router is away
# (OUTBOX_LIMIT messages) small, so that the paced learner samples it in seconds, not minutes.
SEGMENT_STEPS = 12
D1_MIN_SIZE = TEST_PROFILE.replay.d1_min_size
# Room for every step of the module (some tens of thousands): a D1 that wraps evicts the
# transitions whose frames it overwrites, and its size no longer adds up from what came in.
D1_CAPACITY = 150_000


def launcher_commands(port: int, run: str, run_dir: Path | str, *, profile: str = "test",
                      actors: int = 1, overrides: tuple[str, ...] = (),
                      options: tuple[str, ...] = ()) -> dict[tuple[str, str], list[str]]:
    """(role, id) -> argv, as `hdqn train --profile P --run RUN --run-dir DIR --port PORT
    [options]` starts them once its router listens on PORT (`--run` and `--run-dir` reach the
    launcher's children as these two overrides)."""
    parser = argparse.ArgumentParser()
    launcher.add_arguments(parser)
    sets = [f"run.name={run}", f"run.run_dir={run_dir}", *overrides]
    args = parser.parse_args(["--profile", profile, "--port", str(port), "--actors", str(actors),
                              *[part for item in sets for part in ("--set", item)], *options])
    args.log_level = "INFO"
    return {(role, ident): argv for role, ident, argv in
            launcher.child_commands(args, config_from_args(args))}


class LiveRun:
    """The processes of one run on loopback, their logs, and status read through Zenoh."""

    def __init__(self, root: Path, processes: Processes, run: str,
                 overrides: tuple[str, ...] = (), options: tuple[str, ...] = ()) -> None:
        self.root, self.processes, self.run = root, processes, run
        self.overrides, self.options = overrides, options
        self.run_dir = root / "run"
        self.log_dir = root / "logs"
        self.log_dir.mkdir()
        self.commands = launcher_commands(0, run, self.run_dir, actors=2, overrides=overrides,
                                          options=options)
        self.port = 0
        self.running: dict[tuple[str, str], subprocess.Popen] = {}
        self.logs: dict[tuple[str, str], Path] = {}
        self.session = None

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start_router(self) -> None:
        """The router on port 0, then every command given the port it got (a restarted router
        listens on that port again)."""
        router = self.start("router", "0")
        self.port = reported_port(self.run_dir / launcher.ROUTER_PORT_FILE, router)
        self.commands = launcher_commands(self.port, self.run, self.run_dir, actors=2,
                                          overrides=self.overrides, options=self.options)

    def start(self, role: str, ident: str, argv: list[str] | None = None) -> subprocess.Popen:
        """Start (or restart) a process; every start has its own log file."""
        starts = len(list(self.log_dir.glob(f"{role}-{ident}.*.log")))
        log_path = self.log_dir / f"{role}-{ident}.{starts}.log"
        process = self.processes.start(argv or self.commands[(role, ident)], log_path=log_path)
        self.running[(role, ident)], self.logs[(role, ident)] = process, log_path
        return process

    def stop(self, role: str, ident: str, sig: signal.Signals, timeout_s: float = 60) -> int:
        process = self.running[(role, ident)]
        process.send_signal(sig)
        return process.wait(timeout=timeout_s)

    def log(self, role: str, ident: str) -> str:
        return self.logs[(role, ident)].read_text(errors="replace")

    def status(self, role: str = "*") -> dict[str, dict]:
        return collect_status(self.session, Keys(self.run), role, timeout_s=1.0)

    def wait_status(self, what: str, predicate: Callable[[dict], bool],
                    timeout_s: float = 60) -> dict:
        last: dict = {}

        def check() -> dict | None:
            last["status"] = status = self.status()
            return status if predicate(status) else None
        try:
            return wait_until(check, timeout_s, what, every_s=1.0)
        except AssertionError as error:  # say what the run looked like when time ran out
            raise AssertionError(f"{error}; last status: {last.get('status')}") from None


def d1(status: dict) -> dict:
    return status.get("replay/0", {}).get("d1", {})


def learner_updates(status: dict) -> int:
    return int(status.get("learner/0", {}).get("controller_updates", -1))


def learner_actors(status: dict) -> int:
    """How many actors the learner sees alive."""
    return int(status.get("learner/0", {}).get("actors", -1))


def replay_actors(status: dict) -> dict[str, int]:
    """The actors the replay server sees alive, each with its steps in D1."""
    return status.get("replay/0", {}).get("actors", {})


def actor_status(status: dict, ident: str = "actor-0") -> dict:
    return status.get(f"actor/{ident}", {})


@contextlib.contextmanager
def started_run(root: Path, run: str, overrides: tuple[str, ...] = (),
                options: tuple[str, ...] = ()) -> Iterator[LiveRun]:
    """Router, replay server, learner and actor-0 of `run`, once the learner is updating."""
    processes = Processes()
    live = LiveRun(root, processes, run, overrides, options)
    try:
        live.start_router()
        for role, ident in (("replay", "0"), ("learner", "0"), ("actor", "actor-0")):
            live.start(role, ident)
        settings = ZenohSettings(run=run, connect=(live.endpoint,), connect_timeout_s=30)
        with open_session(settings) as session:
            live.session = session
            live.wait_status("the learner updating on actor-0's data", lambda s: (
                learner_updates(s) >= 5 and d1(s).get("size", 0) >= D1_MIN_SIZE), timeout_s=150)
            yield live
    finally:
        processes.end_all()


@pytest.fixture(scope="module")
def live_run(tmp_path_factory) -> Iterator[LiveRun]:
    with started_run(tmp_path_factory.mktemp("faults"), RUN, overrides=(
            f"actor.segment_steps={SEGMENT_STEPS}",
            f"learner.checkpoint_every_s={CHECKPOINT_EVERY_S}",
            f"replay.snapshot_interval_s={SNAPSHOT_EVERY_S}",
            f"replay.d1_capacity={D1_CAPACITY}"), options=DOMAIN) as run:
        yield run


def test_actor_attached_from_another_shell_gets_latest_parameters_and_feeds_d1(live_run):
    # Attached once the run has counted env steps, so that the run's schedule and the actor's
    # own count (0) differ.
    before = live_run.wait_status("the learner's and the replay server's status, env steps "
                                  "counted", lambda s: (
        "replay/0" in s and s.get("learner/0", {}).get("env_steps", 0) > 0))
    version_at_attach = before["learner/0"]["param_version"]
    # As a user types it in another shell: no id (the default is unique per host and process).
    attached = live_run.start("actor", "attached", hdqn_command(
        "actor", "--connect", live_run.endpoint, "--run", RUN, "--profile", "test", *DOMAIN))
    ident = f"{host_actor_prefix()}{attached.pid}"
    joined = live_run.wait_status("the attached actor acting, seen by the replay server and "
                                  "the learner", lambda s: (
        ident in replay_actors(s) and learner_actors(s) == learner_actors(before) + 1
        and "first_param_version" in actor_status(s, ident)))
    # the latest at once, not v0 then a wait
    assert actor_status(joined, ident)["first_param_version"] >= version_at_attach
    # It explores as the run's schedule stands, not as at a run's start: its own count is 0.
    run_steps = before["learner/0"]["env_steps"]
    following = live_run.wait_status("the attached actor on the run's schedule", lambda s: (
        actor_status(s, ident).get("schedule_env_steps", 0) >= run_steps > 0))
    counters = actor_status(following, ident)
    ex = TEST_PROFILE.exploration
    cap = LinearSchedule(ex.epsilon_start, ex.epsilon_end, ex.epsilon1_anneal_steps)
    assert max(counters["epsilon1"].values()) <= cap(counters["schedule_env_steps"]) + 1e-4 < 1
    live_run.wait_status("the attached actor's steps in D1 and its parameter version", lambda s: (
        replay_actors(s).get(ident, 0) > 0
        and actor_status(s, ident).get("param_version", 0)
        >= actor_status(joined, ident)["first_param_version"]), timeout_s=30)

    assert live_run.stop("actor", "attached", signal.SIGTERM) == 0
    live_run.wait_status("the attached actor gone for the learner and the replay server",
                         lambda s: ident not in replay_actors(s)
                         and learner_actors(s) == learner_actors(before), timeout_s=30)


def test_an_actor_that_does_not_fit_the_run_exits_2_instead_of_acting(live_run):
    """Another domain (or frame stack, profile, agent): the learner's parameters do not load,
    and the actor says so and exits, rather than act with its own weights while the replay
    server rejects all it sends."""
    before = live_run.wait_status("the replay server's status", lambda s: "replay/0" in s)
    actor = live_run.start("actor", "misfit", hdqn_command(
        "actor", "--connect", live_run.endpoint, "--run", RUN, "--profile", "test",
        "--id", "misfit"))  # without --domain minigrid: Montezuma's networks
    assert actor.wait(timeout=60) == 2
    after = live_run.wait_status("the replay server's status", lambda s: "replay/0" in s)
    # it sent nothing for the replay server to reject
    assert after["replay/0"]["rejected_total"] == before["replay/0"]["rejected_total"]


def test_actor_killed_costs_only_its_log_line(live_run):
    live_run.start("actor", "actor-1")
    acting = live_run.wait_status("actor-1's steps in D1", lambda s: (
        replay_actors(s).get("actor-1", 0) > 0), timeout_s=60)

    assert live_run.stop("actor", "actor-1", signal.SIGKILL) == -signal.SIGKILL
    before = live_run.wait_status("actor-1 gone for the replay server and the learner", lambda s: (
        "actor-1" not in replay_actors(s)
        and learner_actors(s) == learner_actors(acting) - 1), timeout_s=30)
    live_run.wait_status("the learner going on with actor-0 alone", lambda s: (
        learner_updates(s) >= learner_updates(before) + 10
        and d1(s).get("inserted", 0) > d1(before).get("inserted", 0)), timeout_s=60)
    after = live_run.status()
    assert "actor-1" not in after["replay/0"]["actors"]
    assert after["replay/0"]["rejected_total"] == 0  # its cut-off segment damaged nothing
    assert live_run.running[("replay", "0")].poll() is None
    assert live_run.running[("learner", "0")].poll() is None


def test_learner_killed_resumes_from_its_newest_checkpoint(live_run):
    checkpoints = live_run.run_dir / "checkpoints"
    live_run.wait_status("a checkpoint after some updates", lambda s: (
        learner_updates(s) > 0 and latest_checkpoint(checkpoints) is not None
        and load_checkpoint(latest_checkpoint(checkpoints))["counters"]["controller_updates"]
        > 0), timeout_s=3 * CHECKPOINT_EVERY_S)

    assert live_run.stop("learner", "0", signal.SIGKILL) == -signal.SIGKILL
    gone = live_run.wait_status("actor-0 seeing the learner gone", lambda s: (
        "learner/0" not in s and actor_status(s).get("learners", {}).get("alive") == 0),
        timeout_s=30)
    newest = latest_checkpoint(checkpoints)
    saved = load_checkpoint(newest)["counters"]
    live_run.start("learner", "0")
    resumed = live_run.wait_status("the learner restarted", lambda s: (
        "resumed_from" in s.get("learner/0", {})), timeout_s=60)
    assert resumed["learner/0"]["resumed_from"] == resumed_counters(newest, saved)
    status = live_run.wait_status("the restarted learner updating past the checkpoint", lambda s: (
        learner_updates(s) > saved["controller_updates"]), timeout_s=60)
    learner = status["learner/0"]
    assert learner["param_version"] > saved["param_version"]
    # The replay server's inserts before the checkpoint are not counted a second time.
    assert saved["env_steps"] <= learner["env_steps"] <= d1(status)["inserted"]
    learners = actor_status(status)["learners"]
    assert learners["alive"] == 1 and learners["joined"] > actor_status(gone)["learners"]["joined"]
    live_run.wait_status("actor-0 acting with the restarted learner's parameters", lambda s: (
        s.get("actor/actor-0", {}).get("param_version", 0) > saved["param_version"]),
        timeout_s=30)


def resumed_counters(checkpoint: Path, saved: dict) -> dict:
    """What a learner resumed from `checkpoint`, its newest and undamaged, reports in its
    status (`resumed_from`)."""
    return {"checkpoint": checkpoint.name, "fallbacks": 0, "damaged": "",
            "param_version": saved["param_version"],
            "env_steps": saved["env_steps"], "controller_updates": saved["controller_updates"],
            "meta_updates": saved["meta_updates"]}


def test_learner_stopped_resumes_from_the_saved_update_count_and_version(live_run):
    updating = live_run.wait_status("the learner updating", lambda s: learner_updates(s) > 0)
    stopped_at = time.time()
    assert live_run.stop("learner", "0", signal.SIGTERM) == 0
    # On SIGTERM it checkpoints: the newest checkpoint is that one, with every update made.
    final = latest_checkpoint(live_run.run_dir / "checkpoints")
    assert final is not None, "no checkpoint written on SIGTERM"
    saved = load_checkpoint(final)["counters"]
    assert final.stat().st_mtime >= stopped_at - 0.05, "no checkpoint written on SIGTERM"
    assert saved["controller_updates"] >= learner_updates(updating)

    live_run.start("learner", "0")
    resumed = live_run.wait_status("the learner restarted", lambda s: (
        "resumed_from" in s.get("learner/0", {})), timeout_s=60)
    assert resumed["learner/0"]["resumed_from"] == resumed_counters(final, saved)
    # Its versions go on from the checkpoint's (a restart from v0 would show a lower one).
    assert resumed["learner/0"]["param_version"] > saved["param_version"]
    live_run.wait_status("updates going on from the saved count", lambda s: (
        learner_updates(s) > saved["controller_updates"]
        and s["learner/0"]["meta_updates"] >= saved["meta_updates"]))


def replay_counters(status: dict) -> dict:
    return status.get("replay/0", {})


def test_replay_server_restarted_restores_its_snapshot_while_actors_hold_data(live_run):
    live_run.wait_status("D1 filling", lambda s: d1(s).get("size", 0) >= D1_MIN_SIZE)
    assert live_run.stop("replay", "0", signal.SIGTERM, timeout_s=120) == 0
    live_run.wait_status("actor-0 holding data for the absent replay server", lambda s: (
        s.get("actor/actor-0", {}).get("held", 0) > 0))

    # The actor holds what it makes, up to its bound, and then stops acting.
    held = live_run.wait_status("actor-0's outbox full", lambda s: (
        s.get("actor/actor-0", {}).get("held", 0) >= OUTBOX_LIMIT), timeout_s=60)
    steps = held["actor/actor-0"]["env_steps"]
    # Paused: two status answers a second apart show no step beyond its next message.
    live_run.wait_status("actor-0 waiting a while", lambda s: (
        s["actor/actor-0"]["no_replay_s"] >= held["actor/actor-0"]["no_replay_s"] + 1.0))
    paused = live_run.status()["actor/actor-0"]
    assert paused["held"] == OUTBOX_LIMIT
    assert paused["env_steps"] - steps <= SEGMENT_STEPS

    live_run.start("replay", "0")
    status = live_run.wait_status("held data delivered and new data arriving", lambda s: (
        s.get("actor/actor-0", {}).get("held", -1) == 0
        and d1(s).get("inserted", 0) > 0
        and s["actor/actor-0"]["env_steps"] > paused["env_steps"]), timeout_s=60)
    replay = replay_counters(status)
    # Nothing held was lost or refused: D1 is the snapshot written on SIGTERM plus what came
    # since.
    assert replay["restored"]["d1"] > 0 and replay["rejected_total"] == 0, replay["rejected"]
    came_in = replay["restored"]["d1"] + d1(status)["inserted"]
    assert came_in < D1_CAPACITY, f"D1 filled up ({came_in} steps): raise D1_CAPACITY"
    assert d1(status)["size"] == came_in
    # Per actor, the server's count (carried by the snapshot) reaches what the actor had sent:
    # a held segment dropped or refused would leave it short for good.
    sent = status["actor/actor-0"]["d1_steps_sent"]
    live_run.wait_status(f"the replay server storing the {sent} steps actor-0 had sent",
                         lambda s: replay_counters(s).get("actors", {}).get("actor-0", 0) >= sent,
                         timeout_s=60)
    updates = learner_updates(status)
    live_run.wait_status("the learner sampling the restarted server", lambda s: (
        learner_updates(s) > updates + 5), timeout_s=60)


def test_replay_server_killed_restores_its_last_periodic_snapshot(live_run):
    """kill -9 leaves no snapshot on the way out: the restart restores the last periodic one
    (replay.snapshot_interval_s), and what arrived after it is the documented loss."""
    first = live_run.wait_status("the replay server's status", lambda s: "replay/0" in s)
    count = replay_counters(first)["snapshot"]["count"]
    written = live_run.wait_status("a periodic snapshot", lambda s: (
        replay_counters(s).get("snapshot", {}).get("count", 0) > count),
        timeout_s=SNAPSHOT_EVERY_S + 30)
    snapshot = replay_counters(written)["snapshot"]
    assert live_run.stop("replay", "0", signal.SIGKILL) == -signal.SIGKILL
    live_run.start("replay", "0")
    status = live_run.wait_status("the killed server back, with data arriving", lambda s: (
        d1(s).get("inserted", 0) > 0 and "restored" in replay_counters(s)), timeout_s=90)
    replay = replay_counters(status)
    assert replay["restored"] == {"d1": snapshot["d1"], "d2": snapshot["d2"]}
    # What arrived after the snapshot is lost, and with it the start of each episode then
    # open: that episode's later segments are refused as inconsistent, and nothing else is.
    assert set(replay["rejected"]) <= {"d1.inconsistent"}, replay["rejected"]
    sent_since = status["actor/actor-0"]["d1_sent"] - written["actor/actor-0"]["d1_sent"]
    assert replay["rejected_total"] <= sent_since, (replay["rejected"], sent_since)
    updates = learner_updates(status)
    live_run.wait_status("the learner sampling the restarted server", lambda s: (
        learner_updates(s) > updates + 5), timeout_s=60)


def test_second_learner_on_a_run_is_refused(live_run):
    rival = live_run.start("learner", "rival", live_run.commands[("learner", "0")])
    assert rival.wait(timeout=60) == 3  # a second learner on the run: refused
    assert live_run.running[("learner", "0")].poll() is None
    before = learner_updates(live_run.wait_status("the first learner's status", lambda s: (
        learner_updates(s) >= 0)))
    live_run.wait_status("the first learner going on", lambda s: learner_updates(s) > before)


@pytest.mark.timeout(480)  # a paced, loaded learner may take minutes to take a held burst
def test_router_killed_and_restarted_the_run_reconnects(live_run):
    before = live_run.wait_status("the run learning", lambda s: (
        learner_updates(s) > 0 and "actor/actor-0" in s and d1(s).get("inserted", 0) > 0))
    assert live_run.stop("router", "0", signal.SIGKILL) == -signal.SIGKILL
    live_run.start("router", "0")  # on the port it had
    after = live_run.wait_status("learning and acting again through the new router", lambda s: (
        learner_updates(s) > learner_updates(before) + 5
        and d1(s).get("inserted", 0) > d1(before)["inserted"]
        and s.get("actor/actor-0", {}).get("held", -1) == 0), timeout_s=240)  # a held burst
    # actor-0 lost the replay server and the learner with the router, and found them again
    for others in ("replays", "learners"):
        then, now = actor_status(before)[others], actor_status(after)[others]
        assert now["left"] > then["left"] and now["alive"] == 1, (others, then, now)
    for role, ident in (("replay", "0"), ("learner", "0"), ("actor", "actor-0")):
        assert live_run.running[(role, ident)].poll() is None, f"{role}/{ident} exited"


@pytest.mark.timeout(600)  # its two waits (240 s, 300 s) are the bound
def test_after_every_fault_the_run_keeps_its_cadence_into_phase_2(live_run):
    """Paced (the default) through the kills and restarts above: the run crosses from phase 1
    (exploration.phase1_steps) into phase 2 and both tables are sampled near Algorithm 1's
    cadence (`configured_ratio` samples per env step), so no fault left the actors and the
    learner waiting on each other."""
    live_run.wait_status("phase 2 on the learner and the actor", lambda s: (
        s.get("learner/0", {}).get("phase") == 2
        and s.get("actor/actor-0", {}).get("phase") == 2), timeout_s=240)
    before = live_run.wait_status("the replay server's status", lambda s: "replay/0" in s)
    # A replay server's return lets through up to 64 held messages at once, which a CPU
    # learner then takes minutes to sample 8 times over while the actor waits (seen under the
    # suite's load: 175 s held, the learner at 5 updates/s): a long wait, not a deadlock.
    status = live_run.wait_status("both networks learning and the actor acting again", lambda s: (
        learner_updates(s) > learner_updates(before) + 10
        and s.get("actor/actor-0", {}).get("env_steps", 0)
        > before.get("actor/actor-0", {}).get("env_steps", 0)), timeout_s=300)
    replay = status["replay/0"]
    assert replay["pacing"] == "cadence"
    for table in ("d1", "d2"):
        counts = replay[table]
        # never ahead of the cadence by more than the limiter's buffer, even across restarts
        ratio = configured_ratio(TEST_PROFILE, table)
        allowed = ratio * (counts["limiter_env_steps"] - counts["limiter_ready_at"]) \
            + TEST_PROFILE.replay.error_buffer
        assert counts["limiter_samples"] <= allowed, (table, counts)
        # and near it: no fault left the learner starved (restarts cost some slack)
        assert counts["samples_per_env_step"] >= 0.5 * ratio, (table, counts)


def test_process_uses_the_zenoh_config_file_it_is_given(live_run, tmp_path):
    config = tmp_path / "zenoh.json5"
    config.write_text(f'{{ mode: "client", connect: {{ endpoints: ["{live_run.endpoint}"] }} }}')
    # No --connect, and the config section points nowhere: only the file can lead to the run.
    nowhere = ["--set", 'zenoh.connect=["tcp/127.0.0.1:9"]', "--set",
               "zenoh.connect_timeout_s=2", "--run", RUN]
    found = subprocess.run(hdqn_command("health", "learner", "--zenoh-config", str(config),
                                        *nowhere), capture_output=True, text=True, timeout=60)
    assert found.returncode == 0, found.stderr
    assert f"alive in run {RUN}: learner/0" in found.stdout
    without = subprocess.run(hdqn_command("health", "learner", *nowhere), capture_output=True,
                             text=True, timeout=60)
    assert without.returncode == 5  # no router there: no Zenoh session
