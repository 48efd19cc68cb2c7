"""Learner checkpoints: everything needed to resume, written atomically, read without pickle.

The learner writes them and `hdqn eval` reads them. A checkpoint holds each network's learner
state (online and target networks, optimiser, update count) by network name ("controller" and
"meta", or "q" for flat DQN), the counters (env steps, parameter version, ...), the exploration
schedule, the config as a plain dict and the goal names. It is one `torch.save` file written
with `atomic_write`, so a crash leaves the old or the new checkpoint, never half of one; the
newest `keep` are kept, so that a damaged newest one (a bad disk, a truncating copy) falls back
to the one before it (`load_newest_sound`).

Files are read with `torch.load(weights_only=True)`, which refuses anything but tensors and
plain containers, and carry a SHA-256 digest of their contents, because a torch file with a
flipped byte in a tensor otherwise loads without complaint.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from hdqn.common.failures import CheckpointUnusable
from hdqn.common.model.networks import misfit
from hdqn.common.runtime import atomic_write, remove_partial_writes

FORMAT = "hdqn-learner-checkpoint"
SCHEMA_VERSION = 2
_FILE = re.compile(r"^checkpoint-(\d{8,})\.pt$")
_LEARNER_KEYS = ("online", "target", "optimizer_name", "optimizer", "updates")


class CheckpointError(CheckpointUnusable):
    """A checkpoint that cannot be resumed from: unreadable, corrupted, or of another run
    (`hdqn` exits with the code of a CheckpointUnusable)."""


def save_checkpoint(directory: str | Path, *, networks: Mapping[str, Mapping[str, Any]],
                    counters: Mapping[str, int], schedule: Mapping[str, Any],
                    config: Mapping[str, Any], goal_names: Sequence[str],
                    keep: int = 3) -> Path:
    """Write a new checkpoint into directory and return its path; older ones beyond keep go.

    networks maps each network's name to its `UpdateStep.state_dict()`; counters are
    non-negative integers; schedule and config hold plain values (numbers, strings, booleans,
    lists, dicts).
    """
    if keep < 1:
        raise ValueError(f"keep must be at least 1, got {keep}")
    if not networks:
        raise ValueError("save_checkpoint: no networks to save")
    for name, state in networks.items():
        _check_learner_state(state, name, "save_checkpoint")
    payload = {
        "format": FORMAT, "schema": SCHEMA_VERSION,
        "networks": {str(name): _detached_copy(state) for name, state in networks.items()},
        "counters": _counters(counters, "save_checkpoint"),
        "schedule": _plain(schedule, "schedule"), "config": _plain(config, "config"),
        "goal_names": [str(name) for name in goal_names],
    }
    payload["digest"] = _digest(payload)
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    remove_partial_writes(folder)
    existing = _numbered(folder)
    number = existing[-1][0] + 1 if existing else 1
    final = folder / f"checkpoint-{number:08d}.pt"
    with atomic_write(final) as handle:
        torch.save(payload, handle)
    for _, old in _numbered(folder)[:-keep]:
        old.unlink(missing_ok=True)
    return final


def latest_checkpoint(directory: str | Path) -> Path | None:
    """The newest checkpoint in directory, or None when there is none (or no directory)."""
    numbered = _numbered(Path(directory))
    return numbered[-1][1] if numbered else None


def checkpoints_newest_first(directory: str | Path) -> list[Path]:
    """Every checkpoint in directory, the newest first (none: an empty list)."""
    return [path for _, path in reversed(_numbered(Path(directory)))]


def load_newest_sound(directory: str | Path,
                      ) -> tuple[Path, dict[str, Any], list[tuple[Path, str]]] | None:
    """The newest checkpoint of directory that loads, its state, and the newer ones that did
    not with why (damaged: truncated, corrupted, another schema); None when there is none.

    A crash or a bad disk can damage the newest file, and resuming from the one before it
    loses only one checkpoint interval. CheckpointError when every checkpoint is damaged.
    Whether the one found fits the run is still `check_fits`'s to say.
    """
    damaged: list[tuple[Path, str]] = []
    for path in checkpoints_newest_first(directory):
        try:
            return path, load_checkpoint(path), damaged
        except CheckpointError as error:
            damaged.append((path, str(error)))
    if damaged:
        raise CheckpointError("every checkpoint is damaged: " + "; ".join(
            why for _, why in damaged))
    return None


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and check a checkpoint; tensors come back on the CPU.

    Returns the dict that was saved: networks, counters, schedule, config, goal_names.
    Raises CheckpointError when the file is unreadable or corrupted or has another schema
    version; whether it fits a run is `check_fits`'s to say.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many kinds for a damaged or foreign file
        why = str(error).splitlines()[0]
        if why.startswith("Weights only load failed"):  # its advice would run the file's code
            why = "not a torch file of tensors and plain values"
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated, corrupted, or "
                              f"holding more than tensors and plain values): {why}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an hdqn learner checkpoint")
    if payload.get("schema") != SCHEMA_VERSION:
        raise CheckpointError(f"{path}: checkpoint schema version {payload.get('schema')!r}; "
                              f"this hdqn reads version {SCHEMA_VERSION}")
    stored_digest = payload.pop("digest", None)
    if stored_digest != _digest(payload):
        raise CheckpointError(f"{path}: contents do not match their digest (corrupted file)")
    try:
        networks = payload.get("networks")
        if not isinstance(networks, dict) or not networks:
            raise ValueError(f"{path}: 'networks' is missing")
        for name, state in networks.items():
            _check_learner_state(state, name, str(path))
        _counters(payload.get("counters"), str(path))
        for name in ("schedule", "config"):
            if not isinstance(payload.get(name), dict):
                raise ValueError(f"{path}: {name!r} is missing")
        goals = payload.get("goal_names")
        if not isinstance(goals, list) or not all(isinstance(g, str) for g in goals):
            raise ValueError(f"{path}: 'goal_names' must be a list of names")
    except ValueError as error:
        raise CheckpointError(str(error)) from None
    return payload


def check_fits(state: Mapping[str, Any], path: str | Path, *, goal_names: Sequence[str],
               networks: Mapping[str, torch.nn.Module], optimizer: str | None = None) -> None:
    """The one check that a loaded checkpoint belongs to this run: its goals, its networks by
    name, every network's online and target tensors, and (when resuming training) its
    optimiser; CheckpointError names the first misfit. What passes is loaded without checks."""
    if list(state["goal_names"]) != list(goal_names):
        raise CheckpointError(f"{path}: written for goals {state['goal_names']}, this run has "
                              f"{list(goal_names)}")
    stored = state["networks"]
    if set(stored) != set(networks):
        raise CheckpointError(f"{path}: holds networks {sorted(stored)}, this agent has "
                              f"{sorted(networks)}")
    for name, module in networks.items():
        if optimizer is not None and stored[name]["optimizer_name"] != optimizer:
            raise CheckpointError(f"{path}: the {name} network was trained with optimiser "
                                  f"{stored[name]['optimizer_name']!r}, this run uses "
                                  f"{optimizer!r}")
        for part in ("online", "target"):
            problem = misfit(module, stored[name][part])
            if problem:
                raise CheckpointError(f"{path}: the {name} network's {part} state does not "
                                      f"fit: {problem}")


def _numbered(folder: Path) -> list[tuple[int, Path]]:
    if not folder.is_dir():
        return []
    found = [(int(match.group(1)), entry) for entry in folder.iterdir()
             if (match := _FILE.match(entry.name)) and entry.is_file()]
    return sorted(found)


def _check_learner_state(state: Any, name: str, where: str) -> None:
    if not isinstance(state, Mapping) or any(key not in state for key in _LEARNER_KEYS):
        raise ValueError(f"{where}: {name!r} must be an UpdateStep.state_dict() with "
                         f"{', '.join(_LEARNER_KEYS)}")
    updates = state["updates"]
    if not isinstance(updates, int) or isinstance(updates, bool) or updates < 0:
        raise ValueError(f"{where}: {name!r} has no valid update count: {updates!r}")


def _counters(counters: Any, where: str) -> dict[str, int]:
    if not isinstance(counters, Mapping):
        raise ValueError(f"{where}: 'counters' must be a mapping of names to integers")
    for name, value in counters.items():
        if not isinstance(name, str) or isinstance(value, bool) or not isinstance(value, int) \
                or value < 0:
            raise ValueError(f"{where}: counter {name!r} must be a non-negative integer, "
                             f"got {value!r}")
    return {name: int(value) for name, value in counters.items()}


def _detached_copy(value: Any) -> Any:
    """Tensors copied to the CPU (training may go on); containers rebuilt."""
    if isinstance(value, torch.Tensor):
        return value.detach().to("cpu", copy=True)
    if isinstance(value, Mapping):
        return {key: _detached_copy(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_detached_copy(item) for item in value)
    return value


def _plain(value: Any, where: str) -> Any:
    """Plain Python values only: numpy scalars would make the file unreadable with
    weights_only, so numbers are converted and anything else is refused."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value)
    if hasattr(value, "item") and getattr(value, "shape", None) == ():  # numpy scalar
        return _plain(value.item(), where)
    if isinstance(value, Mapping):
        return {str(key): _plain(item, f"{where}.{key}") for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item, where) for item in value]
    raise ValueError(f"{where}: {type(value).__name__} cannot go into a checkpoint; use plain "
                     f"numbers, strings, booleans, lists and dicts")


def _digest(payload: Any) -> str:
    hasher = hashlib.sha256()
    _feed(hasher, payload)
    return hasher.hexdigest()


def _feed(hasher: Any, value: Any) -> None:
    """Hash value's structure and contents in a canonical order."""
    if isinstance(value, torch.Tensor):
        tensor = value.detach().cpu().contiguous().reshape(-1)
        hasher.update(f"T{tensor.dtype}{tuple(value.shape)}:".encode())
        hasher.update(tensor.view(torch.uint8).numpy())
    elif isinstance(value, Mapping):
        hasher.update(f"D{len(value)}:".encode())
        for key in sorted(value, key=repr):
            hasher.update(f"{key!r}=".encode())
            _feed(hasher, value[key])
    elif isinstance(value, (list, tuple)):
        hasher.update(f"L{len(value)}:".encode())
        for item in value:
            _feed(hasher, item)
    else:
        hasher.update(f"{type(value).__name__}:{value!r};".encode())
