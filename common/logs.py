"""One log line per event, tagged with the process's role and id."""

from __future__ import annotations

import logging


def process_logger(role: str, ident: str) -> logging.LoggerAdapter:
    """A logger whose every line starts with `[role/id]`."""

    class _Tagged(logging.LoggerAdapter):
        def process(self, msg, kwargs):
            return f"[{role}/{ident}] {msg}", kwargs

    return _Tagged(logging.getLogger(f"hdqn.{role}"), {})
