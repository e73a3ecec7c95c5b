"""Precompute workers run their numeric libraries on cores // workers threads: the count is in
the environment they are spawned with, since OpenBLAS and OpenMP read it when they load (before
any code of the worker runs), and two workers with one thread per core each oversubscribe."""

from __future__ import annotations

import os

import pytest
import thread_jobs

from harness.engine import THREAD_VARS, EngineConfig, Job, Shard, run_shards, thread_env


def test_local_workers_start_with_the_thread_count() -> None:
    pytest.importorskip("threadpoolctl")
    before = {k: os.environ.get(k) for k in THREAD_VARS}
    job = Job(thread_jobs.setup, (), thread_jobs.run, env=thread_env(1))
    out = dict(run_shards(job, [Shard(f"s{i}", i) for i in range(2)], EngineConfig(workers=2)))
    libs = [lib for res in out.values() for lib in res]
    assert libs, "no BLAS/OpenMP library found in the workers"
    assert all(n == 1 for _, n in libs), libs
    assert {k: os.environ.get(k) for k in THREAD_VARS} == before  # the parent's is restored


def test_thread_env() -> None:
    assert dict(thread_env(3)) == {k: "3" for k in THREAD_VARS}
    assert thread_env(None) == ()
