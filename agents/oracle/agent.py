"""The oracle agent: follows the reference reach + exploration path, then decides correctly.

It is a built-in check of the metrics: on every evaluable episode its Reach SR and
Reach&Decision SR are 100% and its REV-SPL equals the reference coverage. It is the one agent
registered ``privileged``: its context holds the episodes (labels included) and references.
"""

from __future__ import annotations

from harness.runtime.agent_api import AgentContext, EpisodeSpec, PrivilegedContext, agent
from harness.runtime.env import Action, Observation
from harness.world.types import Decision, Episode


class OracleAgent:
    def __init__(self, context: PrivilegedContext) -> None:
        assert context.episode is not None and context.reference is not None
        self.context = context
        self.plan: list[str] = []
        self.episode: Episode | None = None

    def reset(self, spec: EpisodeSpec) -> None:
        assert self.context.episode is not None and self.context.reference is not None
        episode = self.context.episode(spec.handle)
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


@agent("oracle", privileged=True)
def make_oracle(context: AgentContext) -> OracleAgent:
    if not isinstance(context, PrivilegedContext):
        raise TypeError("the oracle needs a PrivilegedContext")
    return OracleAgent(context)
