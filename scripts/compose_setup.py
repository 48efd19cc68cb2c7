"""`make test-compose`'s setup: a Docker engine, the debootstrap base image, the hdqn image.

Starts the Docker engine if none answers (installing Debian's docker.io, docker-compose and
debootstrap where missing, as root) with no bridge and no iptables rules, so that every
container shares the host's network and no traffic leaves loopback. Builds a Debian bookworm
base image by debootstrap once (the host's CA bundle in it: pip reaches its index only through
that), then the hdqn image from it with torch's wheel from $PIP_FIND_LINKS when one lies there.
The checks that run on them are in scripts/compose_checks.py.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

from scripts.host_commands import LOG_DIR, REPO, Failure, poll, sh, succeeds

IMAGE = "hdqn:compose-test"
BASE_IMAGE = "hdqn-base:bookworm"  # debootstrap's Debian bookworm: its python3 is 3.11
SUITE = "bookworm"
DEFAULT_MIRROR = "http://deb.debian.org/debian"
CA_BUNDLE = "/etc/ssl/certs/ca-certificates.crt"
PATH_ENV = "PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
PACKAGES = {"docker": "docker.io", "dockerd": "docker.io", "docker-compose": "docker-compose",
            "debootstrap": "debootstrap"}


# --- the engine ------------------------------------------------------------------------------


class Engine:
    """The Docker engine: the one that answers, or one this script starts and later stops."""

    def __init__(self) -> None:
        self.process: subprocess.Popen | None = None

    def ensure(self, need: list[str]) -> None:
        """The Debian packages of the programs in `need` installed where missing (as root)."""
        missing = sorted({PACKAGES[name] for name in need if shutil.which(name) is None})
        if missing:
            if os.geteuid() != 0:
                raise Failure(f"missing {', '.join(missing)}; install them (apt-get install "
                              f"{' '.join(missing)}) or run this as root")
            print(f"   apt-get install {' '.join(missing)}", flush=True)
            env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
            sh(["apt-get", "update", "-q"], 300, env)
            sh(["apt-get", "install", "-y", "-q", *missing], 900, env)

    def ensure_clients(self, compose: str | None) -> None:
        """docker and dockerd unless an engine answers; docker-compose unless a compose command
        was chosen or `docker compose` (v2) is there."""
        need = [] if succeeds(["docker", "info"]) else ["docker", "dockerd"]
        need += [] if compose or succeeds(["docker", "compose", "version"]) else [
            "docker-compose"]
        self.ensure(need)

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
        """Stops the engine this script started (one that answered already is left running)."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            print(f"   dockerd (pid {self.process.pid}) did not stop in 60 s: killing it")
            self.process.kill()
            self.process.wait(timeout=30)


def compose_command(chosen: str | None) -> list[str]:
    """The compose command: the one chosen, else `docker compose` (v2), else docker-compose."""
    if chosen:
        return shlex.split(chosen)
    if succeeds(["docker", "compose", "version"]):
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise Failure("neither `docker compose` (v2) nor docker-compose (v1) is installed")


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


def remove_images(*names: str) -> None:
    """For a cold build: the images that exist of these, removed."""
    for name in names:
        if succeeds(["docker", "image", "inspect", name]):
            sh(["docker", "rmi", name], 120)


def ensure_base_image(engine: Engine, name: str) -> None:
    """The base image, built by debootstrap unless the engine has it already."""
    if succeeds(["docker", "image", "inspect", name]):
        print("   there already (cached)")
        return
    engine.ensure(["debootstrap"])
    build_base_image(name)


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
    """IMAGE from the Dockerfile on `base` (every layer again when cold)."""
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
