"""A module-level job for the thread-pinning test (workers import it by name): reports the
thread counts the worker's numeric libraries run with."""

from __future__ import annotations

from collections.abc import Callable


def setup() -> None:
    return None


def run(state: None, payload: int, report: Callable[[int], None]) -> list[tuple[str, int]]:
    import numpy  # noqa: F401 - loads OpenBLAS (already loaded by unpickling, usually)
    from threadpoolctl import threadpool_info

    return sorted((d["internal_api"], int(d["num_threads"])) for d in threadpool_info())
