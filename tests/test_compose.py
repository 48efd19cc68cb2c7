"""docker-compose.yml without an engine: its structure, its command lines, and a run made of them.

`make test-compose` (scripts/compose_run.py) builds and runs the files for real where Docker can
run; these tests need no engine. Compose's own reading of the files (`config`) is checked where
docker compose or docker-compose is installed. Otherwise the file is read as compose reads it
(its `${NAME:-default}` variables filled in from the environment given) and every hdqn service's
command is started as a local process with the service's environment: the router replaced by
`hdqn router` on a free loopback port, tcp/router:7447 rewritten to it, and each named volume a
folder of a temporary directory, mounted where the service mounts it.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import re
import signal
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from hdqn.common.cli import SUBCOMMANDS, config_from_args
from hdqn.common.commands.secure import init_directory
from hdqn.common.commands.train import GRACE_S, STOP_ORDER
from hdqn.common.config import load_config, to_dict
from hdqn.common.transport.access import SECURE_ENV, USERS_FILE, config_path
from hdqn.common.transport.keys import Keys, check_key_chunk, host_actor_prefix
from hdqn.common.transport.session import (
    ZenohSettings,
    collect_status,
    open_session,
    zenoh_settings,
)
from tests.conftest import free_port, hdqn_command, wait_until
from tests.test_faults import launcher_commands

REPO = Path(__file__).parents[1]
COMPOSE_TEST = REPO / "tests/compose/docker-compose.test.yml"  # make test-compose's override
ROUTER = "tcp/router:7447"
HDQN_SERVICES = ("replay", "learner", "actor")  # the services that run `hdqn ROLE`
_VARIABLE = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable substitution, for the forms the file uses: ${NAME} and ${NAME:-x}."""
    if isinstance(value, dict):
        return {key: interpolate(item, env) for key, item in value.items()}
    if isinstance(value, list):
        return [interpolate(item, env) for item in value]
    if isinstance(value, str):
        filled = _VARIABLE.sub(lambda m: env.get(m[1]) or m[2] or "", value)
        assert "$" not in filled, f"a variable form this test does not know: {value!r}"
        return filled
    return value


def compose(name: str = "docker-compose.yml", env: dict[str, str] | None = None) -> dict:
    return interpolate(yaml.safe_load((REPO / name).read_text()), env or {})


