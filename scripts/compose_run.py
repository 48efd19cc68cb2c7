"""`make test-compose`: docker-compose.yml built and run for real on this host.

Starts the Docker engine if none answers (installing Debian's docker.io, docker-compose and
debootstrap where missing, as root) with no bridge and no iptables rules, so that every
container shares the host's network and no traffic leaves loopback. Builds a Debian bookworm
base image by debootstrap once (the host's CA bundle in it: pip reaches its index only through
that), then the hdqn image from it with torch's wheel from $PIP_FIND_LINKS when one lies there.
Then runs docker-compose.yml with tests/compose/docker-compose.test.yml over it (the test
profile, a router from the hdqn image, the host's network) and checks what a user relies on:

- every service's health check turns healthy, and no container restarts;
- the learner's updates rise;
- `up --scale actor=3` adds an actor whose steps reach D1 (the replay server's `actors`);
- `stop` then `start` of the learner resumes it from its checkpoint;
- `down` leaves a checkpoint and a replay snapshot in the volumes, and the next `up` resumes
  the learner and restores the replay server from them.

It removes the containers, networks and volumes it made (the images stay, a cache for the next
run), stops an engine it started, and prints how long each phase took. Every wait is bounded and
fails naming what it waited for, with each container's last log lines.

    .venv/bin/python -m scripts.compose_run [--cold] [--compose "docker-compose"]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import yaml

from tests.conftest import free_port

REPO = Path(__file__).resolve().parents[1]
OVERRIDE = REPO / "tests/compose/docker-compose.test.yml"
PROJECT = "hdqn-compose-test"
RUN = "compose-test"
IMAGE = "hdqn:compose-test"
BASE_IMAGE = "hdqn-base:bookworm"  # debootstrap's Debian bookworm: its python3 is 3.11
SUITE = "bookworm"
DEFAULT_MIRROR = "http://deb.debian.org/debian"
CA_BUNDLE = "/etc/ssl/certs/ca-certificates.crt"
PATH_ENV = "PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
PACKAGES = {"docker": "docker.io", "dockerd": "docker.io", "docker-compose": "docker-compose",
            "debootstrap": "debootstrap"}
HDQN_SERVICES = ("replay", "learner", "actor")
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
    try:
        return subprocess.run(argv, capture_output=True, timeout=timeout_s).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


# --- the engine ------------------------------------------------------------------------------


class Engine:
    """The Docker engine: the one that answers, or one this script starts and later stops."""

    def __init__(self) -> None:
        self.process: subprocess.Popen | None = None

    def ensure(self, need: list[str]) -> None:
        missing = sorted({PACKAGES[name] for name in need if shutil.which(name) is None})
        if missing:
            if os.geteuid() != 0:
                raise Failure(f"missing {', '.join(missing)}; install them (apt-get install "
                              f"{' '.join(missing)}) or run this as root")
            print(f"   apt-get install {' '.join(missing)}", flush=True)
            env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
            sh(["apt-get", "update", "-q"], 300, env)
            sh(["apt-get", "install", "-y", "-q", *missing], 900, env)

    def start(self) -> None:
        if succeeds(["docker", "info"]):
            print("   an engine answers already: using it (and leaving it running)")
            return
        if os.geteuid() != 0:
            raise Failure("no Docker engine answers `docker info`, and starting one needs root")
        LOG_DIR.mkdir(parents=True, exist_ok=True)
        log = LOG_DIR / "dockerd.log"
        print(f"   starting dockerd --bridge=none --iptables=false (log {log})", flush=True)
        with open(log, "ab") as out:
            self.process = subprocess.Popen(
                ["dockerd", "--bridge=none", "--iptables=false"],
                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True)

        def answers() -> bool:
            if self.process.poll() is not None:
                tail = "\n    ".join(log.read_text(errors="replace").splitlines()[-15:])
                raise Failure(f"dockerd exited with {self.process.returncode}:\n    {tail}")
            return succeeds(["docker", "info"], 5)

        poll(answers, 90, "dockerd answering `docker info`", 1.0)

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            print(f"   dockerd (pid {self.process.pid}) did not stop in 60 s: killing it")
            self.process.kill()
            self.process.wait(timeout=30)


# --- the images ------------------------------------------------------------------------------


def apt_mirror() -> str:
    """The Debian mirror of this host's apt sources (deb822 or one-line), else deb.debian.org."""
    sources = [*sorted(Path("/etc/apt/sources.list.d").glob("*.sources")),
               Path("/etc/apt/sources.list")]
    for path in sources:
        text = path.read_text() if path.is_file() else ""
        match = (re.search(r"^URIs:\s*(\S+/debian)/?\s*$", text, re.M)
                 or re.search(r"^deb\s+(?:\[[^]]*\]\s+)?(\S+/debian)/?\s", text, re.M))
        if match:
            return match[1]
    return DEFAULT_MIRROR


