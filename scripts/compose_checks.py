"""`make test-compose`'s checks: docker-compose.yml run on the images the setup built.

Runs docker-compose.yml with tests/compose/docker-compose.test.yml over it (the test profile, a
router from the hdqn image, the host's network) and checks what a user relies on:

- every service's health check turns healthy, and no container restarts;
- the learner's updates rise;
- `up --scale actor=3` adds an actor whose steps reach D1 (the replay server's `actors`);
- `stop` then `start` of the learner resumes it from its checkpoint;
- `down` leaves a checkpoint and a replay snapshot in the volumes, and the next `up` resumes
  the learner and restores the replay server from them.

What the processes count is read from `hdqn status` (their counters), never from the wording
of their logs. Every wait is bounded and fails naming what it waited for.
"""

from __future__ import annotations

import json
import os
import subprocess

import yaml

from scripts.host_commands import LOG_DIR, REPO, Failure, Phases, poll, sh

OVERRIDE = REPO / "tests/compose/docker-compose.test.yml"
PROJECT = "hdqn-compose-test"
RUN = "compose-test"


def container_logs(ident: str, tail: str = "all") -> str:
    """What a container printed, stdout and stderr (where hdqn logs) in one."""
    done = subprocess.run(["docker", "logs", "--tail", tail, ident], capture_output=True,
                          text=True, timeout=30)
    return done.stdout + done.stderr


class Compose:
    """docker compose (v2) or docker-compose (v1) on the project, with the test's variables:
    every service from `image`, the router on `port` of loopback."""

    def __init__(self, command: list[str], port: int, image: str) -> None:
        self.command, self.image = command, image
        self.env = dict(os.environ, HDQN_IMAGE=image, HDQN_PROFILE="test", HDQN_RUN=RUN,
                        HDQN_LOG_LEVEL="INFO", HDQN_ROUTER_PORT=str(port),
                        HDQN_CONNECT=f"tcp/127.0.0.1:{port}")
        self.connect = self.env["HDQN_CONNECT"]
        self.file = LOG_DIR / "docker-compose.merged.yml"

    def files(self, *names: str) -> list[str]:
        return [arg for name in names for arg in ("-f", str(REPO / name))]

    def __call__(self, *args: str, timeout_s: float = 300) -> str:
        return sh([*self.command, "-p", PROJECT, "-f", str(self.file), *args], timeout_s,
                  self.env)

    def config(self, *names: str) -> dict:
        """The configuration compose makes of these files (checked by compose itself)."""
        return yaml.safe_load(sh([*self.command, *self.files(*names), "config"], 60, self.env))

    def containers(self, service: str | None = None) -> list[dict]:
        labels = [f"label=com.docker.compose.project={PROJECT}"]
        if service:
            labels.append(f"label=com.docker.compose.service={service}")
        ids = sh(["docker", "ps", "-aq", *(a for label in labels for a in ("--filter", label))],
                 30).split()
        return json.loads(sh(["docker", "inspect", *ids], 30)) if ids else []

    def container(self, service: str) -> dict:
        found = self.containers(service)
        if len(found) != 1:
            raise Failure(f"expected one {service} container, found {len(found)}")
        return found[0]

    def status(self) -> dict:
        """`hdqn status --json`, run in the learner's container."""
        out = sh(["docker", "exec", self.container("learner")["Id"], "hdqn", "status",
                  "--connect", self.connect, "--run", RUN, "--json", "--timeout", "3"], 60)
        return json.loads(out)["status"]

    def volumes(self) -> dict[str, str]:
        """compose's volume name (runs, checkpoints, ...) -> the engine's."""
        names = sh(["docker", "volume", "ls", "-q", "--filter",
                    f"label=com.docker.compose.project={PROJECT}"], 30).split()
        if not names:
            return {}
        found = json.loads(sh(["docker", "volume", "inspect", *names], 30))
        return {v["Labels"]["com.docker.compose.volume"]: v["Name"] for v in found}

    def leftovers(self) -> list[str]:
        label = f"label=com.docker.compose.project={PROJECT}"
        kinds = (("container", ["docker", "ps", "-aq"]), ("network", ["docker", "network", "ls",
                 "-q"]), ("volume", ["docker", "volume", "ls", "-q"]))
        return [f"{kind} {name}" for kind, argv in kinds
                for name in sh([*argv, "--filter", label], 30).split()]

    def remove(self) -> None:
        """`down -v`: the project's containers, networks and volumes gone (the images stay)."""
        self("down", "-v", "--remove-orphans", timeout_s=300)
        if self.leftovers():
            raise Failure(f"left after down -v: {self.leftovers()}")

    def diagnose(self) -> str:
        lines = []
        for c in self.containers():
            health = c["State"].get("Health") or {}
            last = (health.get("Log") or [{}])[-1].get("Output", "").strip()
            lines.append(f"--- {c['Name']}: {c['State']['Status']}, health "
                         f"{health.get('Status', 'none')}, restarts {c['RestartCount']}"
                         + (f", last check: {last[-300:]}" if last else ""))
            lines.extend("    " + line for line in container_logs(c["Id"], "15").splitlines())
        return "\n".join(lines)


