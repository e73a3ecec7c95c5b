"""The cache root's secret: the key of the episode handles agents see.

A handle must tell an agent nothing of the episode's dataset id. Keyed by anything public (the
world's data version, the split, the seed) it could be inverted by hashing every candidate id
of the public dataset, so the key includes 32 random bytes drawn once per cache root and kept
at ``<cache root>/secret/episode-handles.key`` (mode 0600, its folder 0700). Runs that share a
cache root share it, so their agents know an episode by the same handle (memo entries are
shared across an agent's variants); no output of a run depends on it (``docs/isolation.md``).
An isolated agent is never given the cache root.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from harness.core.errors import HarnessError
from harness.core.paths import cache_root

KEY_FILE = Path("secret") / "episode-handles.key"
_HEX = 64


def handle_key(cache_dir: str | Path | None = None) -> str:
    """The cache root's handle key (hex), drawn and stored the first time it is asked for.
    Concurrent first calls agree: the file is written aside and linked into place, and the
    one that loses the race reads the winner's."""
    path = cache_root(cache_dir) / KEY_FILE
    key = _read(path)
    if key is not None:
        return key
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, (secrets.token_hex(_HEX // 2) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.link(tmp, path)
    except FileExistsError:
        pass
    finally:
        tmp.unlink(missing_ok=True)
    key = _read(path)
    if key is None:
        raise HarnessError(f"{path}: the episode-handle key could not be read back")
    return key


def _read(path: Path) -> str | None:
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise HarnessError(f"{path}: cannot read the episode-handle key ({e.strerror})") from None
    if len(text) != _HEX or any(c not in "0123456789abcdef" for c in text):
        raise HarnessError(f"{path}: not an episode-handle key ({_HEX} hex digits); remove it "
                           "and a new one is drawn (agents' memo entries keyed by the old "
                           "handles are then not found again)")
    return text
