"""The oracle agent: follows the reference reach + exploration path, then decides correctly.

It is a built-in check of the metrics: on every evaluable episode its Reach SR and
Reach&Decision SR are 100% and its REV-SPL equals the reference coverage.
"""

from __future__ import annotations

from typing import Any

from agents.base import AgentContext, agent
from harness.env import Action, Observation
from harness.world.types import Decision, Episode


class OracleAgent:
    def __init__(self, context: AgentContext) -> None:
        self.context = context
        self.plan: list[str] = []
        self.episode: Episode | None = None

    def reset(self, episode: Episode) -> None:
        ref = self.context.reference(episode)
        walk = list(ref.reach_path) + list(ref.explore_path[1:])
        self.plan = walk[1:]
        self.episode = episode

    def act(self, observation: Observation) -> Action:
        assert self.episode is not None, "act() before reset()"
        if self.plan:
            return Action.move(self.plan.pop(0))
        if self.episode.label is Decision.FOUND:
            return Action.found(self.episode.obj_id)
        return Action.not_found()


@agent("oracle")
def make_oracle(context: AgentContext, **_: Any) -> OracleAgent:
    return OracleAgent(context)