def refuse_leftovers(compose: Compose) -> None:
    """A project left by an earlier run would mix with this one: the user removes it."""
    if compose.leftovers():
        raise Failure(f"project {PROJECT} already has {compose.leftovers()}: "
                      f"remove them (docker-compose -p {PROJECT} down -v) and rerun")


def write_config(compose: Compose) -> None:
    """What the run is made of: compose's own merge of docker-compose.yml and the test override,
    with one change an override cannot make in compose v1 (v2 has `!reset`): the router's
    published ports are left out. On the host's network the engine discards them anyway, but
    v1's client refuses to create a container with both. Every service must be on the host's
    network (for one that is not, compose would make a bridge). The GPU override must make a
    configuration too (what it holds: tests/test_compose.py)."""
    compose.config("docker-compose.yml", "docker-compose.gpu.yml")
    config = compose.config("docker-compose.yml", str(OVERRIDE))
    for name, service in config["services"].items():
        if service.get("network_mode") != "host":
            raise Failure(f"{name} is not on the host's network in {OVERRIDE}")
    config["services"]["router"].pop("ports", None)
    compose.file.write_text(yaml.safe_dump(config, sort_keys=False))
    print(f"   {compose.file}")


# --- what the checks read --------------------------------------------------------------------


def wait_healthy(compose: Compose, expected: dict[str, int], timeout_s: float) -> None:
    def healthy() -> str | None:
        containers = compose.containers()
        counts = {name: 0 for name in expected}
        states = []
        for c in containers:
            service = c["Config"]["Labels"]["com.docker.compose.service"]
            counts[service] = counts.get(service, 0) + 1
            health = (c["State"].get("Health") or {}).get("Status", "no health check")
            states.append(f"{c['Name'].lstrip('/')}={health}")
            if c["RestartCount"]:
                raise Failure(f"{c['Name']} restarted {c['RestartCount']} times\n"
                              + compose.diagnose())
        if counts != expected or any(not s.endswith("=healthy") for s in states):
            return None
        return ", ".join(sorted(states))

    print(f"   {poll(healthy, timeout_s, f'healthy containers {expected}', 2.0)}")


def learner_updates(compose: Compose) -> int:
    return int(compose.status().get("learner/0", {}).get("updates", 0))


def d1_actors(compose: Compose) -> dict[str, int]:
    """actor id -> its steps in D1, as the replay server counts them."""
    return dict(compose.status().get("replay/0", {}).get("actors", {}))


def replay_restored(compose: Compose) -> str | None:
    """What the replay server restored from the snapshot in its volume, once it answers having
    restored D1 transitions (its `restored` and `snapshot` counters)."""
    replay = compose.status().get("replay/0", {})
    restored, path = replay.get("restored", {}), replay.get("snapshot", {}).get("path", "")
    if restored.get("d1", 0) <= 0:
        return None
    if not path.endswith("/replay/snapshot.npz"):
        raise Failure(f"the replay server restored from {path!r}, not its volume's snapshot")
    return f"d1 {restored['d1']}, d2 {restored.get('d2', 0)} from {path}"


