"""`hdqn train --profile test` as a user runs it, checked from the outside."""

from __future__ import annotations

import csv
import json
import signal
import subprocess

import pytest

from hdqn.common.transport.keys import Keys
from hdqn.common.transport.session import ZenohSettings, collect_status, open_session
from tests.conftest import hdqn_command, reported_port, wait_until

pytestmark = pytest.mark.slow


def pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_local_training_run_end_to_end(tmp_path, processes):
    run = "e2e"
    run_dir = tmp_path / "run"
    # MiniGrid: the launcher, its children and the run's files are the game's business only
    # through the domain, and both networks learn within seconds (compose's local run and
    # test_eval play Montezuma through the same processes and `hdqn eval`).
    launcher = processes.start(hdqn_command(
        "train", "--profile", "test", "--domain", "minigrid", "--run", run, "--run-dir",
        str(run_dir), "--port", "0", "--duration", "400"), log_path=tmp_path / "train.log")
    port = reported_port(run_dir / "router.port", launcher)
    settings = ZenohSettings(run=run, connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=60)
    first_version = {}

    def actor_version(status):
        return int(status.get("actor/actor-0", {}).get("param_version", 0))

    with open_session(settings) as session:
        def learning(status):
            version = actor_version(status)
            if version and "v" not in first_version:
                first_version["v"] = version
            learner = status.get("learner/0", {})
            replay = status.get("replay/0", {})
            return (learner.get("controller_updates", 0) > 20
                    and learner.get("meta_updates", 0) > 2
                    and replay.get("d1", {}).get("size", 0) > 500
                    and replay.get("d2", {}).get("size", 0) > 10
                    and "v" in first_version and version >= first_version["v"] + 2)

        status = wait_until(lambda: (s := collect_status(session, Keys(run), timeout_s=1.0))
                            and learning(s)
                            and s, 240, "learning on both networks and two new versions",
                            every_s=1.0)
    assert launcher.poll() is None
    launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=180) == 0
    result = json.loads((run_dir / "train-result.json").read_text())
    assert (result["stopped_by"], result["exit_code"], result["router_port"]) == (
        "signal", 0, port)
    children = result["children"]
    assert sorted(children) == ["actor/actor-0", "learner/0", "replay/0", "router/0"]
    assert {name: child["exit_code"] for name, child in children.items()} == dict.fromkeys(
        children, 0)
    assert not [name for name, child in children.items() if pid_alive(child["pid"])]
    assert status["actor/actor-0"]["d1_sent"] > 0
    assert list((run_dir / "checkpoints").glob("*.pt"))
    assert list((run_dir / "replay").glob("snapshot*"))
    assert list((run_dir / "metrics").glob("events.out.tfevents.*"))
    with open(run_dir / "metrics" / "scalars.csv") as handle:
        tags = {row["tag"] for row in csv.DictReader(handle)}
    assert {"controller/loss", "meta/loss", "learner/updates_per_s",
            "learner/param_version", "actors/extrinsic_return"} <= tags
    assert str(run_dir) in (tmp_path / "train.log").read_text()  # told where the run is

    # The run's own checkpoint is self-describing: eval and plot need nothing else.
    video = tmp_path / "play.mp4"
    played = subprocess.run(hdqn_command(
        "eval", str(run_dir), "--episodes", "1", "--max-steps", "100", "--video", str(video)),
        capture_output=True, text=True, timeout=120)
    assert played.returncode == 0, played.stderr
    assert "return" in played.stdout and video.stat().st_size > 10_000
    plotted = subprocess.run(hdqn_command("plot", str(run_dir)), capture_output=True, text=True,
                             timeout=120)
    assert plotted.returncode == 0, plotted.stderr
    assert len(list((run_dir / "plots").glob("*.png"))) == 4


def test_prioritized_replay_goes_through_the_learner_and_back(tmp_path, processes):
    """Under replay.sampler=prioritized the learner sends each batch's |TD errors| back and the
    replay server applies them to both tables."""
    run = "prioritized"
    launcher = processes.start(hdqn_command(
        "train", "--profile", "test", "--domain", "minigrid", "--run", run, "--run-dir",
        str(tmp_path / "run"), "--port", "0", "--duration", "300",
        "--set", "replay.sampler=prioritized"), log_path=tmp_path / "train.log")
    port = reported_port(tmp_path / "run" / "router.port", launcher)
    settings = ZenohSettings(run=run, connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=60)
    with open_session(settings) as session:
        def updated() -> dict | None:
            replay = collect_status(session, Keys(run), "replay", timeout_s=1.0).get(
                "replay/0", {})
            tables = [replay.get(table, {}) for table in ("d1", "d2")]
            done = all(t.get("sampler") == "prioritized" and t.get("priorities_updated", 0)
                       >= 10 * t.get("configured_samples_per_env_step", 1) for t in tables)
            return replay if done else None

        replay = wait_until(updated, 150, "priorities sent back for both tables", every_s=1.0)
    assert replay["rejected_total"] == 0, replay["rejected"]
    launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=180) == 0


def test_a_router_that_cannot_start_stops_the_run_before_anything_else_starts(tmp_path):
    secure = tmp_path / "secure"
    made = subprocess.run(hdqn_command("secure", "init", str(secure), "--run", "broken"),
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    (secure / "users.txt").unlink()  # the router cannot authenticate anyone: it does not start
    done = subprocess.run(hdqn_command(
        "train", "--profile", "test", "--run", "broken", "--run-dir", str(tmp_path / "run"),
        "--port", "0", "--secure", str(secure), "--set", "zenoh.connect_timeout_s=1"),
        capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stderr
    result = json.loads((tmp_path / "run" / "train-result.json").read_text())
    assert (result["stopped_by"], result["router_port"]) == ("router", None)
    assert list(result["children"]) == ["router/0"]  # nothing started without a router
    assert result["children"]["router/0"]["exit_code"] not in (0, None)


def test_train_refuses_a_port_out_of_range(tmp_path):
    done = subprocess.run(hdqn_command("train", "--port", "70000", "--run-dir",
                                       str(tmp_path / "run")),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert not (tmp_path / "run").exists()
