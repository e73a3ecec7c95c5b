"""The one agent interface, and the registry of agent factories by name.

An agent is anything with ``reset(episode)`` and ``act(observation) -> Action`` (habitat-lab's
shape). Each agent module registers a factory with ``@agent("name")``; the factory receives an
``AgentContext`` (what the world offers the agent: scans, the reference paths, the step budget,
the run seed) plus keyword arguments, and those keyword arguments are written into the run
manifest so a run can be rebuilt exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from harness.env import Action, Observation
from harness.registry import Registry
from harness.world.types import Episode, Scan


@runtime_checkable
class Agent(Protocol):
    def reset(self, episode: Episode) -> None: ...

    def act(self, observation: Observation) -> Action: ...


@dataclass(frozen=True)
class AgentContext:
    """What an agent factory may use.

    scan: scan id -> Scan (the world's lazy loader).
    reference: episode -> its reference paths (``harness.reference.Reference``); only oracle
        agents may use it, since the reference is never exposed to a real agent.
    max_steps: the run's step budget.
    seed: the run seed; agents derive per-episode randomness from (seed, instr_id).
    llm: opens the run's cached LLM (``cache.llm.CachedLLM``) on first call; agents record each
        call's event and hand them over through an optional ``take_events()`` method.
    """

    scan: Callable[[str], Scan]
    reference: Callable[[Episode], Any]
    max_steps: int
    seed: int
    llm: Callable[[], Any] | None = None


AgentFactory = Callable[..., Agent]
# The modules that register agents are imported on first lookup, so the registry is complete.
AGENTS: Registry[AgentFactory] = Registry("agent",
                                          modules=("agents.oracle", "agents.random_walk"))


def agent(name: str) -> Callable[[AgentFactory], AgentFactory]:
    """Register an agent factory under ``name``."""
    return AGENTS.register(name)


def agent_names() -> list[str]:
    return AGENTS.names()


def make_agent(name: str, context: AgentContext, **kwargs: Any) -> Agent:
    return AGENTS.get(name)(context, **kwargs)
