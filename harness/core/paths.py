"""Where the harness keeps its on-disk caches.

Owns one decision: the cache root. Every cache (LLM answers under ``<root>/llm/``, perception
and others beside it) lives below the directory this module returns, so one environment
variable moves all of them. A command resolves it once, at its edge (``cache_scope``: the
``--cache-dir`` option, ``replay``, the suite), and every cache below finds the same root.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

#: Environment variable that overrides the cache root.
CACHE_DIR_ENV = "HARNESS_CACHE_DIR"

# harness/core/paths.py -> the checkout (the directory holding pyproject.toml): where the
# project's own files lie, never where caches go (an installed package is read-only).
_REPO_ROOT = Path(__file__).resolve().parents[2]
#: The default cache root, relative to the working directory.
DEFAULT_CACHE_DIR = ".harness-cache"


def cache_root(override: str | Path | None = None) -> Path:
    """Return the cache root directory (not created here).

    Precedence: ``override`` (e.g. a CLI option), then ``$HARNESS_CACHE_DIR``, then
    ``.harness-cache`` in the working directory (git-ignored in the checkout), never inside
    the installed package.
    """
    if override is not None and str(override) != "":
        return _checked(Path(override).expanduser())
    env = os.environ.get(CACHE_DIR_ENV, "")
    if env:
        return _checked(Path(env).expanduser())
    return _checked(Path.cwd() / DEFAULT_CACHE_DIR)


@contextmanager
def cache_scope(override: str | Path | None = None) -> Iterator[Path]:
    """The cache root resolved once (``cache_root(override)``, absolute) and made the default
    of this process and of the helpers it spawns while the scope lasts: ``$HARNESS_CACHE_DIR``
    names it, so that every cache below resolves to it, however deep the call that opens it
    (the memos a world's digests, its references and a checkpoint's facts keep, which no
    caller hands a cache root), and never to the working folder's ``.harness-cache``. The
    variable is restored on exit. An isolated agent's process is started with an environment
    of its own, without it."""
    root = cache_root(override).resolve()
    before = os.environ.get(CACHE_DIR_ENV)
    os.environ[CACHE_DIR_ENV] = str(root)
    try:
        yield root
    finally:
        if before is None:
            os.environ.pop(CACHE_DIR_ENV, None)
        else:
            os.environ[CACHE_DIR_ENV] = before


def _checked(root: Path) -> Path:
    """The root as given; something there that is not a folder is an error now, not a
    traceback from whichever cache first tries to create a folder under it."""
    from harness.core.errors import HarnessError

    if root.exists() and not root.is_dir():
        raise HarnessError(f"{root}: the cache root (--cache-dir / {CACHE_DIR_ENV}) is a file, "
                           "expected a folder")
    return root


def checkpoints_dir(override: str | Path | None = None) -> Path:
    """``<cache root>/checkpoints``: where training leaves models (one folder per agent). It
    is the one part of the cache root an agent is given (the fixture worlds, with their
    labels, live in the root too)."""
    return cache_root(override) / "checkpoints"


def portable_path(path: str | Path, cache_dir: str | Path | None = None) -> str:
    """``path`` as a written file records it: ``<cache>/REL`` under the cache root, else
    ``<checkout>/REL`` under the repository, else the absolute path (a user's own data
    folder is where it is). The same inputs under another cache root or checkout then give
    the same bytes."""
    p = Path(path).expanduser().resolve()
    for label, top in (("<cache>", cache_root(cache_dir)), ("<checkout>", _REPO_ROOT)):
        try:
            rel = p.relative_to(Path(top).expanduser().resolve())
        except ValueError:
            continue
        return f"{label}/{rel.as_posix()}" if str(rel) != "." else label
    return p.as_posix()