def parse_hdqn(argv: list[str]) -> argparse.Namespace:
    """The arguments `hdqn ARGV` would run with, parsed by the subcommand's own parser."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--log-level", default="INFO")
    commands = parser.add_subparsers(dest="command", required=True)
    chosen = next(a for a in argv if a in SUBCOMMANDS)
    importlib.import_module(SUBCOMMANDS[chosen][0]).add_arguments(commands.add_parser(chosen))
    return parser.parse_args(argv)


def effective(argv: list[str]) -> tuple[dict, ZenohSettings, dict]:
    """What a command line means: its config, its Zenoh settings but the endpoint, its other
    options; `--run` and `--set run.name=` are the same thing once resolved."""
    args = parse_hdqn(argv)
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    options = {key: value for key, value in vars(args).items()
               if key not in ("connect", "overrides", "run", "id")}
    return (to_dict(config), dataclasses.replace(settings, connect=(), explicit_connect=False),
            options)


def start_order(services: dict) -> list[str]:
    """Services in the order compose starts them (each after what it depends on)."""
    order: list[str] = []
    while len(order) < len(services):
        ready = [name for name, service in services.items() if name not in order
                 and set(service.get("depends_on", {})) <= set(order)]
        assert ready, f"a dependency cycle among {set(services) - set(order)}"
        order.extend(sorted(ready))
    return order


def seconds(duration: str) -> float:
    match = re.fullmatch(r"(\d+)(s|m)", duration)
    assert match, f"a duration this test does not know: {duration!r}"
    return int(match[1]) * (60 if match[2] == "m" else 1)


def test_host_actor_ids_are_valid_keys_and_unique_per_host():
    for hostname in ("3f2a1b4c5d6e", "node-7.cluster.local", "x" * 80, "bad/host name", ""):
        check_key_chunk(f"{host_actor_prefix(hostname)}4194304", "an actor id")
    containers = [f"{index:012x}" for index in range(0, 2**48, 2**44)]
    assert len({host_actor_prefix(name) for name in containers}) == len(containers)


def test_compose_file_structure():
    services = compose()["services"]
    assert set(services) == {"router", *HDQN_SERVICES, "tensorboard"}
    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert router["command"][:2] == ["--listen", "tcp/[::]:7447"]
    assert "--no-multicast-scouting" in router["command"]
    assert router["ports"] == ["7447:7447"]

    images = {services[name]["image"] for name in (*HDQN_SERVICES, "tensorboard")}
    assert len(images) == 1  # one image for every role
    declared = set(compose()["volumes"])
    for name, service in services.items():
        assert service["restart"] == "unless-stopped", name
        assert service["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL"), name
        for volume in service.get("volumes", []):
            assert volume.split(":")[0] in declared, f"{name}: undeclared volume {volume}"
    for name in HDQN_SERVICES:
        service = services[name]
        assert service["build"] == "."
        assert service["depends_on"]["router"] == {"condition": "service_healthy"}
        command = service["command"]
        assert command[2] == name and command[command.index("--connect") + 1] == ROUTER
        run = command[command.index("--run") + 1]
        assert service["healthcheck"]["test"] == [
            "CMD", "hdqn", "health", name, "--connect", ROUTER, "--run", run]
        assert seconds(service["stop_grace_period"]) >= GRACE_S[name]

    # Compose starts in the launcher's order and stops in the reverse, which is STOP_ORDER.
    default = start_order({k: v for k, v in services.items() if "profiles" not in v})
    assert default == ["router", "replay", "learner", "actor"]
    assert default[::-1] == list(STOP_ORDER)
    # Scalable actors: nothing a second replica would collide on.
    actor = services["actor"]
    assert not {"container_name", "ports", "hostname"} & set(actor)
    assert "--id" not in actor["command"]

    run_dir = "/runs/default"
    assert f"run.run_dir={run_dir}" in services["replay"]["command"]
    assert {"runs:/runs", f"replay-snapshots:{run_dir}/replay"} == set(
        services["replay"]["volumes"])
    assert {"runs:/runs", f"checkpoints:{run_dir}/checkpoints"} == set(
        services["learner"]["volumes"])
    tensorboard = services["tensorboard"]
    assert tensorboard["profiles"] == ["tensorboard"]
    assert tensorboard["volumes"] == ["runs:/runs:ro"]
    assert tensorboard["entrypoint"] == ["tensorboard"]


def test_services_run_the_launchers_command_lines():
    services = compose()["services"]
    run, run_dir = "default", "/runs/default"
    local = launcher_commands(7447, run, run_dir, profile="paper")
    for role, ident in (("replay", "0"), ("learner", "0"), ("actor", "actor-0")):
        argv = local[(role, ident)][3:]  # after `python -m hdqn.common.cli`
        ours = services[role]["command"]
        assert ours[:3] == argv[:3]  # --log-level INFO ROLE
        assert parse_hdqn(ours).connect == [ROUTER]
        assert parse_hdqn(argv).connect == ["tcp/127.0.0.1:7447"]
        assert effective(ours) == effective(argv), role

    gpu = compose("docker-compose.gpu.yml")["services"]["learner"]
    assert gpu["command"] == [*services["learner"]["command"], "--device", "cuda"]
    on_gpu = launcher_commands(7447, run, run_dir, profile="paper", options=("--device", "cuda"))
    assert effective(gpu["command"]) == effective(on_gpu[("learner", "0")][3:])
    assert gpu["build"]["args"]["TORCH_INDEX_URL"].rsplit("/", 1)[-1].startswith("cu")
    device, = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and "gpu" in device["capabilities"]


def merged(base: dict, override: dict) -> dict:
    """Services of `docker compose -f base -f override`, as compose merges the keys these files
    use: lists and scalars are replaced, environment is merged, volumes by their target."""
    services = {name: dict(service) for name, service in base["services"].items()}
    for name, changes in override["services"].items():
        service = services[name]
        for key, value in changes.items():
            if key == "environment":
                service[key] = {**service.get(key, {}), **value}
            elif key == "volumes":
                kept = {v.split(":")[1]: v for v in service.get(key, [])}
                service[key] = list({**kept, **{v.split(":")[1]: v for v in value}}.values())
            else:
                service[key] = value
    return services


def test_secure_override_gives_each_service_its_roles_credentials(tmp_path, monkeypatch):
    base, override = compose(), compose("docker-compose.secure.yml")
    assert set(override["services"]) == {"router", *HDQN_SERVICES}
    services = merged(base, override)
    mount = "./secure:/secure:ro"
    target = mount.split(":")[1]

    router = services["router"]
    assert mount in router["volumes"] and router["image"] == base["services"]["router"]["image"]
    command = router["command"]
    assert command[command.index("-c") + 1] == f"{target}/{config_path('.', 'router').name}"
    assert command[command.index("--cfg") + 1] == (
        f'transport/auth/usrpwd/dictionary_file:"{target}/{USERS_FILE}"')
    assert command[command.index("--listen") + 1] == "tcp/[::]:7447"
    assert "--no-multicast-scouting" in command

    # Each hdqn service finds its role's file through the environment, health checks too.
    directory = tmp_path / "secure"
    init_directory(directory, "default")
    for name in HDQN_SERVICES:
        service = services[name]
        assert service["command"] == base["services"][name]["command"]
        assert mount in service["volumes"]
        assert set(base["services"][name].get("volumes", [])) <= set(service["volumes"])
        assert service["environment"][SECURE_ENV] == target
        assert service["environment"]["PYTHONUNBUFFERED"] == "1"
        monkeypatch.setenv(SECURE_ENV, str(directory))
        for argv, role in ((service["command"], name), (service["healthcheck"]["test"][2:],
                                                        "status")):
            args = parse_hdqn(argv)
            settings = zenoh_settings(args, config_from_args(args))
            assert settings.config_file == str(directory / f"{role}.json5"), (name, argv)
    assert compose("docker-compose.secure.yml", {"HDQN_SECURE_DIR": "/etc/hdqn"})[
        "services"]["actor"]["volumes"] == ["/etc/hdqn:/secure:ro"]


def test_dockerfile_installs_the_cpu_torch_then_the_package_for_every_role():
    text = (REPO / "Dockerfile").read_text()
    lines = [line.strip() for line in text.splitlines() if line and not line.startswith("#")]
    assert lines[0] == "ARG BASE_IMAGE=python:3.11-slim"  # the default base, for users
    stages = [i for i, line in enumerate(lines) if line.startswith("FROM ")]
    assert [lines[i] for i in stages] == ["FROM ${BASE_IMAGE} AS base", "FROM base AS build",
                                          "FROM base"]
    build, final = lines[stages[1]:stages[2]], lines[stages[2]:]
    assert "ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu" in build
    assert "ARG TORCH_VERSION=2.13.0" in build
    torch_at = next(i for i, line in enumerate(build) if 'torch==${TORCH_VERSION}' in line)
    package_at = next(i for i, line in enumerate(build) if "pip install ." in line)
    assert torch_at < package_at
    # Offline, torch's wheel alone comes from TORCH_FIND_LINKS (never an index's build).
    offline = " ".join(build[torch_at - 2:torch_at + 1])
    assert '--no-index --find-links "${TORCH_FIND_LINKS}" --no-deps' in offline
    # Only the environment reaches the image: not the wheels, not pip's build settings.
    assert [line for line in final if line.startswith("COPY")] == [
        "COPY --from=build /opt/hdqn /opt/hdqn"]
    assert not any(line.startswith("ENV PIP_CERT") or "PIP_INDEX_URL=" in line
                   for line in lines if line.startswith("ENV"))
    assert {"ARG PIP_CERT", "ARG PIP_INDEX_URL"} <= set(build)
    assert 'ENTRYPOINT ["hdqn"]' in final

    # Every package folder is copied, and the build context lets exactly that through.
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    folders = set(pyproject["tool"]["setuptools"]["package-dir"].values())
    copied = {line.split()[1].rstrip("/") for line in build if line.startswith("COPY ")}
    assert folders | {"wheels"} <= copied
    ignore = [line for line in (REPO / ".dockerignore").read_text().splitlines()
              if line and not line.startswith("#")]
    assert ignore[0] == "*"
    allowed = {line[1:].rstrip("/") for line in ignore if line.startswith("!")}
    assert copied - {"pyproject.toml", "README.md"} <= allowed
    assert {"pyproject.toml", "README.md"} <= allowed
    assert (REPO / "wheels" / "README.md").is_file()  # COPY wheels/ needs the folder


def test_connect_variable_reaches_every_service_and_health_check():
    endpoint = "tcp/127.0.0.1:17447"
    for name in ("docker-compose.yml", "docker-compose.gpu.yml"):
        default = yaml.safe_dump(compose(name))
        text = yaml.safe_dump(compose(name, env={"HDQN_CONNECT": endpoint}))
        assert text == default.replace(ROUTER, endpoint), name
        assert ROUTER not in text
    services = compose(env={"HDQN_CONNECT": endpoint})["services"]
    for name in HDQN_SERVICES:
        for argv in (services[name]["command"], services[name]["healthcheck"]["test"]):
            assert argv[argv.index("--connect") + 1] == endpoint, name


def test_test_override_swaps_only_the_router_the_network_and_the_actor_pids():
    override = yaml.safe_load(COMPOSE_TEST.read_text())
    assert set(override) == {"services"}
    services = override["services"]
    assert {name: set(service) for name, service in services.items()} == {
        "router": {"image", "command", "network_mode", "healthcheck"},
        "replay": {"network_mode"}, "learner": {"network_mode"},
        "actor": {"network_mode", "pid"}, "tensorboard": {"network_mode"}}
    assert all(service["network_mode"] == "host" for service in services.values())
    assert services["actor"]["pid"] == "host"  # ids actor-<hostname>-<pid> unique on one host
    port = "17447"
    router = interpolate(services["router"], {"HDQN_ROUTER_PORT": port,
                                              "HDQN_IMAGE": "hdqn:x"})
    assert router["image"] == "hdqn:x"
    assert compose()["services"]["replay"]["image"] == "hdqn:latest"  # HDQN_IMAGE's default
    args = parse_hdqn(router["command"])
    assert args.command == "router" and args.listen == [f"tcp/127.0.0.1:{port}"]
    assert router["healthcheck"]["test"][-1] == port


def compose_cli() -> list[str] | None:
    """docker compose (v2) or docker-compose (v1), whichever is installed; None if neither."""
    for argv in (["docker", "compose"], ["docker-compose"]):
        try:
            if subprocess.run([*argv, "version"], capture_output=True,
                              timeout=30).returncode == 0:
                return argv
        except (OSError, subprocess.TimeoutExpired):
            continue
    return None


def compose_config(*files: str, env: dict[str, str] | None = None) -> dict:
    """The configuration compose itself makes of these files (no engine needed)."""
    cli = compose_cli()
    if cli is None:
        pytest.skip("neither docker compose nor docker-compose is installed")
    argv = [*cli, *(arg for name in files for arg in ("-f", str(REPO / name))), "config"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=REPO,
                          env=dict(os.environ, **(env or {})))
    assert done.returncode == 0, done.stderr
    return yaml.safe_load(done.stdout)


def test_compose_reads_the_gpu_override_as_the_learner_on_cuda():
    services = compose_config("docker-compose.yml", "docker-compose.gpu.yml")["services"]
    assert services["learner"]["command"] == [
        *compose()["services"]["learner"]["command"], "--device", "cuda"]
    device, = services["learner"]["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and device["capabilities"] == ["gpu"]
    assert services["learner"]["image"] == "hdqn:cuda"
    assert services["actor"]["image"] == "hdqn:latest"


def test_compose_reads_the_test_override_as_a_run_on_the_hosts_network():
    env = {"HDQN_ROUTER_PORT": "17447", "HDQN_CONNECT": "tcp/127.0.0.1:17447",
           "HDQN_PROFILE": "test"}
    services = compose_config("docker-compose.yml", str(COMPOSE_TEST), env=env)["services"]
    expected = compose(env=env)["services"]
    assert all(service["network_mode"] == "host" for service in services.values())  # no bridge
    for name in HDQN_SERVICES:
        assert services[name]["command"] == expected[name]["command"], name
        assert services[name]["healthcheck"]["test"] == expected[name]["healthcheck"]["test"]
    assert services["router"]["command"] == ["router", "--listen", "tcp/127.0.0.1:17447"]
    assert services["actor"]["pid"] == "host"


def _mount(volumes: Path, root: Path, mount: str) -> None:
    """A named volume as a folder, linked where the container would see it (under root)."""
    name, target = mount.split(":")[:2]
    (volumes / name).mkdir(parents=True, exist_ok=True)
    where = root / target.lstrip("/")
    if not where.is_symlink():
        where.parent.mkdir(parents=True, exist_ok=True)
        where.symlink_to(volumes / name, target_is_directory=True)


@pytest.mark.slow
def test_compose_services_started_as_local_processes_form_a_working_run(tmp_path, processes):
    run, port = "composed", free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    services = compose(env={"HDQN_PROFILE": "test", "HDQN_RUN": run})["services"]
    volumes, root = tmp_path / "volumes", tmp_path / "root"
    mounts = sorted({m for name in HDQN_SERVICES for m in services[name].get("volumes", [])},
                    key=lambda m: m.split(":")[1].count("/"))
    for mount in mounts:
        _mount(volumes, root, mount)
    targets = [m.split(":")[1] for m in mounts]

    def localise(arg: str) -> str:
        arg = arg.replace(ROUTER, endpoint)
        return re.sub(r"(^|=)(/\S*)", lambda m: m[1] + (
            str(root / m[2].lstrip("/")) if any(m[2] == t or m[2].startswith(t + "/")
                                                 for t in targets) else m[2]), arg)

    def start(name: str, replica: int = 0) -> subprocess.Popen:
        service = services[name]
        env = dict(service.get("environment", {}))
        assert env.pop("PYTHONUNBUFFERED", "1") == "1"  # `processes` sets that one itself
        return processes.start(hdqn_command(*map(localise, service["command"])),
                               log_path=tmp_path / f"{name}-{replica}.log", env=env)

    processes.start(hdqn_command("router", "--listen", endpoint), log_path=tmp_path / "router.log")
    started = {name: [start(name)] for name in ("replay", "learner")}
    started["actor"] = [start("actor", replica) for replica in range(2)]  # --scale actor=2

    config = load_config(None, [], "test")
    prefix = host_actor_prefix()
    settings = ZenohSettings(run=run, connect=(endpoint,), connect_timeout_s=30)
    with open_session(settings) as session:
        def working() -> dict | None:
            status = collect_status(session, Keys(run), timeout_s=1.0)
            learner, replay = status.get("learner/0", {}), status.get("replay/0", {})
            actors = replay.get("actors", {})
            ok = (learner.get("controller_updates", 0) > 0 and learner.get("meta_updates", 0) > 0
                  and replay.get("d1", {}).get("size", 0) >= config.replay.d1_min_size
                  and len(actors) == 2 and all(steps > 0 for steps in actors.values()))
            return status if ok else None

        status = wait_until(working, 150, "learner updates on two actor replicas' data", 1.0)
    assert all(ident.startswith(prefix) for ident in status["replay/0"]["actors"])

    for name in HDQN_SERVICES:  # each healthcheck, run beside its service
        check = subprocess.run(hdqn_command(*map(localise, services[name]["healthcheck"]["test"]
                                                [2:])), capture_output=True, text=True,
                               timeout=60, env=dict(os.environ, **services[name]["environment"]))
        assert check.returncode == 0, f"{name}: {check.stderr}"

    for role in STOP_ORDER[:-1]:  # `docker compose stop`: dependents first, SIGTERM, grace
        for process in started[role]:
            process.send_signal(signal.SIGTERM)
        for process in started[role]:
            assert process.wait(timeout=seconds(services[role]["stop_grace_period"])) == 0, role
    assert list((volumes / "checkpoints").glob("*.pt"))
    assert (volumes / "replay-snapshots" / "snapshot.npz").is_file()
    assert (volumes / "runs" / run / "metrics" / "scalars.csv").is_file()
