"""The local engine: shards on this process and spawned helper processes
(``concurrent.futures``), helpers started ahead of their job, in-process runs. See
``harness.engine`` for the seam."""

from __future__ import annotations

import atexit
import importlib
import multiprocessing
import os
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from harness.core.errors import HarnessError
from harness.engine import base
from harness.engine.base import (
    _START_DEATH,
    _STATE,
    EngineConfig,
    EngineError,
    Job,
    Progress,
    Shard,
    _environ,
    _failed,
    _received,
    _remove_folder,
    _results_folder,
    _Retryable,
    _state,
    portable,
    run_shard,
)


def _local_init(started: Any, units: Any, preload: tuple[str, ...] = (),
                results: str | None = None) -> None:
    base._SHARED = (started, units, results)
    # Registered before any job's module loads, so it runs after their exit hooks (atexit
    # runs them last-registered first): those still run (the reference memo is written), and
    # then the helper ends, with status 0, without the interpreter's teardown, which with
    # torch and a world loaded is long, and which the caller's own exit would wait for. Hooks
    # registered before this one (logging's, loaded with concurrent.futures) do not run: a
    # helper writes no log file, and its stdout and stderr are flushed here.
    atexit.register(_end_now)
    for name in preload:
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - the job's setup imports it again and says why
            pass


def _end_now() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):  # closed or replaced: nothing to flush
            pass
    os._exit(0)


def _started() -> bool:
    """A helper's first task when started ahead (``start_helpers``): submitting it spawns
    the process, which runs its initializer (the preload) before it."""
    return True


# ---- helpers started ahead of their job ------------------------------------------------------

#: The most shards a run can hand to helpers started ahead (their shared arrays are made
#: before the run's shard count is known); a run of more shards starts helpers of its own.
AHEAD_SLOTS = 1 << 14


class Helpers:
    """Local helper processes started before their job is known (``start_helpers``): they
    spawn and import ``preload`` while the caller still loads its inputs and picks its work.
    ``run_shards(helpers=...)`` takes them when they fit the run (the same worker count and
    thread environment, at most ``AHEAD_SLOTS`` shards); otherwise, and when no run takes
    them, they are ended (``close``, or leaving a ``with`` block). Inert (nothing started)
    for one worker or Ray."""

    def __init__(self, pool: Any = None, started: Any = None, units: Any = None,
                 count: int = 0, env: tuple[tuple[str, str], ...] = (),
                 results: str | None = None) -> None:
        self._pool, self._started, self._units = pool, started, units
        self._results = results  # the pool's results folder (``_InFile``)
        self.count, self.env = count, env
        self._warming: set[Any] = set()  # the warm-up tasks of ``_warmed``
        self._warmed: str | None = None  # the key of the job they build their state for

    @property
    def running(self) -> bool:
        return self._pool is not None

    def warm(self, job: Job) -> None:
        """Have the helpers build ``job``'s state now (its ``setup``), while the caller
        still gets its shards ready; a run of that job then hands them shards as soon as
        they are done. Nothing when they are not running or ``job`` needs another
        environment (they would not fit its run)."""
        if self._pool is None or job.env != self.env or self._warmed is not None:
            return
        self._warming = {self._pool.submit(_warm_up, job) for _ in range(self.count)}
        self._warmed = job.key

    def take(self, job: Job, count: int, shards: int
             ) -> tuple[Any, Any, Any, set[Any], str | None] | None:
        """(pool, started, units, warm-up tasks, results folder) for a run of ``job`` in
        ``shards`` shards over ``count`` helpers, which owns them from now on (the warm-up
        tasks are those of ``warm(job)``, else none); None (and these are ended) when they do
        not fit it."""
        if self._pool is None:
            return None
        if job.env != self.env or count != self.count or shards > AHEAD_SLOTS:
            self.close()
            return None
        warming = self._warming if self._warmed == job.key else set()
        out = (self._pool, self._started, self._units, warming, self._results)
        self._pool, self._warming, self._results = None, set(), None
        return out

    def close(self) -> None:
        """End the helpers unless a run took them (again: nothing to do)."""
        pool, self._pool, self._warming = self._pool, None, set()
        results, self._results = self._results, None
        if pool is not None:
            _end_pool(pool)
        _remove_folder(results)

    def __enter__(self) -> Helpers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_helpers(config: EngineConfig, env: tuple[tuple[str, str], ...],
                  preload: Sequence[str] = (), with_here: bool = True) -> Helpers:
    """The helpers a local run of ``config`` will have (``workers - 1`` when this process
    works too, ``with_here``; else ``workers``), spawned now with ``env`` in their
    environment and ``preload`` (module names) imported; inert when there are none."""
    workers = config.workers or 1
    count = workers - 1 if with_here else workers
    if config.name != "local" or workers < 2 or count < 1:
        return Helpers()
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context("spawn")
    started = ctx.Array("i", AHEAD_SLOTS, lock=False)
    units = ctx.Array("q", AHEAD_SLOTS, lock=False)
    results = _results_folder()
    pool = ProcessPoolExecutor(count, mp_context=ctx, initializer=_local_init,
                               initargs=(started, units, tuple(preload), results))
    with _environ(env):  # each submit spawns a helper, which inherits this environment
        for _ in range(count):
            pool.submit(_started)
    return Helpers(pool, started, units, count, env, results)


