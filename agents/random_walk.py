"""The random agent: a seeded random walk that stops at random with a random decision.

Per-episode randomness comes from sha256(seed, instr_id), so a run is reproducible and an
episode's walk does not depend on which other episodes ran before it.
"""

from __future__ import annotations

import hashlib
import random

from agents.base import AgentContext, agent
from harness.env import Action, Observation
from harness.world.types import Episode


class RandomAgent:
    def __init__(self, context: AgentContext, stop_prob: float) -> None:
        if not 0.0 < stop_prob <= 1.0:
            raise ValueError(f"stop_prob must be in (0, 1], got {stop_prob}")
        self.seed = context.seed
        self.stop_prob = stop_prob
        self.rng = random.Random(0)

    def reset(self, episode: Episode) -> None:
        digest = hashlib.sha256(f"{self.seed}:{episode.instr_id}".encode()).digest()
        self.rng = random.Random(int.from_bytes(digest[:8], "big"))

    def act(self, observation: Observation) -> Action:
        stop = observation.step > 0 and self.rng.random() < self.stop_prob
        if stop or not observation.candidates or observation.steps_left <= 0:
            return Action.found() if self.rng.random() < 0.5 else Action.not_found()
        return Action.move(self.rng.choice(observation.candidates).viewpoint)


@agent("random")
def make_random(context: AgentContext, stop_prob: float = 0.1) -> RandomAgent:
    return RandomAgent(context, stop_prob=stop_prob)