def ca_bundle() -> Path:
    path = Path(os.environ.get("PIP_CERT") or CA_BUNDLE)
    if not path.is_file():
        raise Failure(f"no CA bundle at {path} (PIP_CERT): pip in the image needs the host's")
    return path


def build_base_image(name: str) -> None:
    """Debian bookworm by debootstrap, with the host's CA bundle, as an image."""
    mirror = apt_mirror()
    with tempfile.TemporaryDirectory(prefix="hdqn-rootfs-") as root:
        print(f"   debootstrap --variant=minbase {SUITE} from {mirror}", flush=True)
        sh(["debootstrap", "--variant=minbase", SUITE, root, mirror], 900,
           log=LOG_DIR / "debootstrap.log")
        # Where pip is told it is (PIP_CERT), and among the local CAs, so that installing
        # ca-certificates in the image (python3 pulls it in) rebuilds the bundle with them.
        bundle = ca_bundle()
        for target in (Path(root) / str(bundle).lstrip("/"),
                       Path(root) / "usr/local/share/ca-certificates/host-bundle.crt"):
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(bundle, target)
        tar = subprocess.Popen(["tar", "-C", root, "-c", "."], stdout=subprocess.PIPE)
        try:
            sh(["docker", "import", "--change", f"ENV {PATH_ENV}", "-", name], 600,
               stdin=tar.stdout)
        finally:
            tar.stdout.close()
            if tar.wait(timeout=60) != 0:
                raise Failure(f"tar of the root filesystem exited with {tar.returncode}")


def dockerfile_arg(name: str) -> str:
    match = re.search(rf"^ARG {name}=(\S+)$", (REPO / "Dockerfile").read_text(), re.M)
    if not match:
        raise Failure(f"the Dockerfile declares no default for ARG {name}")
    return match[1]


def torch_wheel() -> Path | None:
    """A CPU torch wheel of the Dockerfile's version for bookworm's Python 3.11, if on disk."""
    version = dockerfile_arg("TORCH_VERSION")
    for folder in filter(None, os.environ.get("PIP_FIND_LINKS", "").split()):
        found = sorted(Path(folder).glob(f"torch-{version}+cpu-cp311-cp311-*linux*_x86_64.whl"))
        if found:
            return found[0]
    return None


def build_image(base: str, cold: bool) -> None:
    args = ["--build-arg", f"BASE_IMAGE={base}", "--build-arg", f"PIP_CERT={ca_bundle()}"]
    wheel = torch_wheel()
    if wheel:
        linked = REPO / "wheels" / wheel.name
        if not linked.exists():
            try:
                os.link(wheel, linked)
            except OSError:
                shutil.copyfile(wheel, linked)
        args += ["--build-arg", "TORCH_FIND_LINKS=/wheels"]
        print(f"   torch from {wheel}", flush=True)
    else:
        print("   no torch wheel in $PIP_FIND_LINKS: torch from the Dockerfile's index",
              flush=True)
    env = dict(os.environ, DOCKER_BUILDKIT="0")  # the classic builder, as Debian's engine has
    log = LOG_DIR / "build.log"
    print(f"   docker build (log {log})", flush=True)
    sh(["docker", "build", "--network", "host", *(["--no-cache"] if cold else []), *args,
        "-t", IMAGE, str(REPO)], 2400, env, log=log)


# --- compose ---------------------------------------------------------------------------------


def container_logs(ident: str, tail: str = "all") -> str:
    """What a container printed, stdout and stderr (where hdqn logs) in one."""
    done = subprocess.run(["docker", "logs", "--tail", tail, ident], capture_output=True,
                          text=True, timeout=30)
    return done.stdout + done.stderr


