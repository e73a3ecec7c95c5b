"""Small on-disk memos under the cache root, written atomically as canonical JSON.

Owns two things: the JSON files of ``<cache root>/memo/`` (read tolerantly: a damaged or
foreign memo is ignored and rewritten, never trusted) and ``file_digests``, the sha256 of
files remembered by each file's (size, mtime_ns, inode): what ``World.version`` hashes on every
command (~80 MB for the real data) is read again only when a file changed. A memo is a
shortcut, never a source of truth: what is in it is what a fresh computation gives.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from harness.core import inputs
from harness.core.canonical import canonical_json
from harness.core.errors import InputError
from harness.core.paths import cache_root
from harness.core.tempfiles import clean_stale, temp_path

MEMO_DIR = "memo"
FORMAT = 1


def clear_memos(cache_dir: str | Path | None = None, agents_only: bool = False
                ) -> tuple[Path, int, int]:
    """Remove the memo folder ``<cache root>/memo`` (or only ``memo/agents``, the agents'
    memos, ``harness.core.agent_memo``): (the folder, files removed, their bytes). Safe at any
    time: a memo only saves time, and what it held is computed again when needed. The
    agents' memos grow with every code version (an entry is keyed by it), so a tree whose
    agents are edited often gathers entries that no longer match."""
    import shutil

    from harness.core.agent_memo import SUBDIR

    folder = cache_root(cache_dir) / MEMO_DIR
    if agents_only:
        folder = folder / SUBDIR
    if not folder.is_dir():
        return folder, 0, 0
    files = [p for p in folder.rglob("*") if p.is_file()]
    size = sum(p.stat().st_size for p in files)
    shutil.rmtree(folder)
    return folder, len(files), size


def memo_path(name: str, cache_dir: str | Path | None = None) -> Path:
    """``<cache root>/memo/<name>.json`` (cache root: ``--cache-dir`` / ``HARNESS_CACHE_DIR``)."""
    return cache_root(cache_dir) / MEMO_DIR / f"{name}.json"


def read_memo(path: Path) -> dict[str, Any]:
    """The memo's entries, or {} when it is absent, unreadable or of another format."""
    try:
        data = json.loads(path.read_text(encoding="ascii"))
    except (OSError, ValueError, UnicodeDecodeError):
        return {}
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        return {}
    entries = data.get("entries")
    return entries if isinstance(entries, dict) else {}


def write_memo(path: Path, entries: dict[str, Any]) -> None:
    """Write the memo via a temporary beside it and a rename (never half-written); a memo
    that cannot be written (read-only cache) is skipped: it only saves time."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale(path.parent, path.name)
        tmp = temp_path(path, suffix=f"-{os.urandom(4).hex()}")
        tmp.write_text(canonical_json({"format": FORMAT, "entries": entries}), encoding="ascii")
        os.replace(tmp, path)
    except OSError:
        pass


def file_stamp(st: os.stat_result) -> list[int]:
    """What says a file is unchanged: its (size, mtime_ns, inode)."""
    return [st.st_size, st.st_mtime_ns, st.st_ino]


FILE_DIGESTS = "file-digests"

# The file-digests memo as this process last read or wrote it, by its path: (the memo file's
# stamp, its entries). One memo covers every world a cache has seen (tens of thousands of
# files), and a command that opens worlds many times (the suite: one per run) would parse it
# at every open; it is parsed again only when its file changed (another process wrote it).
_DIGESTS_READ: dict[Path, tuple[list[int], dict[str, Any]]] = {}


def _digests_memo(path: Path) -> dict[str, Any]:
    try:
        stamp = file_stamp(os.stat(path))
    except OSError:
        return {}
    hit = _DIGESTS_READ.get(path)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    entries = read_memo(path)
    _DIGESTS_READ[path] = (stamp, entries)
    return entries


def tree_files(folder: Path) -> list[tuple[str, str]]:
    """(path relative to ``folder``, absolute path) of every file below it, in the order of
    ``sorted(folder.rglob("*"))`` (by path parts), without building a Path per file (pathlib's
    parsing and comparisons cost more than hashing the real data's 10,668 files). A tree with
    a symlink is listed by pathlib itself, so links are followed exactly as before."""
    base = os.path.abspath(folder)
    out: list[tuple[str, str]] = []
    stack = [""]
    while stack:
        rel = stack.pop()
        with os.scandir(os.path.join(base, rel) if rel else base) as it:
            for e in it:
                if e.is_symlink():
                    return [(str(p.relative_to(folder)), os.path.abspath(p))
                            for p in sorted(q for q in Path(folder).rglob("*") if q.is_file())]
                r = f"{rel}/{e.name}" if rel else e.name
                if e.is_dir():
                    stack.append(r)
                elif e.is_file():
                    out.append((r, e.path))
    out.sort(key=lambda x: x[0].split("/"))
    return out


def file_digests(files: Iterable[str | Path], memo: bool = True,
                 cache_dir: str | Path | None = None) -> dict[str, str]:
    """sha256 hex of each file. With ``memo``, the digest of a file whose (size, mtime_ns,
    inode) match the memo's is taken from it; the others are read, and the memo (one file,
    keyed by absolute path) is updated, dropping entries of files that no longer exist."""
    path = memo_path(FILE_DIGESTS, cache_dir) if memo else None
    known = _digests_memo(path) if path else {}
    fresh: dict[str, Any] = {}
    out: dict[str, str] = {}
    limit = inputs.max_input_bytes()  # once: the real data has 10,668 files
    for p in files:
        key = p if isinstance(p, str) and os.path.isabs(p) else os.path.abspath(p)
        hit = known.get(key)
        # a regular, readable-sized file, else InputError
        stamp = file_stamp(inputs.check_file(p, limit))
        if isinstance(hit, list) and len(hit) == 2 and hit[0] == stamp and isinstance(hit[1], str):
            digest = hit[1]
        else:
            try:
                with open(p, "rb") as f:  # the stamp of the very file read
                    stamp = file_stamp(os.fstat(f.fileno()))
                    digest = hashlib.file_digest(f, "sha256").hexdigest()
            except OSError as e:
                raise InputError(p, inputs.os_reason(e)) from None
        out[str(p)] = digest
        fresh[key] = [stamp, digest]
    if path is not None and any(known.get(k) != v for k, v in fresh.items()):
        kept = {k: v for k, v in known.items() if k not in fresh and os.path.exists(k)}
        entries = {**kept, **fresh}
        write_memo(path, entries)
        try:
            _DIGESTS_READ[path] = (file_stamp(os.stat(path)), entries)
        except OSError:
            _DIGESTS_READ.pop(path, None)
    return out