def learner_resumed(compose: Compose) -> tuple[str, int] | None:
    """The checkpoint the learner resumed from and the updates it held, once a learner answers
    that resumed from one (its `resumed_from` counter; a fresh learner has none)."""
    resumed = compose.status().get("learner/0", {}).get("resumed_from")
    if not resumed:
        return None
    return resumed["checkpoint"], sum(n for key, n in resumed.items() if key.endswith("_updates"))


# --- the run ---------------------------------------------------------------------------------


def run_stack(compose: Compose, phases: Phases) -> None:
    """Every check, in order, each a phase; the first that does not hold raises Failure."""
    with phases("up: router, replay, learner, 2 actors healthy"):
        compose("up", "-d", "--no-build", "--scale", "actor=2")
        wait_healthy(compose, {"router": 1, "replay": 1, "learner": 1, "actor": 2}, 300)

    with phases("learner updates rising"):
        first = poll(lambda: learner_updates(compose), 300, "learner updates > 0", 3.0)
        later = poll(lambda: (n := learner_updates(compose)) > first and n, 120,
                     f"learner updates past {first}", 3.0)
        print(f"   updates {first} -> {later}")

    with phases("--scale actor=3: a third actor's steps in D1"):
        before = d1_actors(compose)
        compose("up", "-d", "--no-build", "--scale", "actor=3")
        new = poll(lambda: {a: n for a, n in d1_actors(compose).items()
                            if a not in before and n > 0}, 180,
                   f"a new actor id with steps in D1 besides {sorted(before)}", 3.0)
        print(f"   new actor in D1: {new}")
        wait_healthy(compose, {"router": 1, "replay": 1, "learner": 1, "actor": 3}, 120)

    with phases("stop/start learner: resumes from its checkpoint"):
        at_stop = learner_updates(compose)
        compose("stop", "learner", timeout_s=120)
        compose("start", "learner", timeout_s=120)
        checkpoint, resumed = poll(lambda: learner_resumed(compose), 180,
                                   "the learner resumed from a checkpoint (status: resumed_from)",
                                   3.0)
        print(f"   learner resumed from {checkpoint}: {resumed} updates (at stop: {at_stop})")
        if resumed < at_stop:
            raise Failure(f"the learner resumed from {checkpoint} with {resumed} updates, fewer "
                          f"than the {at_stop} it had when stopped")
        poll(lambda: learner_updates(compose) > resumed, 180,
             "learner updates rising after its restart", 3.0)
        wait_healthy(compose, {"router": 1, "replay": 1, "learner": 1, "actor": 3}, 120)

    with phases("down: a checkpoint and a snapshot left in the volumes"):
        compose("down", timeout_s=300)
        if compose.containers():
            raise Failure(f"containers left after down: {compose.leftovers()}")
        volumes = compose.volumes()
        if not {"checkpoints", "replay-snapshots"} <= set(volumes):
            raise Failure(f"volumes after down: {volumes}")
        listing = sh(["docker", "run", "--rm", "--network", "none", "--entrypoint", "sh",
                      "-v", f"{volumes['checkpoints']}:/checkpoints:ro",
                      "-v", f"{volumes['replay-snapshots']}:/replay:ro", compose.image, "-c",
                      "ls -l /checkpoints/*.pt /replay/snapshot.npz"], 60)
        print("   " + listing.strip().replace("\n", "\n   "))

    with phases("up again: resumed and restored from the volumes"):
        compose("up", "-d", "--no-build", "--scale", "actor=2")
        restored = poll(lambda: replay_restored(compose), 180,
                        "the replay server restored from its snapshot (status: restored d1)", 3.0)
        print(f"   replay restored {restored}")
        checkpoint, resumed = poll(lambda: learner_resumed(compose), 180,
                                   "the learner resumed from a checkpoint (status: resumed_from)",
                                   3.0)
        print(f"   learner resumed from {checkpoint}: {resumed} updates")
        wait_healthy(compose, {"router": 1, "replay": 1, "learner": 1, "actor": 2}, 180)
