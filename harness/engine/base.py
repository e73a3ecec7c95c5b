"""The engine's parts that every engine shares: shards, jobs and the engine config, the
thread settings of worker processes, and the worker side of a shard (its state per process,
its progress and how a large result comes back). See ``harness.engine`` for the seam."""

from __future__ import annotations

import os
import pickle
import tempfile
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harness.core.errors import CacheMiss, HarnessError
from harness.core.tempfiles import clean_stale, remove

ENGINES = ("local", "ray")
#: Environment variables that fix a worker's BLAS / OpenMP thread count at library load.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")
#: Attempts after the first for a shard that fails in a way that is not the harness's own error.
DEFAULT_RETRIES = 2


class EngineError(HarnessError):
    """An engine could not run a shard (after its retries), or could not start."""


@dataclass(frozen=True)
class Shard:
    """One unit of work. name: what an error calls it (``scan X``, ``scan X episodes 1-16``);
    payload: the run function's argument (picklable); weight: progress units it counts for."""

    name: str
    payload: Any
    weight: int = 1


@dataclass(frozen=True)
class Job:
    """What every shard of one command runs (see the module docstring). env: environment
    variables a worker process sets before ``setup`` (thread counts, say). key: which job a
    process's cached state belongs to (a fresh one per Job)."""

    setup: Callable[..., Any]
    setup_args: tuple[Any, ...]
    run: Callable[[Any, Any, Callable[[int], None]], Any]
    env: tuple[tuple[str, str], ...] = ()
    key: str = field(default_factory=lambda: uuid.uuid4().hex)


@dataclass(frozen=True)
class EngineConfig:
    """How shards are spread. name: ``local`` or ``ray``. workers: processes (local; default
    1) or the most Ray tasks in flight at once (ray; default: no cap, the cluster decides).
    ray_address: the cluster to join (None: ``RAY_ADDRESS``, else a local cluster).
    retries: attempts after the first for a shard failing otherwise than by a HarnessError."""

    name: str = "local"
    workers: int | None = None
    ray_address: str | None = None
    retries: int = DEFAULT_RETRIES
    ray_init: dict[str, Any] = field(default_factory=dict)  # extra ray.init arguments (tests)

    def __post_init__(self) -> None:
        if self.name not in ENGINES:
            raise EngineError(f"--engine {self.name!r}: engines are {', '.join(ENGINES)}")
        if self.workers is not None and self.workers < 1:
            raise EngineError(f"--workers must be >= 1, got {self.workers}")
        if self.retries < 0:
            raise EngineError(f"retries must be >= 0, got {self.retries}")

    @property
    def in_process(self) -> bool:
        """True when the work runs in the calling process (local engine, one worker)."""
        return self.name == "local" and (self.workers or 1) == 1


def thread_env(threads: int | None) -> tuple[tuple[str, str], ...]:
    """THREAD_VARS set to ``threads`` (none when None: Ray sets its workers' own), for the
    environment a worker process is spawned with (``Job.env``): the numeric libraries read it
    once, when they load, before any setup code of the worker could set it. Left at their
    defaults (one thread per core each), N workers oversubscribe the cores N times."""
    return tuple((k, str(threads)) for k in THREAD_VARS) if threads else ()


