"""Snapshots of the replay tables on disk, written atomically and read without pickle.

A snapshot is one uncompressed .npz: every array of every table's state dict, plus a JSON
manifest (scalars, which arrays belong to which table, and the caller's `extra`). It is written
with `atomic_write`, so a crash leaves either the old snapshot or the new one, never a torn
file. Zip's CRC-32 of every member catches corruption on reading.

The snapshot before the newest is kept beside it (`snapshot.prev.npz` next to `snapshot.npz`):
the new one is written and fsynced under a staging name first, and only then does the newest
become the previous one (a hard link, so that there is a newest file at every moment) and the
new one the newest. A full disk fails the staging write and leaves both files as they were; a
newest file damaged afterwards (a bad disk, a truncating copy) falls back to the previous one.
The disk needs room for three snapshots while one is written.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from hdqn.common.runtime import TEMPORARY_SUFFIX, atomic_write
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table

FORMAT = "hdqn-replay-snapshot"
VERSION = 2
_MANIFEST = "manifest"
_TABLE_KINDS: dict[str, type[D1Table] | type[D2Table]] = {"d1": D1Table, "d2": D2Table}


def previous_path(path: Path) -> Path:
    """Where the snapshot before the newest at `path` is kept (snapshot.prev.npz)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_snapshot(path: Path, tables: dict[str, D1Table | D2Table], extra: dict) -> None:
    """Write `tables` and the JSON-able `extra` to `path`; what was there becomes the
    previous snapshot (`previous_path`) once the new one is on disk.

    The tables must not change until this returns (their big arrays are saved as views).
    """
    path = Path(path)
    manifest: dict[str, Any] = {"format": FORMAT, "version": VERSION, "extra": extra,
                                "tables": {}}
    arrays: dict[str, np.ndarray] = {}
    for name, table in tables.items():
        if not isinstance(name, str) or not name or "/" in name or name == _MANIFEST:
            raise ValueError(f"snapshot: bad table name {name!r}")
        state = table.state_dict()
        manifest["tables"][name] = {
            "scalars": {k: v for k, v in state.items() if not isinstance(v, np.ndarray)},
            "arrays": [k for k, v in state.items() if isinstance(v, np.ndarray)],
        }
        arrays.update({f"{name}/{k}": v for k, v in state.items() if isinstance(v, np.ndarray)})
    try:
        text = json.dumps(manifest, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ValueError(f"snapshot: extra must be plain JSON data: {error}") from None
    arrays[_MANIFEST] = np.frombuffer(text.encode(), np.uint8)
    staged = path.with_name(f"{path.stem}.new{path.suffix}")
    with atomic_write(staged) as handle:  # fsynced: only then is anything rotated
        np.savez(handle, **arrays)
    if path.is_file():
        linked = path.with_name(f".{previous_path(path).name}.{os.getpid()}{TEMPORARY_SUFFIX}")
        linked.unlink(missing_ok=True)
        os.link(path, linked)
        os.replace(linked, previous_path(path))
    os.replace(staged, path)
    _sync_directory(path.parent)


def _sync_directory(folder: Path) -> None:
    """Make the renames in folder durable."""
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def load_newest_sound(path: Path) -> tuple[Path, dict[str, D1Table | D2Table], dict,
                                           list[tuple[Path, str]]]:
    """The snapshot at `path`, or the previous one where that is missing or damaged: the file
    used, its tables and `extra`, and the files passed over with why.

    FileNotFoundError when there is neither (a first start); ValueError when every one there
    is damaged.
    """
    path = Path(path)
    passed: list[tuple[Path, str]] = []
    for candidate in (path, previous_path(path)):
        if not candidate.is_file():
            passed.append((candidate, f"no snapshot at {candidate}"))
            continue
        try:
            return (candidate, *load_snapshot(candidate), passed)
        except ValueError as error:
            passed.append((candidate, str(error)))
    if all(not candidate.is_file() for candidate, _ in passed):
        raise FileNotFoundError(f"no snapshot at {path}")
    raise ValueError("; ".join(why for _, why in passed))


def load_snapshot(path: Path) -> tuple[dict[str, D1Table | D2Table], dict]:
    """The tables and `extra` saved at `path`; ValueError when the file is not a sound snapshot.

    A missing file raises FileNotFoundError, so a first start can tell "none yet" apart.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no snapshot at {path}")
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise ValueError("not an .npz archive")
        with archive:
            return _restore(archive)
    except (OSError, EOFError, zipfile.BadZipFile, KeyError, TypeError, AttributeError,
            UnicodeDecodeError, ValueError) as error:
        raise ValueError(f"snapshot {path} cannot be restored: {error}") from None


def _restore(archive: np.lib.npyio.NpzFile) -> tuple[dict[str, D1Table | D2Table], dict]:
    if _MANIFEST not in archive.files:
        raise ValueError("it has no manifest")
    manifest = json.loads(archive[_MANIFEST].tobytes().decode())
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT \
            or manifest.get("version") != VERSION:
        raise ValueError(f"expected format {FORMAT} version {VERSION}")
    tables: dict[str, D1Table | D2Table] = {}
    for name, entry in manifest["tables"].items():
        state: dict[str, Any] = dict(entry["scalars"])
        for key in entry["arrays"]:
            state[key] = archive[f"{name}/{key}"]
        kind = state.get("kind")
        if kind not in _TABLE_KINDS:
            raise ValueError(f"table {name!r} has unknown kind {kind!r}")
        try:
            tables[name] = _TABLE_KINDS[kind].from_state_dict(state)
        except ValueError as error:
            raise ValueError(f"table {name!r}: {error}") from None
    extra = manifest["extra"]
    if not isinstance(extra, dict):
        raise ValueError("extra must be a map")
    return tables, extra
