"""Module-level jobs for the engine tests (workers import them by name, so they live in a module
of their own; the tests put this folder on the workers' path).

Each shard's payload is ``(value, behaviour, marker dir)``; a shard counts its attempts in a
file under the marker dir, so a test can see how often it ran in whatever process.
"""

from __future__ import annotations

import atexit
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from harness.core.errors import CacheMiss, HarnessError


def setup(factor: int) -> dict[str, int]:
    return {"factor": factor, "pid": os.getpid()}


def slow_setup(factor: int) -> dict[str, int]:
    """A worker that takes five seconds to get ready (a big world to load, say)."""
    time.sleep(5.0)
    return setup(factor)


class _SlowToDelete:
    """Deleted only by the interpreter's teardown (a module global), which it holds up 30 s."""

    def __del__(self) -> None:
        time.sleep(30.0)


_HELD: list[_SlowToDelete] = []


def slow_teardown_setup(factor: int, marker: str) -> dict[str, int]:
    """A worker whose interpreter teardown would take 30 seconds, and that leaves an exit hook
    writing ``exit-hook-<pid>`` under ``marker``."""
    _HELD.append(_SlowToDelete())
    atexit.register(Path(marker, f"exit-hook-{os.getpid()}").write_text, "ran")
    return setup(factor)


def marked_setup(factor: int, marker: str) -> dict[str, int]:
    """``setup`` that leaves ``setup-<pid>-<time>`` under ``marker`` each time it runs."""
    Path(marker, f"setup-{os.getpid()}-{time.monotonic_ns()}").write_text("")
    return setup(factor)


def _attempt(marker: Path, value: int) -> int:
    """This attempt's number for shard ``value``, counted in a file written atomically: a
    worker the engine terminates mid-write (its pool broke) must not leave it empty."""
    path = marker / f"shard-{value}"
    n = int(path.read_text()) + 1 if path.exists() else 1
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(str(n))
    os.replace(tmp, path)
    return n


def run(state: dict[str, int], payload: tuple[int, str, str], report: Callable[[int], None]
        ) -> Any:
    value, behaviour, marker = payload
    n = _attempt(Path(marker), value)
    report(1)  # one unit of the shard's weight of 2, the engine counts the rest
    if behaviour == "flaky" and n == 1:
        raise RuntimeError(f"flaky shard {value}, first attempt")
    if behaviour == "broken":
        raise RuntimeError(f"shard {value} is broken")
    if behaviour == "die" and n == 1:
        os._exit(3)  # the worker process dies mid-shard
    if behaviour == "always-die":
        os._exit(3)
    if behaviour == "harness":
        raise HarnessError(f"shard {value}: bad input")
    if behaviour == "miss":
        raise CacheMiss(f"shard {value}: not cached")
    if behaviour == "pid":  # half a second: the other worker takes the other shard meanwhile
        time.sleep(0.5)
        return state["pid"]
    if behaviour == "big":  # a result of 3 MB (one scan's traces, say), and who made it
        return value, os.getpid(), f"{value}:" + "x" * 3_000_000
    if behaviour == "slow":  # ten seconds of work, reported in small steps
        for _ in range(200):
            time.sleep(0.05)
            report(0)
    return value * state["factor"]
