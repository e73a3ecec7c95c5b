"""ROAM, Room-Object Aware Movement (paper, Sec. 4): the paper's own method.

A two-stage hybrid:

* at ``reset`` the **Room-Object Extractor** (``extractor``) reads the target room type and the
  target object off the instruction (one recorded LLM call, re-asks and a recorded fallback);
* **stage 1, the room navigator** (``navigator``): DUET trained on reach paths only (``harness
  train roam-navigator``), run from the start until it stops -- it was trained to stop at the
  room entry -- or its budget of ``navigator_steps`` moves ends. No room label and no oracle
  hand-off: the agent never knows whether it is in the target room. The hand-off is an ``ok``
  event of that step, ``hand-off to the in-room explorer at step k (<viewpoint>): <cause>``,
  cause ``the room navigator stopped`` or ``the room navigator's budget ... ended``
  (by default a spent budget ends the episode there, without a decision, as the appendix
  says; ``navigator_budget_handoff=true`` hands off anyway).
  **The hand-off rule.** The paper hands off when the agent reaches the target room, "r(v_t)
  = r*", which a non-oracle agent cannot test. The navigator was trained to stop at the room
  entry, so its STOP is read as its claim that r(v_t) = r*: the explorer takes over at the
  viewpoint where the navigator stops. This reading is the project's, stated here.
* **stage 2, the in-room explorer** (``explorer``): NavGPT's loop with the paper's explorer
  prompt and FREE's clearance per candidate: FOUND once the detector's D >= tau (the prompt
  does not show D unless ``show_confidence``); NOT-FOUND on the explorer's evidence-backed
  stop, frontier exhaustion or the exploration budget.

``stages="single"`` runs the explorer from the start (the paper's ablation (1)); ``use_free``
switches FREE (ablation (2)). The shipped ablation configs are ``agents/roam/configs/``.
"""

from __future__ import annotations

from typing import Literal

from agents.navgpt.observation import settle_observation
from agents.roam.config import ROAMConfig
from agents.roam.explorer import Explorer
from agents.roam.extractor import Extraction, extract
from agents.roam.navigator import RoomNavigator, navigator_artifacts, navigator_files
from agents.roam.navigator_memo import load_navigator
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation


class ROAMAgent:
    """ROAM for one run. ``navigator``: the stage-1 policy (default: the DUET room navigator
    the config names, loaded once per run; none for ``stages="single"``)."""

    def __init__(self, context: AgentContext, navigator: RoomNavigator | None = None) -> None:
        self.context = context
        self.config: ROAMConfig = context.config
        self.llm = context.model("llm")
        if navigator is None and self.config.stages == "two":
            navigator = load_navigator(context)
        self.navigator = navigator
        self.explorer = Explorer(context)
        self.spec: EpisodeSpec | None = None
        self.extraction: Extraction | None = None
        self.stage: Literal["navigate", "explore"] = "explore"
        self.nav_moves = 0
        self.trajectory: list[str] = []

    def reset(self, spec: EpisodeSpec) -> None:
        cfg = self.config
        self.spec = spec
        self.explorer.reset()
        self.trajectory = []
        self.nav_moves = 0
        self.extraction = extract(self.llm, self.context.log, spec.instruction,
                                  retries=cfg.extractor_retries,
                                  max_tokens=cfg.extractor_max_tokens,
                                  temperature=cfg.temperature, seed=self.context.seed)
        if cfg.stages == "two":
            assert self.navigator is not None
            self.navigator.reset(spec)
            self.stage = "navigate"
        else:
            self.stage = "explore"
            self.context.log.event("ok", "single stage: the in-room explorer runs from the "
                                         "start (no room navigator)")

    def act(self, observation: Observation) -> Action:
        if self.spec is None or self.extraction is None:
            raise RuntimeError("act() before reset()")
        if not self.trajectory or self.trajectory[-1] != observation.viewpoint:
            self.trajectory.append(observation.viewpoint)
        if self.stage == "navigate":
            action = self._navigate(observation)
            if action is not None:
                return action
        if self.explorer.state is None:
            before = list(dict.fromkeys(self.trajectory[:-1]))
            self.explorer.start(self.spec, self.extraction, observation, before)
        return self.explorer.act(observation, set(self.trajectory))

    def _navigate(self, obs: Observation) -> Action | None:
        """A stage-1 move, a hand-off (None: the explorer acts on this observation), or the end
        of an episode whose navigator ran out of budget (``navigator_budget_handoff=false``)."""
        cfg, log = self.config, self.context.log
        assert self.navigator is not None
        cause = None
        if self.nav_moves >= cfg.navigator_steps:
            cause = (f"the room navigator's budget of {cfg.navigator_steps} moves ended "
                     "before it stopped")
        elif obs.steps_left <= 0:
            cause = f"the episode's step budget ended during navigation ({obs.step} moves)"
        else:
            step = self.navigator.act(obs)
            if step.kind == "move":
                assert step.viewpoint is not None
                log.parsed(f'navigator: move "{step.viewpoint}"')
                log.event("ok", f"room navigator: move to {step.viewpoint}"
                                + (f" ({step.detail})" if step.detail else ""))
                self.nav_moves += 1
                return Action.move(step.viewpoint)
            cause = "the room navigator stopped" + (f" ({step.detail})" if step.detail else "")
        budget = not cause.startswith("the room navigator stopped")
        if budget and not cfg.navigator_budget_handoff:
            self.navigator.finish()  # stage 1 is over either way: its memo entry is written
            log.parsed("give_up")
            log.event("budget", f"{cause}; navigator_budget_handoff=false: the episode ends "
                                "without a decision")
            return Action.give_up()
        log.event("ok", f"hand-off to the in-room explorer at step {obs.step} "
                        f"({obs.viewpoint}): {cause}")
        self.stage = "explore"
        self.navigator.finish()
        return None


def _settle(config: ROAMConfig, cached: frozenset[str]) -> ROAMConfig:
    """``observation=auto``: NavGPT's summaries where the run's perception caches them for
    every scan it replays, else the nearest caption (``settle_observation``)."""
    settled: ROAMConfig = settle_observation(config, cached, "roam")
    return settled


@agent("roam", config=ROAMConfig, models=("llm",), perception=True,
       artifacts=navigator_artifacts, artifact_files=navigator_files, settle=_settle)
def make_roam(context: AgentContext) -> ROAMAgent:
    return ROAMAgent(context)
