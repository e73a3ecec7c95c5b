"""Reading the harness's input files: one place that turns every OS-level and format failure
into an ``InputError`` naming the file.

Every loader (world files, the VLN-NF dataset, predictions, run manifests, agent configs) reads
through ``read_text`` / ``read_json`` here instead of ``Path.read_text`` + ``json.loads``, so a
missing file, a folder or a FIFO where a file is expected, a symlink loop, a permission
problem, bytes that are not UTF-8, a file too large to be an input, JSON nested too deep or a
number Python cannot hold all give one short line instead of a traceback (or, for a FIFO, a
hang: the file type is checked with ``stat`` before anything opens it).
"""

from __future__ import annotations

import errno
import json
import math
import os
import stat
from pathlib import Path
from typing import Any, TypeGuard

from harness.core.errors import InputError

#: Largest input file read whole (the real REVERIE_train.json is about 13 MB); beyond it a
#: file is refused rather than read into memory. ``HARNESS_MAX_INPUT_BYTES`` overrides it.
MAX_INPUT_BYTES = 2 * 1024**3


def max_input_bytes() -> int:
    """The size limit of an input file now (``HARNESS_MAX_INPUT_BYTES``, else the default)."""
    raw = os.environ.get("HARNESS_MAX_INPUT_BYTES", "")
    return int(raw) if raw.isdigit() else MAX_INPUT_BYTES


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def os_reason(e: OSError) -> str:
    """A short reason for an OS error on a path (no errno numbers, no repeated path)."""
    if e.errno == errno.ELOOP:
        return "symlink loop"
    if e.errno == errno.ENOENT:
        return "file not found"
    if e.errno in (errno.EACCES, errno.EPERM):
        return "permission denied"
    if e.errno == errno.ENOTDIR:
        return "not found (a parent is not a folder)"
    if e.errno == errno.EISDIR:
        return "is a folder, expected a file"
    if e.errno == errno.EEXIST:
        return "is a file where a folder is needed"
    return e.strerror or type(e).__name__


def check_file(path: Path | str, max_bytes: int | None = None) -> os.stat_result:
    """``stat`` of an input file that must be a readable regular file (symlinks followed).
    ``max_bytes``: the size limit, when the caller already read it (``max_input_bytes``) for
    many files; else it is read here."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise InputError(path, os_reason(e)) from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(path, f"is {_kind(st.st_mode)}, expected a file")
    limit = max_input_bytes() if max_bytes is None else max_bytes
    if st.st_size > limit:
        raise InputError(path, f"too large to be an input ({st.st_size:,} bytes; the limit is "
                               f"{limit:,}, HARNESS_MAX_INPUT_BYTES)")
    return st


def check_dir(path: Path | str, what: str = "folder") -> Path:
    """An input folder that must exist and be a folder (symlinks followed)."""
    try:
        st = os.stat(path)
    except OSError as e:
        reason = "not found" if e.errno == errno.ENOENT else os_reason(e)
        raise InputError(path, f"{what} {reason}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise InputError(path, f"is {_kind(st.st_mode) if not stat.S_ISREG(st.st_mode) else 'a file'}"
                               f", expected a {what}")
    return Path(path)


def exists(path: Path | str) -> bool:
    """Whether something is at ``path``; a symlink loop or an unreadable parent is an error
    (``Path.exists`` would say False and the file would be silently skipped)."""
    try:
        os.stat(path)
    except FileNotFoundError:
        return False
    except OSError as e:
        if e.errno == errno.ENOTDIR:
            return False
        raise InputError(path, os_reason(e)) from None
    return True


def read_bytes(path: Path | str) -> bytes:
    check_file(path)
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise InputError(path, os_reason(e)) from None


def read_text(path: Path | str) -> str:
    """The file decoded as UTF-8 (a BOM is refused like any other non-JSON byte later)."""
    data = read_bytes(path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(path, f"not UTF-8 text (byte 0x{data[e.start]:02x} at offset "
                               f"{e.start})") from None


def parse_json(text: str, path: Path | str) -> Any:
    """Parse JSON text read from ``path``; every failure is an InputError naming it."""
    try:
        return json.loads(text, parse_int=_parse_int)
    except json.JSONDecodeError as e:
        raise InputError(path, f"bad JSON ({e.msg} at line {e.lineno} column {e.colno})"
                         ) from None
    except RecursionError:
        # The C decoder guards its recursion: a deep input raises here, quickly, and never
        # crashes (no input of the harness nests more than about ten levels).
        raise InputError(path, "JSON nested too deep") from None
    except ValueError as e:
        # int() past sys.get_int_max_str_digits(): "Exceeds the limit (4300 digits) ..."
        raise InputError(path, f"bad JSON number ({str(e).split(';')[0]})") from None


def _parse_int(digits: str) -> int | float:
    """A JSON integer; one past ``sys.get_int_max_str_digits()`` reads as +-inf, as a float
    past a float's range (``1e400``) does, so the check of the field that holds it names the
    episode or viewpoint (``is_finite_number``), not only the file."""
    try:
        return int(digits)
    except ValueError:
        return -math.inf if digits.startswith("-") else math.inf


def read_json(path: Path | str) -> Any:
    """Parse a JSON input file (see the module docstring for what is checked)."""
    return parse_json(read_text(path), path)


def is_finite_number(x: object) -> TypeGuard[int | float]:
    """A JSON number (not a bool) that is finite as a float: an integer too large for a float
    (``1e400`` written out as digits) is not."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def brief(e: BaseException, path: Path | str | None = None, limit: int = 160) -> str:
    """A library's exception as a short reason: its first line, without the path the message
    already starts with, cut at ``limit`` characters."""
    text = (str(e).strip().splitlines() or [type(e).__name__])[0]
    if path is not None:
        text = text.replace(f"'{path}'", "the file").replace(str(path), "the file")
    return text if len(text) <= limit else text[: limit - 3] + "..."