def _terminate(pool: Any) -> None:
    """A pool's processes ended at once (the executor has no public way to end them before
    Python 3.14)."""
    for p in list(getattr(pool, "_processes", {}).values()):
        p.terminate()


def _end_pool(pool: Any) -> None:
    """A pool ended at once, without waiting for its processes to go."""
    _terminate(pool)
    pool.shutdown(wait=False, cancel_futures=True)


def _run_inline(job: Job, shards: Sequence[Shard], config: EngineConfig, progress: Progress,
                what: str, here: Any = None, with_here: bool = False
                ) -> Iterator[tuple[int, Any]]:
    try:
        yield from _inline(job, shards, config, progress, what, here, with_here)
    finally:
        _STATE.clear()  # the caller's process keeps no job state after the run


def _inline(job: Job, shards: Sequence[Shard], config: EngineConfig, progress: Progress,
            what: str, here: Any, with_here: bool) -> Iterator[tuple[int, Any]]:
    for i, sh in enumerate(shards):
        for attempt in range(config.retries + 1):
            done = 0

            def report(n: int) -> None:
                nonlocal done
                done += n
                progress(n)

            try:
                out = job.run(here if with_here else _state(job), sh.payload, report)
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


class _Stop(BaseException):
    """Raised from this process's shard (at its next progress report) when the run stops: a
    BaseException, so no ``except Exception`` in the shard's code can swallow it."""


@contextmanager
def _thread_limits(env: tuple[tuple[str, str], ...]) -> Iterator[None]:
    """This process's BLAS / OpenMP / torch thread pools held to the job's
    ``OMP_NUM_THREADS`` (when it sets one) while it works beside its helpers: they start with
    that count, and this process loaded its libraries with the default of one per core."""
    n = dict(env).get("OMP_NUM_THREADS")
    if not n:
        yield
        return
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    with threadpool_limits(limits=int(n)):
        if torch is not None:
            torch.set_num_threads(int(n))
        try:
            yield
        finally:
            if torch is not None and before is not None:
                torch.set_num_threads(before)


#: A ready helper is handed no more shards once this process would do all that is left in
#: less than this many seconds at its own pace (see ``_run_local``).
_HAND_OVER_S = 0.3
def worth_a_helper(left: float, done_here: float, seconds_here: float,
                   threshold: float = _HAND_OVER_S) -> bool:
    """Whether a ready helper should get one of the shards left (``left`` progress units in
    all) while this process works too: not when this process, at its pace so far
    (``done_here`` units in ``seconds_here``), would do them all within ``threshold``
    seconds (a helper's first shard costs it a cold start and a transfer, and the run would
    wait for that at its end). Without a pace yet, it should."""
    if done_here <= 0 or seconds_here <= 0:
        return True
    return left >= done_here / seconds_here * threshold


