"""Where the shards of a precompute or a replay run: the engine seam.

Both commands cut their work by scan (precompute: one scan per shard; replay: chunks of one
scan's episodes) and hand the shards to an engine, which yields each shard's result as the shard
finishes. The caller puts results back in its own order, so the output never depends on the
engine or on the worker count.

A ``Job`` is picklable and names module-level functions: ``setup(*setup_args)`` builds a
process's expensive state once (world, agent, backend; cached per process by ``Job.key``), and
``run(state, payload, report)`` computes one shard (``report(n)`` counts progress units).

Engines:

- ``local``: ``workers`` spawned processes (``concurrent.futures``); progress inside shards.
- ``ray``: one Ray task per shard on ``ray.init(address)``: a running cluster (``--ray-address``
  / ``RAY_ADDRESS``) or, without an address, a local one on this machine's cores. The world
  and cache folders must be at the same path on every node (a shared filesystem), and the
  harness installed there. Progress counts a shard when it finishes. Ray is optional
  (``pip install 'vln-nf-harness[ray]'``).

Failures: a ``HarnessError`` from a shard (a cache miss, a setup error) is deterministic, so it
stops the run at once and the rest is cancelled. Any other failure (an unexpected exception, a
worker process that died, a lost Ray node) is retried up to ``retries`` times; a shard that
still fails stops the run with an error naming it.
"""

from __future__ import annotations

import multiprocessing
import os
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from harness.errors import CacheMiss, HarnessError

ENGINES = ("local", "ray")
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
# worker that dies mid-write cannot leave a lock held or a message half-sent.
_SHARED: tuple[Any, Any] | None = None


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
        return job.run(_state(job), payload, report)
    except HarnessError as e:
        raise portable(e) from None
    except Exception as e:  # noqa: BLE001 - anything else may be transient: retried
        raise _Retryable(f"{type(e).__name__}: {e}") from None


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


def _local_init(started: Any, units: Any) -> None:
    global _SHARED
    _SHARED = (started, units)


# ---- engines ---------------------------------------------------------------------------------

Progress = Callable[[int], None]


def run_shards(job: Job, shards: Sequence[Shard], config: EngineConfig,
               on_progress: Progress | None = None, what: str = "run") -> Iterator[tuple[int, Any]]:
    """(index into ``shards``, result) of every shard, as shards finish. ``what`` names the run
    in errors (``replay RUN``, ``precompute``). ``on_progress(n)`` gets progress units (each
    shard's ``weight`` in all; a negative n takes back a failed attempt's)."""
    if not shards:
        return iter(())
    progress = on_progress or (lambda n: None)
    if config.name == "ray":
        return _run_ray(job, shards, config, progress, what)
    if config.in_process:
        return _run_inline(job, shards, config, progress, what)
    return _run_local(job, shards, config, progress, what)


def _failed(what: str, shard: Shard, attempts: int, why: str) -> EngineError:
    return EngineError(f"{what}: {shard.name} failed after {attempts} attempt(s): {why}")


def _run_inline(job: Job, shards: Sequence[Shard], config: EngineConfig, progress: Progress,
                what: str) -> Iterator[tuple[int, Any]]:
    try:
        yield from _inline(job, shards, config, progress, what)
    finally:
        _STATE.clear()  # the caller's process keeps no job state after the run


def _inline(job: Job, shards: Sequence[Shard], config: EngineConfig, progress: Progress,
            what: str) -> Iterator[tuple[int, Any]]:
    for i, sh in enumerate(shards):
        for attempt in range(config.retries + 1):
            done = 0

            def report(n: int) -> None:
                nonlocal done
                done += n
                progress(n)

            try:
                out = job.run(_state(job), sh.payload, report)
            except HarnessError:
                raise
            except Exception as e:  # noqa: BLE001 - retried, then named
                progress(-done)
                if attempt == config.retries:
                    raise _failed(what, sh, attempt + 1, f"{type(e).__name__}: {e}") from None
                continue
            if sh.weight > done:
                progress(sh.weight - done)
            yield i, out
            break


