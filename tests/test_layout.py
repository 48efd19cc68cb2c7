"""The layout keeps its promises: concerns apart, no import cycles, Zenoh only where it talks."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"common": "hdqn.common", "actors": "hdqn.actors", "learner": "hdqn.learner",
            "replay_server": "hdqn.replay_server"}
SHELLS = {"hdqn.actors.actor", "hdqn.learner.process", "hdqn.learner.fetcher",
          "hdqn.replay_server.server"}
ZENOH_FREE = ("hdqn.common.agents", "hdqn.common.algo", "hdqn.common.model",
              "hdqn.common.domains", "hdqn.learner.dqn", "hdqn.learner.core",
              "hdqn.replay_server.d1", "hdqn.replay_server.d2",
              "hdqn.replay_server.service", "hdqn.actors.outbox", "hdqn.actors.follower")


def modules() -> dict[str, ast.Module]:
    found = {}
    for folder, package in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = path.with_suffix("").relative_to(ROOT / folder).parts
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            name = ".".join((package, *parts))
            found[name] = ast.parse(path.read_text())
    return found


def imports(tree: ast.Module) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return names


def test_common_holds_sub_packages_and_at_most_four_modules():
    top = sorted(p.name for p in (ROOT / "common").glob("*.py") if p.name != "__init__.py")
    assert len(top) <= 4, top
    assert {"algo", "model", "transport", "domains", "mdp", "commands"} <= {
        p.name for p in (ROOT / "common").iterdir() if (p / "__init__.py").is_file()}


def test_zenoh_is_imported_only_by_the_transport_and_the_process_shells():
    everything = modules()
    talking = {name for name, tree in everything.items()
               if any(n == "zenoh" or n.startswith("zenoh.") for n in imports(tree))}
    assert talking <= SHELLS | {"hdqn.common.transport.session"}, talking
    graph = {name: {n for n in imports(tree) if n in everything}
             for name, tree in everything.items()}

    def reach(name: str, seen: set[str]) -> set[str]:
        for dep in graph[name] - seen:
            seen.add(dep)
            reach(dep, seen)
        return seen

    for name in everything:
        if name.startswith(ZENOH_FREE):
            assert not reach(name, set()) & talking, f"{name} reaches Zenoh"


def test_no_import_cycles_and_no_process_package_imports_another():
    everything = modules()
    graph = {name: {n for n in imports(tree) if n in everything and n != name}
             for name, tree in everything.items()}
    processes = ("hdqn.actors", "hdqn.learner", "hdqn.replay_server")
    for name, deps in graph.items():
        own = next((p for p in processes if name.startswith(p)), None)
        for dep in deps:
            other = next((p for p in processes if dep.startswith(p)), None)
            assert not (own and other and own != other), f"{name} imports {dep}"
    state: dict[str, int] = {}

    def visit(name: str, path: list[str]) -> None:
        state[name] = 1
        for dep in graph[name]:
            assert state.get(dep) != 1, "import cycle: " + " -> ".join([*path, name, dep])
            if dep not in state:
                visit(dep, [*path, name])
        state[name] = 2

    for name in graph:
        if name not in state:
            visit(name, [])


def test_every_sub_package_is_in_the_distribution():
    """A package missing from pyproject's list imports in an editable install and not in the
    image (hdqn.common.agents was, once)."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"])
    found = {".".join((package, *init.parent.relative_to(ROOT / folder).parts))
             for folder, package in PACKAGES.items() for init in (ROOT / folder).rglob(
                 "__init__.py")}
    assert found <= listed, sorted(found - listed)


def test_nothing_outside_the_tests_imports_them():
    """The benches, the scripts and the package run without tests/ (what they share with the
    tests lives in hdqn.common.harness)."""
    folders = ("bench", "scripts", *PACKAGES)
    offenders = sorted(
        f"{path.relative_to(ROOT)}: {name}" for folder in folders
        for path in (ROOT / folder).rglob("*.py")
        for name in imports(ast.parse(path.read_text()))
        if name == "tests" or name.startswith("tests."))
    assert not offenders, offenders
