"""Agents for the seam tests, importable by a subprocess (``PYTHONPATH=tests``)."""

from __future__ import annotations

import time
from typing import Any

from agents.random.agent import RandomAgent, RandomConfig
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation

CONTEXTS: list[Any] = []


class SlowRandom(RandomAgent):
    """The random walk, slowed down so that a test can kill a run mid-way."""

    def act(self, observation: Observation) -> Action:
        time.sleep(0.01)
        return super().act(observation)


@agent("test-slow-random", config=RandomConfig)
def make_slow(context: AgentContext) -> SlowRandom:
    return SlowRandom(context)


class ContextProbe:
    """Keeps every argument it is given, to check what an agent can reach."""

    def __init__(self, context: AgentContext) -> None:
        CONTEXTS.append(context)

    def reset(self, spec: EpisodeSpec) -> None:
        CONTEXTS.append(spec)

    def act(self, observation: Observation) -> Action:
        CONTEXTS.append(observation)
        return Action.not_found()


@agent("test-context-probe")
def make_probe(context: AgentContext) -> ContextProbe:
    return ContextProbe(context)
