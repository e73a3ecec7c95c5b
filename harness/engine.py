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
import threading
import uuid
from collections.abc import Callable, Iterator, Sequence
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
_QUEUE: Any = None  # the local engine's progress queue, in its worker processes


def _state(job: Job) -> Any:
    key = job.key
    if key not in _STATE:
        _STATE.clear()  # a process serves one job at a time; drop the last one's state
        for k, v in job.env:
            os.environ[k] = v
        _STATE[key] = job.setup(*job.setup_args)
    return _STATE[key]


def run_shard(job: Job, index: int, attempt: int, payload: Any, weight: int) -> Any:
    """Run one shard in this process. A HarnessError comes back as a portable HarnessError
    (no retry); anything else as ``_Retryable`` with its text. Progress messages carry the
    attempt, so the parent can drop those of a failed one."""
    q = _QUEUE
    done = 0

    def report(n: int) -> None:
        nonlocal done
        done += n
        if q is not None:
            q.put(("progress", index, attempt, n))

    if q is not None:
        q.put(("start", index, attempt, 0))
    try:
        out = job.run(_state(job), payload, report)
    except HarnessError as e:
        raise portable(e) from None
    except Exception as e:  # noqa: BLE001 - anything else may be transient: retried
        raise _Retryable(f"{type(e).__name__}: {e}") from None
    if q is not None and weight > done:
        q.put(("progress", index, attempt, weight - done))
    return out


def _local_init(queue: Any) -> None:
    global _QUEUE
    _QUEUE = queue


# ---- engines ---------------------------------------------------------------------------------

Progress = Callable[[int], None]


def run_shards(job: Job, shards: Sequence[Shard], config: EngineConfig,
               on_progress: Progress | None = None, what: str = "run") -> Iterator[tuple[int, Any]]:
    """(index into ``shards``, result) of every shard, as shards finish. ``what`` names the run
    in errors (``replay RUN``, ``precompute``)."""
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
    attempts = [0] * len(shards)
    reported = [0] * len(shards)
    started: set[int] = set()
    finished: set[int] = set()  # only the generator's thread touches it
    lock = threading.Lock()
    queue = ctx.Queue()
    stop = threading.Event()

    def listen() -> None:
        import queue as _q

        while True:
            try:
                kind, i, attempt, n = queue.get(timeout=0.1)
            except _q.Empty:
                if stop.is_set():
                    return
                continue
            except (EOFError, OSError):
                return
            with lock:
                if attempt != attempts[i]:
                    continue  # a failed attempt's late message
                if kind == "start":
                    started.add(i)
                else:
                    reported[i] += n
                    progress(n)

    def retry(i: int, failed: bool) -> None:
        # the shard runs again: its progress so far is taken back; ``failed`` counts an attempt
        with lock:
            progress(-reported[i])
            reported[i] = 0
            started.discard(i)
            if failed:
                attempts[i] += 1

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    todo = list(range(len(shards)))
    try:
        while todo:
            pool = ProcessPoolExecutor(min(config.workers or 1, len(todo)), mp_context=ctx,
                                       initializer=_local_init, initargs=(queue,))
            futures: dict[Future[Any], int] = {
                pool.submit(run_shard, job, i, attempts[i], shards[i].payload,
                            shards[i].weight): i
                for i in todo}
            todo = []
            broken = False
            try:
                pending = set(futures)
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in sorted(done, key=futures.__getitem__):
                        i = futures[f]
                        try:
                            out = f.result()
                        except BrokenProcessPool:
                            broken = True
                            continue
                        except _Retryable as e:
                            retry(i, failed=True)
                            if attempts[i] > config.retries:
                                raise _failed(what, shards[i], attempts[i], str(e)) from None
                            todo.append(i)
                            continue
                        finished.add(i)
                        yield i, out
                    if broken:
                        break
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
                with lock:
                    # the shards that had started are the suspects; if none is known to
                    # have started (a lost message), all of them are, so this ends
                    suspects = {i for i in left if i in started} or set(left)
                for i in left:
                    retry(i, failed=i in suspects)
                for i in sorted(suspects):
                    if attempts[i] > config.retries:
                        raise _failed(what, shards[i], attempts[i],
                                      "its worker process died (killed, or out of memory)")
                todo = sorted(set(todo) | set(left))
    finally:
        stop.set()
        listener.join(timeout=5)
        queue.close()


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
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "configure_logging": False, **config.ray_init}
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = address or "a new local cluster"
        raise EngineError(f"--engine ray: cannot connect to Ray at {where}: {e}") from None
    return ray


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
                running[remote.remote(job_ref, i, attempts[i], shards[i].payload,
                                      shards[i].weight)] = i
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