def _run_local(job: Job, shards: Sequence[Shard], config: EngineConfig, progress: Progress,
               what: str) -> Iterator[tuple[int, Any]]:
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    n = len(shards)
    started = ctx.Array("i", n, lock=False)
    units = ctx.Array("q", n, lock=False)
    attempts = [0] * n
    reported = [0] * n  # units passed on to ``progress``, per shard
    finished: set[int] = set()

    def sync(i: int, total: int | None = None) -> None:
        now = units[i] if total is None else total
        if now != reported[i]:
            progress(now - reported[i])
            reported[i] = now

    def again(i: int, failed: bool) -> None:
        # the shard runs again: its progress so far is taken back; ``failed`` counts an attempt
        sync(i, 0)
        units[i] = 0
        started[i] = 0
        if failed:
            attempts[i] += 1

    todo = list(range(n))
    while todo:
        pool = ProcessPoolExecutor(min(config.workers or 1, len(todo)), mp_context=ctx,
                                   initializer=_local_init, initargs=(started, units))
        # the submits spawn the workers: with job.env in the environment they inherit, since
        # numpy/OpenBLAS read a thread count as they load (before the worker could set it)
        with _environ(job.env):
            futures: dict[Future[Any], int] = {
                pool.submit(run_shard, job, i, attempts[i], shards[i].payload): i
                for i in todo}
        todo = []
        broken = False
        try:
            pending = set(futures)
            while pending and not broken:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                for i in sorted(futures[f] for f in pending):
                    sync(i)
                for f in sorted(done, key=futures.__getitem__):
                    i = futures[f]
                    try:
                        out = f.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    except _Retryable as e:
                        again(i, failed=True)
                        if attempts[i] > config.retries:
                            raise _failed(what, shards[i], attempts[i], str(e)) from None
                        todo.append(i)
                        continue
                    sync(i, shards[i].weight)
                    finished.add(i)
                    yield i, out
        except BaseException:
            # stopping: shards still running are of no use, so their processes go now
            # (the executor has no public way to end them before Python 3.14)
            for p in list(getattr(pool, "_processes", {}).values()):
                p.terminate()
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        if broken:
            left = sorted(set(futures.values()) - finished - set(todo))
            # the shards whose current attempt had started are the suspects (a worker died
            # in one of them); if none had, all of them are, so this always ends
            suspects = {i for i in left if started[i] == attempts[i] + 1} or set(left)
            for i in left:
                again(i, failed=i in suspects)
            for i in sorted(suspects):
                if attempts[i] > config.retries:
                    raise _failed(what, shards[i], attempts[i],
                                  "its worker process died (killed, or out of memory)")
            todo = sorted(set(todo) | set(left))


def _ray_module() -> Any:
    try:
        import ray
    except ImportError:
        raise EngineError("--engine ray needs Ray: pip install 'vln-nf-harness[ray]' "
                          "(or pip install ray)") from None
    return ray


def ray_connect(config: EngineConfig) -> Any:
    """The ``ray`` module, connected: to ``config.ray_address`` or ``RAY_ADDRESS``, else to a
    local cluster started here (kept for the rest of the process)."""
    ray = _ray_module()
    if ray.is_initialized():
        return ray
    address = config.ray_address or os.environ.get("RAY_ADDRESS") or None
    if address:
        check_reachable(address)
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "configure_logging": False, **config.ray_init}
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = address or "a new local cluster"
        raise EngineError(f"--engine ray: cannot connect to Ray at {where}: {e}") from None
    return ray


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """A ``host:port`` cluster address must accept a connection: Ray itself keeps retrying an
    unreachable one for minutes. ``auto``, ``local`` and ``ray://`` addresses are Ray's to
    check."""
    import socket

    if "://" in address or ":" not in address:
        return
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except (OSError, ValueError) as e:
        raise EngineError(f"--ray-address {address}: no Ray cluster answers there ({e}); "
                          "start one with `ray start --head` or leave the address out for a "
                          "local cluster") from None


def _ray_error(ray: Any, e: BaseException) -> tuple[bool, str]:
    """(is it the harness's own error, its text) of what ray.get raised."""
    cause = getattr(e, "cause", None)
    if isinstance(cause, HarnessError):
        return True, str(cause)
    if isinstance(cause, _Retryable):
        return False, str(cause)
    if isinstance(e, ray.exceptions.RayTaskError) and cause is not None:
        return False, f"{type(cause).__name__}: {cause}"
    return False, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"


def _run_ray(job: Job, shards: Sequence[Shard], config: EngineConfig, progress: Progress,
             what: str) -> Iterator[tuple[int, Any]]:
    ray = ray_connect(config)
    # Retries are the engine's own (a HarnessError is never retried); Ray's are off.
    remote = ray.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(run_shard)
    job_ref = ray.put(job)
    cap = config.workers or len(shards)
    attempts = [0] * len(shards)
    waiting = list(range(len(shards)))
    running: dict[Any, int] = {}
    try:
        while waiting or running:
            while waiting and len(running) < cap:
                i = waiting.pop(0)
                running[remote.remote(job_ref, i, attempts[i], shards[i].payload)] = i
            ready, _ = ray.wait(list(running), num_returns=1)
            ref = ready[0]
            i = running.pop(ref)
            try:
                out = ray.get(ref)
            except Exception as e:  # noqa: BLE001 - sorted out below
                own, why = _ray_error(ray, e)
                if own:
                    raise portable(e.cause) from None  # type: ignore[attr-defined]
                attempts[i] += 1
                if attempts[i] > config.retries:
                    raise _failed(what, shards[i], attempts[i], why) from None
                waiting.insert(0, i)
                continue
            progress(shards[i].weight)
            yield i, out
    finally:
        for ref in running:
            ray.cancel(ref, force=True)
