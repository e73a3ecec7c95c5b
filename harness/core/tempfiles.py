"""Temporaries named after the process that writes them, and the removal of dead ones.

Every folder or file the harness writes before renaming it into place is called
``.<final name>.<kind>-<pid>[-<anything>]`` beside its destination (``kind`` says what it is:
``tmp`` a write in progress, ``old`` the previous version moved aside for a moment). A process
killed with SIGKILL cannot remove its own, so the next process that writes the same kind of
file beside them removes those whose pid is no longer alive -- never a live process's, never
another kind. A pid reused by an unrelated process keeps a stale temporary one run longer;
that errs on the safe side.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path


def temp_path(dest: Path, kind: str = "tmp", suffix: str = "") -> Path:
    """``<dest's folder>/.<dest's name>.<kind>-<pid><suffix>``."""
    dest = Path(dest)
    return dest.parent / f".{dest.name}.{kind}-{os.getpid()}{suffix}"


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists (a zombie counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


def _pattern(name: str | None, kinds: tuple[str, ...]) -> re.Pattern[str]:
    stem = re.escape(name) if name is not None else r".+"
    return re.compile(rf"^\.(?P<name>{stem})\.(?P<kind>{'|'.join(map(re.escape, kinds))})"
                      rf"-(?P<pid>\d+)(?:-.*)?$")


def stale_temporaries(folder: Path, name: str | None = None,
                      kinds: tuple[str, ...] = ("tmp",)) -> list[Path]:
    """The temporaries of ``kinds`` in ``folder`` (of destination ``name``, or of any) whose
    writer is dead, sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pat = _pattern(name, kinds)
    out = []
    for p in folder.iterdir():
        m = pat.match(p.name)
        if m and int(m.group("pid")) != os.getpid() and not pid_alive(int(m.group("pid"))):
            out.append(p)
    return sorted(out)


def remove(path: Path) -> None:
    """Remove a file or folder tree (gone already is fine)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def clean_stale(folder: Path, name: str | None = None, kinds: tuple[str, ...] = ("tmp",),
                restore_old: bool = False) -> list[Path]:
    """Remove the dead writers' temporaries of ``kinds`` in ``folder``; returns them.

    With ``restore_old``, a dead writer's ``old`` copy of a destination that no longer exists
    (killed between moving the previous version aside and renaming the new one in) is renamed
    back into place instead of removed, so a kill never loses the previous result.
    """
    gone = []
    pat = _pattern(None, kinds)
    for p in stale_temporaries(folder, name, kinds):
        m = pat.match(p.name)
        if restore_old and m is not None and m.group("kind") == "old":
            dest = p.parent / m.group("name")
            if not dest.exists():
                os.replace(p, dest)
                continue
        remove(p)
        gone.append(p)
    return gone


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through ``.<name>.tmp-<pid>`` beside it (fsynced, then
    renamed): a kill leaves the old file or the new one, never half of one. Dead writers'
    temporaries of the same file go first."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(path.parent, path.name)
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        remove(tmp)
        raise
