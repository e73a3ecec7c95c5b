"""Where a command's wall time goes: named parts, one after the other (each ``lap`` ends one)
(``harness replay --timings``, and ``make bench``'s serial-part figure).

One recorder per process (``TIMINGS``), off until a command turns it on, so that the parts
cost nothing otherwise. The first part starts when the process started (Linux's
``/proc/self/stat``; elsewhere when this module was imported): interpreter start-up and the
imports before the command runs are its ``startup``.
"""

from __future__ import annotations

import os
import time


def _process_start() -> float:
    """``time.perf_counter()``'s reading when this process started (an estimate: the
    kernel's clock ticks), or now where the kernel does not say."""
    now = time.perf_counter()
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            stat = f.read()
        with open("/proc/uptime", encoding="ascii") as f:
            uptime = float(f.read().split()[0])
        ticks = int(stat.rsplit(")", 1)[1].split()[19])  # field 22, after the command name
        age = uptime - ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return now
    return now - max(0.0, age)


_START = _process_start()


class Timings:
    """Wall-clock seconds per named part, in order (a part run twice adds up)."""

    def __init__(self) -> None:
        self.on = False
        self.parts: dict[str, float] = {}
        self._mark = _START

    def start(self) -> None:
        """Record from now on; what ran since the process started is ``startup``."""
        self.on = True
        self.parts = {}
        self._mark = _START
        self.lap("startup")

    def stop(self) -> None:
        """Stop recording (the parts stay)."""
        self.on = False

    def lap(self, name: str) -> None:
        """The time since the last lap (or the start) is part ``name``."""
        if not self.on:
            return
        now = time.perf_counter()
        self.parts[name] = self.parts.get(name, 0.0) + (now - self._mark)
        self._mark = now

    def report(self, episodes: str = "episodes") -> str:
        """One line: each part, then the serial part (everything but ``episodes``)."""
        total = sum(self.parts.values())
        serial = total - self.parts.get(episodes, 0.0)
        body = ", ".join(f"{k} {v:.3f} s" for k, v in self.parts.items() if v >= 0.0005)
        return (f"timings: {body}; serial part {serial:.3f} s of {total:.3f} s "
                f"(all but {episodes})")


TIMINGS = Timings()