def local_threads(config: EngineConfig, shards: int) -> int | None:
    """Threads per local worker: the cores split between the workers that run at once
    (None under Ray, which sets its tasks' own)."""
    if config.name != "local":
        return None
    return max(1, (os.cpu_count() or 1) // max(1, min(config.workers or 1, shards)))


def portable(e: BaseException) -> HarnessError:
    """An error a worker can hand to the parent: the harness's own errors keep their message
    and whether they are a cache miss (their own constructors may not unpickle)."""
    if isinstance(e, CacheMiss):
        return CacheMiss(str(e))
    if isinstance(e, HarnessError):
        return HarnessError(str(e))
    return HarnessError(f"{type(e).__name__}: {e}")


class _Retryable(Exception):
    """A shard failure worth another attempt (it carries the original error's text)."""


# ---- the worker side (same code under both engines) ----------------------------------------

_STATE: dict[str, Any] = {}  # job key -> this process's state (one job at a time)
# The local engine's shared arrays, in its worker processes: per shard, the attempt that
# started (attempt + 1) and the progress units reported. Shared memory rather than a queue: a
# worker that dies mid-write cannot leave a lock held or a message half-sent. Then the pool's
# results folder (see ``_InFile``).
_SHARED: tuple[Any, Any, str | None] | None = None

#: A local helper's shard result whose pickle is larger than this comes back through a file in
#: its pool's results folder rather than the pool's pipe (``_InFile``).
RESULT_FILE_BYTES = 1 << 20


@dataclass(frozen=True)
class _InFile:
    """A helper's shard result left as its pickle in a file, for the caller to read (and
    remove). Through the pool's pipe a 40 MB result (one scan's NavGPT traces on real
    val_unseen) took 0.2 to 0.5 s to come in, and the helper waited for its next shard all the
    while: the caller reads it in chunks, each after the GIL that this process's own shard
    thread holds. Written to a file it costs the helper about 0.06 s."""

    path: str


@dataclass(frozen=True)
class _Pickled:
    """A helper's shard result small enough for the pool's pipe, as the pickle made to weigh
    it (the pipe then carries these bytes, not the result pickled once more)."""

    data: bytes


def _sent(out: Any, index: int, attempt: int) -> Any:
    """What a local helper hands back for a shard's result ``out``: an ``_InFile`` when it is
    large, else its ``_Pickled`` bytes; ``out`` itself without a results folder. A file that
    cannot be written leaves it to the pipe (the same result, only slower to come in)."""
    folder = _SHARED[2] if _SHARED is not None else None
    if folder is None:
        return out
    from multiprocessing.reduction import ForkingPickler  # what the pool's pipe pickles with

    data = bytes(ForkingPickler.dumps(out, pickle.HIGHEST_PROTOCOL))
    if len(data) <= RESULT_FILE_BYTES:
        return _Pickled(data)
    path = Path(folder, f"shard-{index}-{attempt}-{os.getpid()}.pickle")
    try:
        path.write_bytes(data)
    except OSError:
        remove(path)
        return _Pickled(data)
    return _InFile(str(path))


def _received(out: Any, what: str, shard: Shard) -> Any:
    """A helper's result as its shard made it (read from its file, which goes)."""
    if isinstance(out, _Pickled):
        return pickle.loads(out.data)
    if not isinstance(out, _InFile):
        return out
    try:
        data = Path(out.path).read_bytes()
    except OSError as e:
        raise EngineError(f"{what}: the result of {shard.name} is lost ({out.path}: "
                          f"{e.strerror or e})") from None
    finally:
        remove(Path(out.path))
    return pickle.loads(data)


def _results_folder() -> str | None:
    """A new pool's results folder, ``.harness-results.tmp-<pid>-<random>`` in the system's
    temp folder: removed when the pool ends, and those of processes killed before (SIGKILL)
    when a later pool starts (``harness.core.tempfiles``). None when the temp folder takes none
    (read-only, say): every result then comes through the pipe."""
    try:
        base = tempfile.gettempdir()
        clean_stale(Path(base), "harness-results")
        return tempfile.mkdtemp(prefix=f".harness-results.tmp-{os.getpid()}-", dir=base)
    except OSError:
        return None


def _remove_folder(folder: str | None) -> None:
    if folder is not None:
        remove(Path(folder))


def _state(job: Job) -> Any:
    key = job.key
    if key not in _STATE:
        _STATE.clear()  # a process serves one job at a time; drop the last one's state
        for k, v in job.env:
            os.environ[k] = v
        _STATE[key] = job.setup(*job.setup_args)
    return _STATE[key]


def run_shard(job: Job, index: int, attempt: int, payload: Any) -> Any:
    """Run one shard in this process. A HarnessError comes back as a portable HarnessError
    (no retry); anything else as ``_Retryable`` with its text."""
    shared = _SHARED

    def report(n: int) -> None:
        if shared is not None:
            shared[1][index] += n  # one process runs a shard at a time: no lock needed

    if shared is not None:
        shared[0][index] = attempt + 1
    try:
        out = job.run(_state(job), payload, report)
    except HarnessError as e:
        raise portable(e) from None
    except Exception as e:  # noqa: BLE001 - anything else may be transient: retried
        raise _Retryable(f"{type(e).__name__}: {e}") from None
    return _sent(out, index, attempt)


@contextmanager
def _environ(env: tuple[tuple[str, str], ...]) -> Iterator[None]:
    """This process's environment with ``env`` set, restored after."""
    saved = {k: os.environ.get(k) for k, _ in env}
    os.environ.update(dict(env))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# ---- engines ---------------------------------------------------------------------------------

Progress = Callable[[int], None]
_ABSENT: Any = object()  # ``run_shards(here=...)`` not given


#: Why helper processes die before they run anything, as errors say it: the commonest cause in
#: a user's own script is its missing main guard (a spawned helper imports the main module).
_START_DEATH = ("killed, out of memory, or started again by the script it imports: a helper "
                "imports the main module anew, so a script that runs the harness does so under "
                '`if __name__ == "__main__":`; the helper\'s own error is printed above')


def _failed(what: str, shard: Shard, attempts: int, why: str) -> EngineError:
    return EngineError(f"{what}: {shard.name} failed after {attempts} attempt(s): {why}")
