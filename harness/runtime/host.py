"""The harness's side of the agent seam: the host that serves an agent's handles.

A ``Session`` is one run's host in the harness's process. It owns what an agent must never
hold: the model recorders (``harness.runtime.trace.ModelRecorder``, over the cached LLMs), the memo
store (``harness.core.agent_memo.MemoStore``) and the pointer to the current episode's trace. It is
attached under a token (``harness.runtime.agent_api.attach_host``); the agent gets handles that carry
only that token (``handles``, ``step_log``, ``memo``), so the object graph an agent can walk
from what it was given ends at integers and strings. An isolated agent's process gets the same
handles, attached to a channel that forwards each call here (``harness.runtime.isolate``).

``Session.salt`` keys the episode handles of the run (``harness.runtime.agent_api.episode_handle``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from harness.core.canonical import canonical_hash
from harness.core.errors import HarnessError
from harness.runtime.agent_api import (
    AgentContext,
    AgentMemo,
    ModelHandle,
    NavGraphs,
    StepLog,
    attach_host,
    detach_host,
)
from harness.runtime.trace import ModelRecorder, TraceRef

if TYPE_CHECKING:
    from cache.llm import CachedLLM, LLMResponse, Message
    from harness.core.agent_memo import MemoStore

#: The salt of a session made without one (tests, training loops): handles are still keyed
#: hashes, stable across processes.
DEFAULT_SALT = "vlnnf-episode-handle"


def run_salt(data_version: str, split: str, seed: int, key: str) -> str:
    """The salt of a replay's episode handles: a hash of the cache root's secret ``key``
    (``harness.core.secret.handle_key``: without it, a salt of public values could be inverted
    over the public dataset's ids), the world's data version, the split and the run seed. Not
    of the agent's config, so that every variant of an agent (ROAM's tau sweep, its ablations)
    knows an episode by the same handle and shares its memo entries."""
    return canonical_hash({"purpose": "episode-handle", "key": key, "data": data_version,
                           "split": split, "seed": seed})


class Session:
    """One run's host: answers model calls, memo reads and writes, and step-log lines.

    llms: role -> the cached LLM that answers it. memo: the memo store (None: memos off).
    salt: the run's handle salt (``run_salt``).
    """

    def __init__(self, llms: Mapping[str, CachedLLM] | None = None,
                 memo: MemoStore | None = None, salt: str = DEFAULT_SALT) -> None:
        self.trace = TraceRef()
        self.recorders = {role: ModelRecorder(role, llm, self.trace)
                          for role, llm in (llms or {}).items()}
        self.store = memo
        self.salt = salt
        #: the agent's navigation graphs: the runtime adds each episode's scan before it starts
        self.graphs = NavGraphs()
        self.token = attach_host(self)

    # ---- what the agent is given ----

    def handles(self) -> dict[str, ModelHandle]:
        """role -> the agent's ``ModelHandle`` of that role."""
        return {role: ModelHandle(role, r.backend, r.model, self.token)
                for role, r in self.recorders.items()}

    def step_log(self) -> StepLog:
        return StepLog(self.token)

    def memo(self) -> AgentMemo | None:
        return AgentMemo(self.token) if self.store is not None else None

    def context(self, *, max_steps: int, seed: int = 0, config: Any = None,
                checkpoints: Path | None = None) -> AgentContext:
        """The context an agent factory gets from this session: its graphs, handles, step
        log and memo, with the run's budget, seed, config and checkpoints folder."""
        extra = {"config": config} if config is not None else {}
        return AgentContext(graph=self.graphs, max_steps=max_steps, seed=seed,
                            models=self.handles(), log=self.step_log(),
                            checkpoints=checkpoints, memo=self.memo(), **extra)

    # ---- the Host protocol ----

    def chat(self, role: str, messages: tuple[Message, ...], options: dict[str, Any]
             ) -> LLMResponse:
        try:
            recorder = self.recorders[role]
        except KeyError:
            raise HarnessError(f"this agent has no model role {role!r} (roles: "
                               f"{', '.join(self.recorders) or 'none'})") from None
        # The agent is not told how its answer was obtained: whether a prompt was asked
        # before (a hit) would let one episode leave a mark another reads, and when it was
        # computed would date it. The run's records keep both (calls.parquet).
        return dataclasses.replace(recorder.chat(messages, **options), cache="off",
                                   created=0.0, latency_s=0.0)

    def memo_get(self, name: str, scan: str, key: Any, scope: str | None = None) -> Any | None:
        return self.store.get(name, scan, key, scope) if self.store is not None else None

    def memo_put(self, name: str, scan: str, key: Any, value: Any,
                 scope: str | None = None) -> None:
        if self.store is not None:
            self.store.put(name, scan, key, value, scope)

    def log(self, method: str, args: tuple[str, ...]) -> None:
        if method not in ("event", "parsed", "observation"):
            raise HarnessError(f"unknown step-log method {method!r}")
        getattr(self.trace, method)(*args)

    def close(self) -> None:
        """Detach: the agent's handles stop working."""
        detach_host(self.token)
