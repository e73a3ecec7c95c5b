"""The Ray engine: one Ray task per shard on a running cluster or a local one (``ray`` is
optional: ``pip install 'vln-nf-harness[ray]'``). See ``harness.engine`` for the seam."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any

from harness.core.errors import HarnessError
from harness.engine.base import (
    EngineConfig,
    EngineError,
    Job,
    Progress,
    Shard,
    _failed,
    _Retryable,
    portable,
    run_shard,
)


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
