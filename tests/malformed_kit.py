"""Helpers of the malformed-input corpus (``tests/project/test_malformed_inputs.py``).

A case copies the small fixture world (and, where it needs them, a good run folder and cache
root) into a temporary folder, damages one thing, runs the real ``harness`` command in process
and checks what a user relies on: a non-zero exit, one short ``error:`` line that names the
file and the culprit, no traceback, and no file under the case folder written or replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from click.testing import CliRunner

from harness.cli.main import main
from harness.core.memo import MEMO_DIR


@dataclass
class Env:
    """The case's copies: ``world`` (a fixture world), ``runs`` (holding the good run ``run``),
    ``cache`` (a cache root), ``tmp`` (everything, snapshotted before and after)."""

    tmp: Path
    world: Path
    runs: Path
    run: Path
    cache: Path
    scan: str
    vars: dict[str, Any] = field(default_factory=dict)

    def conn(self, scan: str | None = None) -> Path:
        return self.world / "mp3d" / "connectivity" / f"{scan or self.scan}_connectivity.json"

    def reverie(self, split: str = "val_unseen") -> Path:
        return self.world / "reverie" / "data_v2" / f"REVERIE_{split}.json"

    def dataset(self, split: str = "val_unseen") -> Path:
        return self.world / "vlnnf" / f"VLNNF_{split}.json"

    def bbox(self) -> Path:
        return sorted((self.world / "reverie" / "BBox").glob(f"{self.scan}_*.json"))[0]

    def labels(self) -> Path:
        return self.world / "orist" / "region_label.txt"

    def panos(self) -> Path:
        return self.world / "orist" / "house_panos_gt.json"

    def predictions(self) -> Path:
        return self.tmp / "preds.json"


def load(path: Path) -> Any:
    # integers past Python's digit limit read as inf, as the harness reads them
    return json.loads(path.read_text(),
                      parse_int=lambda s: int(s) if len(s) <= 4000 else float("inf"))


def dump(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj))


def edit(path: Path, fn: Callable[[Any], Any]) -> None:
    """Rewrite a JSON file after ``fn(data)`` mutated it (what fn returns is ignored)."""
    data = load(path)
    fn(data)
    dump(path, data)


def rewrite(path: Path, fn: Callable[[Any], Any]) -> None:
    """Replace a JSON file's data with ``fn(data)``."""
    dump(path, fn(load(path)))


def replace_with_fifo(path: Path) -> None:
    path.unlink()
    os.mkfifo(path)


def replace_with_dir(path: Path) -> None:
    path.unlink()
    path.mkdir()


def replace_with_loop(path: Path) -> None:
    """``path`` -> ``path.loop`` -> ``path``: a symlink loop."""
    path.unlink()
    other = path.with_name(path.name + ".loop")
    os.symlink(other.name, path)
    os.symlink(path.name, other)


def make_unreadable(path: Path) -> None:
    path.chmod(0)


def write_bytes(path: Path, data: bytes) -> None:
    path.write_bytes(data)


def snapshot(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every regular file under ``root`` (FIFOs and loops skipped,
    unreadable files by their mode), so a case can check nothing was written or replaced.
    A cache root's memos (``<cache>/memo/``: the digests of the world's files, read before a
    damaged input is met) are left out: a memo only saves time, and what it holds is what a
    fresh computation gives, whatever the command then finds (``harness.core.memo``)."""
    out: dict[str, str] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if d != MEMO_DIR]
        for name in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            p = os.path.join(dirpath, name)
            rel = os.path.relpath(p, root)
            if name.endswith(("-shm", "-wal")):
                continue  # SQLite's own journal beside a database it was asked to open
            try:
                st = os.stat(p)
            except OSError:
                out[rel] = "unstat-able"
                continue
            if not stat.S_ISREG(st.st_mode):
                out[rel] = f"mode {st.st_mode:o}"
                continue
            if st.st_size > 64 * 1024**2:  # a "huge file" case's sparse file: not read
                out[rel] = f"large {st.st_size} {st.st_mtime_ns}"
                continue
            try:
                with open(p, "rb") as f:
                    out[rel] = hashlib.sha256(f.read()).hexdigest()
            except OSError:
                out[rel] = f"unreadable {st.st_mode:o} {st.st_size} {st.st_mtime_ns}"
    return out


def copy_tree(src: Path, dst: Path) -> None:
    shutil.copytree(src, dst, symlinks=True)


@dataclass(frozen=True)
class Outcome:
    exit_code: int
    stderr: str
    stdout: str
    exception: BaseException | None


def invoke(args: list[str]) -> Outcome:
    res = CliRunner().invoke(main, args, catch_exceptions=True)
    return Outcome(res.exit_code, res.stderr, res.stdout, res.exception)


def error_line(out: Outcome) -> str:
    """The one error line (``error: ...`` from the harness, ``Error: ...`` from click's option
    parsing): the last such line of stderr."""
    lines = [ln for ln in out.stderr.splitlines() if ln.lower().startswith("error: ")]
    return lines[-1] if lines else ""
