"""Ids read from files (scans, viewpoints, instruction ids, splits, run ids) as path parts.

A scan id is a folder name in the perception cache and part of a file name in the world; a
split names a file; a run id names a folder. An id from a damaged or hostile file (``../../x``,
``a/b``, ``.hidden``) must never become a path outside the root it belongs to, so every path
built from one goes through ``component`` (the id must be one plain path component) and, where
a root is known, ``inside`` (the built path must stay below it).
"""

from __future__ import annotations

import os
from pathlib import Path

from harness.core.errors import HarnessError


class UnsafeIdError(HarnessError):
    """An id from a file or an option cannot be used as a file or folder name."""


def unsafe_reason(value: object) -> str | None:
    """Why ``value`` cannot be one plain path component, or None when it can."""
    if not isinstance(value, str) or value == "":
        return "is empty or not text"
    if value in (".", ".."):
        return "is a relative folder name"
    if "/" in value or "\\" in value:
        return "holds a path separator"
    if value.startswith("."):
        return "starts with a dot (hidden and temporary names are the harness's own)"
    if any(ord(c) < 32 or c == "\x7f" for c in value):
        return "holds a control character"
    return None


def component(value: str, what: str, where: object | None = None) -> str:
    """``value`` itself when it is one plain path component, else UnsafeIdError naming
    ``what`` (e.g. "scan id") and ``where`` it came from (a file)."""
    why = unsafe_reason(value)
    if why is not None:
        prefix = f"{where}: " if where is not None else ""
        raise UnsafeIdError(f"{prefix}{what} {value!r} {why}; it cannot name a file")
    return value


def inside(root: Path | str, path: Path | str, what: str = "path") -> Path:
    """``path`` when it lies below ``root`` (lexically, after making both absolute), else
    UnsafeIdError."""
    r = os.path.normpath(os.path.abspath(root))
    p = os.path.normpath(os.path.abspath(path))
    if os.path.commonpath([r, p]) != r:
        raise UnsafeIdError(f"{path}: {what} leads outside {root}")
    return Path(path)
