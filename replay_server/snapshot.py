"""Snapshots of the replay tables on disk, written atomically and read without pickle.

A snapshot is one uncompressed .npz: every array of every table's state dict, plus a JSON
manifest (scalars, which arrays belong to which table, and the caller's `extra`). It is written
with `atomic_write`, so a crash leaves either the old snapshot or the new one, never a torn
file. Zip's CRC-32 of every member catches corruption on reading.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from hdqn.common.runtime import atomic_write
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table

FORMAT = "hdqn-replay-snapshot"
VERSION = 2
_MANIFEST = "manifest"
_TABLE_KINDS: dict[str, type[D1Table] | type[D2Table]] = {"d1": D1Table, "d2": D2Table}


def save_snapshot(path: Path, tables: dict[str, D1Table | D2Table], extra: dict) -> None:
    """Write `tables` and the JSON-able `extra` to `path`, replacing it atomically.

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
    with atomic_write(path) as handle:
        np.savez(handle, **arrays)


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