def _run_local(job: Job, shards: Sequence[Shard], config: EngineConfig, progress: Progress,
               what: str, here: Any = None, with_here: bool = False,
               ahead: Helpers | None = None) -> Iterator[tuple[int, Any]]:
    """Shards over spawned helper processes; with ``with_here``, this process is one of the
    ``workers`` too (a thread of it runs shards on ``here``, the caller's own state), so only
    workers - 1 processes are spawned and the work starts before any of them has loaded.

    Every worker takes the next shard from one queue (the caller's order: the longest first)
    when it is free, so the shards spread by how long they take. A helper holds one shard at
    a time; a shard whose helper died is rerun (see ``run_shards``)."""
    import queue
    import threading
    from collections import deque
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")
    n = len(shards)
    width = min(config.workers or 1, n)
    helpers = width - 1 if with_here else width
    # helpers started ahead, when they fit this run: their pool is the first one (and the
    # warm-up tasks they may have been given for this job already)
    took = ahead.take(job, helpers, n) if ahead is not None else None
    first_pool: ProcessPoolExecutor | None = None
    first_warming: set[Future[Any]] = set()
    if took is not None:
        first_pool, started, units, first_warming, results_dir = took
    else:
        started = ctx.Array("i", n, lock=False)
        units = ctx.Array("q", n, lock=False)
        results_dir = _results_folder()
    attempts = [0] * n
    reported = [0] * n  # units passed on to ``progress``, per shard
    finished: set[int] = set()
    pending: deque[int] = deque(range(n))
    lock = threading.Lock()  # pending is shared with this process's shard thread
    results: queue.Queue[tuple[int, str, Any]] = queue.Queue()
    stop = threading.Event()

    def take() -> int | None:
        with lock:
            return pending.popleft() if pending else None

    def put_back(i: int) -> None:
        with lock:
            pending.appendleft(i)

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

    def here_loop() -> None:
        # this process's worker: results go to the main thread, which yields them
        while not stop.is_set():
            i = take()
            if i is None:
                break

            def report(k: int, i: int = i) -> None:
                if stop.is_set():
                    raise _Stop
                units[i] += k  # only this thread writes shard i's units while it runs it
                here_pace[1] += k

            try:
                out = job.run(here, shards[i].payload, report)
            except _Stop:
                return
            except HarnessError as e:
                results.put((i, "fatal", e))
                return
            except Exception as e:  # noqa: BLE001 - may be transient: retried, then named
                results.put((i, "retry", f"{type(e).__name__}: {e}"))
                continue
            except BaseException as e:  # noqa: BLE001 - SystemExit and the like: stop
                results.put((i, "fatal", e))
                return
            results.put((i, "ok", out))
        results.put((-1, "done", None))

    here_pace = [time.monotonic(), 0]  # when this process's worker started, units it did
    pool: ProcessPoolExecutor | None = None
    futures: dict[Future[Any], int] = {}
    # With this process working, a helper is handed shards only once it has started and built
    # its state (a warm-up task): until then this process takes them all, so a short run never
    # waits for a helper that it ends up not needing.
    warming: set[Future[Any]] = set()
    ready = 0 if with_here else helpers
    failed_starts = 0
    thread: threading.Thread | None = None
    here_busy = False
    ok = False

    def worth_handing_out() -> bool:
        if not with_here or not here_busy:
            return True
        with lock:
            left = sum(shards[i].weight for i in pending)
        return worth_a_helper(left, here_pace[1], time.monotonic() - here_pace[0])

    def hand_out() -> bool:
        """Every ready helper without a shard gets the next one (while that is worth it);
        True when the pool was found broken (a helper died since the last look: its own
        shard's future says so)."""
        nonlocal pool
        while len(futures) < ready and worth_handing_out():
            i = take()
            if i is None:
                break
            if pool is None:
                pool = new_pool()
            try:
                with _environ(job.env):
                    futures[pool.submit(run_shard, job, i, attempts[i],
                                        shards[i].payload)] = i
            except BrokenProcessPool:
                put_back(i)  # never handed over
                return True
        return False

    def new_pool() -> ProcessPoolExecutor:
        nonlocal warming, ready, first_pool, first_warming
        made = first_pool or ProcessPoolExecutor(helpers, mp_context=ctx,
                                                 initializer=_local_init,
                                                 initargs=(started, units, (), results_dir))
        warmed, first_pool, first_warming = first_warming, None, set()
        if with_here:
            if warmed:  # helpers started ahead, already building this job's state
                warming = warmed
            else:
                # the submits spawn the helpers: with job.env in the environment they
                # inherit, since numpy/OpenBLAS read a thread count as they load
                with _environ(job.env):
                    warming = {made.submit(_warm_up, job) for _ in range(helpers)}
            ready = 0
        return made

    try:
        with _thread_limits(job.env if with_here else ()):
            if with_here:
                pool = new_pool()  # the helpers start now, while this process works
                thread = threading.Thread(target=here_loop, name="engine-here", daemon=True)
                here_busy = True
                here_pace[0] = time.monotonic()
                thread.start()
            broken = False
            while True:
                if pool is None and with_here and pending:
                    pool = new_pool()  # after helpers died: new ones, handed shards when ready
                broken = hand_out() or broken
                if not futures and not here_busy:
                    with lock:
                        if not pending:
                            break
                got: list[tuple[int, str, Any]] = []
                if futures or warming:
                    done, _ = wait({*futures, *warming}, timeout=0.05,
                                   return_when=FIRST_COMPLETED)
                else:
                    done = set()
                    try:
                        got.append(results.get(timeout=0.05))
                    except queue.Empty:
                        pass
                while True:
                    try:
                        got.append(results.get_nowait())
                    except queue.Empty:
                        break
                for i in range(n):
                    if i not in finished:
                        sync(i)
                for i, kind, value in got:
                    if kind == "done":
                        here_busy = False
                    elif kind == "fatal":
                        raise value
                    elif kind == "retry":
                        again(i, failed=True)
                        if attempts[i] > config.retries:
                            raise _failed(what, shards[i], attempts[i], value) from None
                        put_back(i)
                    else:
                        sync(i, shards[i].weight)
                        finished.add(i)
                        yield i, value
                for f in done & warming:
                    warming.discard(f)
                    try:
                        f.result()
                    except (BrokenProcessPool, _Retryable):
                        broken = True
                        failed_starts += 1
                        continue
                    ready += 1
                back: list[tuple[int, Any]] = []  # helpers' results, handed on below
                for f in sorted((f for f in done if f in futures), key=futures.__getitem__):
                    i = futures.pop(f)
                    try:
                        out = f.result()
                    except BrokenProcessPool:
                        broken = True
                        futures[f] = i  # sorted out with the others below
                        continue
                    except _Retryable as e:
                        again(i, failed=True)
                        if attempts[i] > config.retries:
                            raise _failed(what, shards[i], attempts[i], str(e)) from None
                        put_back(i)
                        continue
                    sync(i, shards[i].weight)
                    finished.add(i)
                    back.append((i, out))
                if broken:
                    assert pool is not None
                    _terminate(pool)
                    pool.shutdown(wait=True, cancel_futures=True)
                    pool, warming, ready = None, set(), 0 if with_here else helpers
                    if failed_starts > config.retries:
                        raise EngineError(f"{what}: helper processes died {failed_starts} "
                                          f"time(s) as they started ({_START_DEATH})")
                    left = sorted(set(futures.values()) - finished)
                    futures = {}
                    # the shards whose current attempt had started are the suspects (a helper
                    # died in one of them); if none had, all of them are, so this always ends
                    running = {i for i in left if started[i] == attempts[i] + 1}
                    suspects = running or set(left)
                    for i in left:
                        again(i, failed=i in suspects)
                    for i in sorted(suspects):
                        if attempts[i] > config.retries:
                            raise _failed(what, shards[i], attempts[i],
                                          "its worker process died (killed, or out of memory)"
                                          if running else "its worker process died before "
                                          f"it started the shard ({_START_DEATH})")
                    for i in reversed(left):
                        put_back(i)
                    broken = False
                else:
                    # the helpers that just finished get their next shards before the caller
                    # takes its time over their results
                    broken = hand_out()
                for i, out in back:  # read after the hand-out: the helpers work meanwhile
                    yield i, _received(out, what, shards[i])
            ok = True
    finally:
        stop.set()
        if pool is not None:
            if not ok or warming:
                # stopping, or helpers still starting that are of no use now: their processes
                # go at once
                _terminate(pool)
            # done: the helpers exit on their own while the caller writes its output
            pool.shutdown(wait=not ok, cancel_futures=True)
        if first_pool is not None:  # taken from the helpers started ahead, never used
            _end_pool(first_pool)
        if thread is not None:
            thread.join()  # it stops at its shard's next progress report
        # every result read (or the run stopped); a helper ending on its own writes none
        _remove_folder(results_dir)


def _warm_up(job: Job) -> bool:
    """A helper's first task: build its state, so it is handed shards only once it is ready."""
    try:
        _state(job)
    except HarnessError as e:
        raise portable(e) from None
    except Exception as e:  # noqa: BLE001 - reported, and the helper counted as not started
        raise _Retryable(f"{type(e).__name__}: {e}") from None
    return True