class Compose:
    """docker compose (v2) or docker-compose (v1) on the project, with the test's variables."""

    def __init__(self, command: list[str], port: int) -> None:
        self.command = command
        self.env = dict(os.environ, HDQN_IMAGE=IMAGE, HDQN_PROFILE="test", HDQN_RUN=RUN,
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

    def logs(self, service: str) -> str:
        return container_logs(self.container(service)["Id"])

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


def compose_command(chosen: str | None) -> list[str]:
    if chosen:
        return shlex.split(chosen)
    if succeeds(["docker", "compose", "version"]):
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise Failure("neither `docker compose` (v2) nor docker-compose (v1) is installed")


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


# --- the run ---------------------------------------------------------------------------------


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


def log_line(compose: Compose, service: str, pattern: str, timeout_s: float) -> str:
    """The first line of the service's log (of its container, since it was created) that
    matches pattern."""
    def found() -> str | None:
        return next((line for line in compose.logs(service).splitlines()
                     if re.search(pattern, line)), None)

    line = poll(found, timeout_s, f"{service} logging {pattern!r}", 2.0)
    print(f"   {service}: {line.strip()[-160:]}")
    return line


def resumed_updates(line: str) -> int:
    """The updates of a learner's "resumed from PATH: 272 controller / 271 meta updates, ..."."""
    match = re.search(r": ([\w /]+) updates, parameter", line)
    if not match:
        raise Failure(f"no update counts in {line!r}")
    return sum(int(n) for n in re.findall(r"\d+", match[1]))


def run_stack(compose: Compose, phases: Phases) -> None:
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
        line = log_line(compose, "learner", r"resumed from \S+/checkpoints/", 180)
        if resumed_updates(line) < at_stop:
            raise Failure(f"the learner resumed with fewer updates than {at_stop}: {line}")
        poll(lambda: learner_updates(compose) > resumed_updates(line), 180,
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
                      "-v", f"{volumes['replay-snapshots']}:/replay:ro", IMAGE, "-c",
                      "ls -l /checkpoints/*.pt /replay/snapshot.npz"], 60)
        print("   " + listing.strip().replace("\n", "\n   "))

    with phases("up again: resumed and restored from the volumes"):
        compose("up", "-d", "--no-build", "--scale", "actor=2")
        log_line(compose, "replay", r"restored \S+/replay/snapshot\.npz: d1 [1-9]", 180)
        log_line(compose, "learner", r"resumed from \S+/checkpoints/", 180)
        wait_healthy(compose, {"router": 1, "replay": 1, "learner": 1, "actor": 2}, 180)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cold", action="store_true",
                        help="rebuild both images from nothing (removes them first)")
    parser.add_argument("--compose", help="the compose command (default: `docker compose` if "
                        "installed, else docker-compose)")
    parser.add_argument("--base-image", help=f"a base image to use in place of {BASE_IMAGE} "
                        "(built by debootstrap when missing)")
    args = parser.parse_args()
    LOG_DIR.mkdir(parents=True, exist_ok=True)
    phases, engine = Phases(), Engine()
    compose: Compose | None = None
    base = args.base_image or BASE_IMAGE
    code = 0
    try:
        with phases("packages"):
            need = [] if succeeds(["docker", "info"]) else ["docker", "dockerd"]
            need += [] if args.compose or succeeds(["docker", "compose", "version"]) else [
                "docker-compose"]
            engine.ensure(need)
        with phases("engine"):
            engine.start()
        compose = Compose(compose_command(args.compose), free_port())
        print(f"   compose: {shlex.join(compose.command)}, router on {compose.connect}")
        if compose.leftovers():
            raise Failure(f"project {PROJECT} already has {compose.leftovers()}: "
                          f"remove them (docker-compose -p {PROJECT} down -v) and rerun")
        with phases("compose config (GPU and test overrides)"):
            write_config(compose)
        if args.cold:
            for image in (IMAGE, base):
                if succeeds(["docker", "image", "inspect", image]):
                    sh(["docker", "rmi", image], 120)
        with phases(f"base image {base}"):
            if succeeds(["docker", "image", "inspect", base]):
                print("   there already (cached)")
            else:
                engine.ensure(["debootstrap"])
                build_base_image(base)
        with phases(f"image {IMAGE}"):
            build_image(base, args.cold)
        run_stack(compose, phases)
    except (Failure, AssertionError) as error:
        print(f"\nFAILED: {error}", file=sys.stderr)
        if compose is not None:
            print(compose.diagnose(), file=sys.stderr)
        code = 1
    finally:
        with phases("clean up"):
            if compose is not None:
                try:
                    compose("down", "-v", "--remove-orphans", timeout_s=300)
                    if compose.leftovers():
                        raise Failure(f"left after down -v: {compose.leftovers()}")
                except Failure as error:
                    print(f"\nFAILED to clean up: {error}", file=sys.stderr)
                    code = 1
            engine.stop()
    print(phases.summary())
    print("make test-compose: " + ("passed" if code == 0 else "FAILED"))
    return code


if __name__ == "__main__":
    sys.exit(main())
