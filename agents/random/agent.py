"""The random agent: a seeded random walk that stops at random with a random decision.

Per-episode randomness comes from sha256 of the run seed and what the episode is (scan, start,
heading, instruction), so a run is reproducible, an episode's walk does not depend on which other
episodes ran before it, and renaming or reordering a dataset changes no walk.
"""

from __future__ import annotations

import hashlib
import random
from dataclasses import dataclass

from harness.core.canonical import canonical_json
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation


@dataclass(frozen=True)
class RandomConfig:
    """stop_prob: chance of stopping at each step after the first, in (0, 1]."""

    stop_prob: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 < self.stop_prob <= 1.0:
            raise ValueError(f"stop_prob must be in (0, 1], got {self.stop_prob}")


class RandomAgent:
    def __init__(self, context: AgentContext) -> None:
        self.seed = context.seed
        self.stop_prob = context.config.stop_prob
        self.rng = random.Random(0)

    def reset(self, spec: EpisodeSpec) -> None:
        what = canonical_json([self.seed, spec.scan, spec.start, spec.heading, spec.instruction])
        digest = hashlib.sha256(what.encode()).digest()
        self.rng = random.Random(int.from_bytes(digest[:8], "big"))

    def act(self, observation: Observation) -> Action:
        stop = observation.step > 0 and self.rng.random() < self.stop_prob
        if stop or not observation.candidates or observation.steps_left <= 0:
            return Action.found() if self.rng.random() < 0.5 else Action.not_found()
        return Action.move(self.rng.choice(observation.candidates).viewpoint)


@agent("random", config=RandomConfig)
def make_random(context: AgentContext) -> RandomAgent:
    return RandomAgent(context)
