"""Running a few test processes side by side (the LLM cache's concurrency tests)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any


def run_together(procs: Sequence[Any], timeout: float = 120.0) -> list[int | None]:
    """Start every process, wait for all of them (``timeout`` seconds in all), and return
    their exit codes (None: still running when the time was up)."""
    for p in procs:
        p.start()
    deadline = time.monotonic() + timeout
    for p in procs:
        p.join(timeout=max(1.0, deadline - time.monotonic()))
    return [p.exitcode for p in procs]
