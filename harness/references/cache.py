"""Reference paths computed once per world: a process memo shared by every ``References`` of a
world, kept on disk between commands.

A reference (paper, Sec. 3.2) is a pure function of the world's files, the episode's scan,
ground-truth path, protocol and original object, and the code that computes it. So the memo is
keyed by the world's content version (``World.version``), a hash of that code's source files
(``harness/references/paths.py``, ``episodes.py`` and the world loaders: a change to any of
them starts a new memo) and each episode's inputs; ``harness.references.paths`` itself is
untouched. ``tables`` scoring four runs of one world computes each episode's reference once
instead of four times, and a replay reads them from ``<cache root>/memo/references-<version>-<code>.json`` (canonical JSON,
written atomically at exit) instead of recomputing. Floats go through JSON's shortest
round-trip form, so a reference read back is equal, bit for bit, to the one computed.
"""

from __future__ import annotations

import atexit
import hashlib
import os
from collections.abc import Callable
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path
from typing import Any

from harness.core.canonical import canonical_json
from harness.core.memo import memo_path, read_memo, write_memo
from harness.core.paths import CACHE_DIR_ENV
from harness.references.paths import Reference
from harness.world.types import Episode

#: The code a reference depends on, besides the world's files.
_SOURCES = ("references/paths.py", "references/episodes.py", "world/world.py", "world/mp3d.py",
            "world/reverie.py", "world/rooms.py", "world/types.py", "world/geometry.py")


@lru_cache(maxsize=1)
def code_hash() -> str:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parents[1]  # harness/
    for name in _SOURCES:
        h.update(name.encode() + b"\0" + (here / name).read_bytes() + b"\0")
    return h.hexdigest()[:12]


def episode_key(episode: Episode) -> str:
    """What a reference depends on of the episode (instr_id included: it names the entry)."""
    return canonical_json([episode.instr_id, episode.scan, list(episode.gt_path),
                           str(episode.protocol), episode.obj_id])


class _WorldMemo:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.loaded: dict[str, Any] = read_memo(path)
        self.entries: dict[str, Reference | str] = {}
        self.dirty = False

    def get(self, key: str) -> Reference | str | None:
        hit = self.entries.get(key)
        if hit is None and key in self.loaded:
            hit = _decode(self.loaded[key])
            if hit is not None:
                self.entries[key] = hit
        return hit

    def put(self, key: str, value: Reference | str) -> None:
        self.entries[key] = value
        self.dirty = True

    def flush(self) -> None:
        if not self.dirty:
            return
        # merge with what another process wrote meanwhile (same keys give the same values)
        merged = {**read_memo(self.path), **self.loaded,
                  **{k: _encode(v) for k, v in self.entries.items()}}
        write_memo(self.path, merged)
        self.loaded = merged
        self.dirty = False


def _encode(v: Reference | str) -> Any:
    if isinstance(v, str):
        return {"error": v}
    d = asdict(v)
    return {k: list(x) if isinstance(x, tuple) else x for k, x in d.items()}


def _decode(d: Any) -> Reference | str | None:
    """The stored entry, or None when it is not one this code wrote (then recomputed)."""
    if not isinstance(d, dict):
        return None
    if set(d) == {"error"} and isinstance(d["error"], str):
        return d["error"]
    try:
        return Reference(protocol=d["protocol"], reach_path=tuple(d["reach_path"]),
                         reach_length=float(d["reach_length"]),
                         explore_path=tuple(d["explore_path"]),
                         explore_length=float(d["explore_length"]),
                         coverage=float(d["coverage"]), candidates=tuple(d["candidates"]))
    except (KeyError, TypeError, ValueError):
        return None


_MEMOS: dict[str, _WorldMemo] = {}


def _memo(version: str) -> _WorldMemo:
    # keyed without building the path (pathlib per lookup cost more than the lookup)
    key = f"{version}\0{os.environ.get(CACHE_DIR_ENV, '')}"
    m = _MEMOS.get(key)
    if m is None:
        m = _MEMOS[key] = _WorldMemo(memo_path(f"references-{version}-{code_hash()}"))
    return m


def cached_reference(world: Any, episode: Episode,
                     compute: Callable[[], Reference | str]) -> Reference | str:
    """The episode's reference (or why it has none) from the memo, else ``compute()``'s."""
    version = getattr(world, "version", None)
    if not isinstance(version, str):  # not a World (a test's stand-in): nothing to key on
        return compute()
    memo = _memo(version)
    key = episode_key(episode)
    hit = memo.get(key)
    if hit is None:
        hit = compute()
        memo.put(key, hit)
    return hit


def flush() -> None:
    """Write every memo with new entries (also done at exit)."""
    for m in _MEMOS.values():
        m.flush()


def clear_process_memo() -> None:
    """Forget what this process holds (tests; the files stay)."""
    flush()
    _MEMOS.clear()


atexit.register(flush)
