"""Where the shards of a precompute or a replay run: the engine seam.

Both commands cut their work by scan (precompute: one scan per shard; replay: chunks of one
scan's episodes) and hand the shards to an engine, which yields each shard's result as the shard
finishes. The caller puts results back in its own order, so the output never depends on the
engine or on the worker count.

A ``Job`` is picklable and names module-level functions: ``setup(*setup_args)`` builds a
process's expensive state once (world, agent, backend; cached per process by ``Job.key``), and
``run(state, payload, report)`` computes one shard (``report(n)`` counts progress units).

Engines:

- ``local``: ``workers`` processes (``concurrent.futures``, spawned); when the caller hands
  over its own state (``run_shards(here=...)``: replay and precompute do), this process is one
  of them, so ``--workers 2`` spawns one helper and the work starts at once. Every worker
  takes the next shard when it is free; progress is counted inside shards. The helpers can be
  started before the job is known (``start_helpers``): they load their libraries while the
  caller still reads its inputs, and ``run_shards(helpers=...)`` hands them the job.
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

from collections.abc import Iterator, Sequence
from typing import Any

from harness.engine.base import (
    _ABSENT,
    DEFAULT_RETRIES,
    ENGINES,
    RESULT_FILE_BYTES,
    THREAD_VARS,
    EngineConfig,
    EngineError,
    Job,
    Progress,
    Shard,
    local_threads,
    portable,
    run_shard,
    thread_env,
)
from harness.engine.local import Helpers, _run_inline, _run_local, start_helpers, worth_a_helper
from harness.engine.ray import _run_ray, check_reachable, ray_connect

__all__ = [
    "DEFAULT_RETRIES", "ENGINES", "EngineConfig", "EngineError", "Helpers", "Job", "Progress",
    "RESULT_FILE_BYTES", "Shard", "THREAD_VARS", "check_reachable", "local_threads", "portable",
    "ray_connect", "run_shard", "run_shards", "start_helpers", "thread_env", "worth_a_helper",
]


def run_shards(job: Job, shards: Sequence[Shard], config: EngineConfig,
               on_progress: Progress | None = None, what: str = "run",
               here: Any = _ABSENT, helpers: Helpers | None = None
               ) -> Iterator[tuple[int, Any]]:
    """(index into ``shards``, result) of every shard, as shards finish. ``what`` names the run
    in errors (``replay RUN``, ``precompute``). ``on_progress(n)`` gets progress units (each
    shard's ``weight`` in all; a negative n takes back a failed attempt's).

    ``here``: the state ``job.setup`` would build, already built in this process (the caller's
    world, agent, backend). Given, the local engine runs shards in this process too: one
    worker alone runs them all here, and N workers are this process plus N - 1 spawned
    helpers. A shard that kills its process (``os._exit``, out of memory) then kills the
    caller when it runs here, as with one worker; without ``here`` every shard of N >= 2
    workers runs in a helper process.

    ``helpers``: local helpers started ahead (``start_helpers``); the run takes them when
    they fit it, and ends them when it does not."""
    with_here = here is not _ABSENT
    inline = config.in_process or (with_here and min(config.workers or 1, len(shards)) == 1)
    if helpers is not None and (not shards or config.name == "ray" or inline):
        helpers.close()  # only a local run of several workers takes them
    if not shards:
        return iter(())
    progress = on_progress or (lambda n: None)
    if config.name == "ray":
        return _run_ray(job, shards, config, progress, what)
    if inline:
        return _run_inline(job, shards, config, progress, what, here, with_here)
    return _run_local(job, shards, config, progress, what, here, with_here, helpers)
