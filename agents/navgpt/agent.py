"""The NavGPT (+NOT-FOUND) baseline (paper, Sec. 5 "Baseline Methods"; Zhou et al., 2024).

As NavGPT runs it (``nav_src/agent.py``, single-action mode with relative angles), adapted to
VLN-NF:

* at ``reset`` the ACTION PLANNER turns the instruction into a numbered plan (one LLM call;
  ``use_plan=False`` gives the instruction itself, NavGPT's ``load_instruction``);
* every observation is summarised per direction (``observation.summarise``): eight 45-degree
  directions relative to the agent's heading, each with a scene description (``observation``:
  NavGPT's one-sentence LLM summary of its nearest heading column's three captions, the
  perception cache's ``summaries`` kind, or the caption of its nearest level view), the
  objects within 3 m (from the detections, distance from the box's bottom edge) and the
  navigable viewpoints with heading, distance and FREE clearance where the cache has it;
* the navigator is NavGPT's ReAct loop, ``Thought / Action: action_maker / Action Input:
  "<viewpoint id>"``, with the past steps as a scratchpad (NavGPT's 7,000-character cap): the
  step that led here shows the full observation, earlier moves show the HISTORY summary made
  after them (one call after each move; ``use_history=False`` writes it from a template, as
  NavGPT's ``get_history``);
* it ends with ``Final Answer: Not found`` (NOT-FOUND) or ``Final Answer: Found`` (FOUND; the
  prompt allows it only when the target is visible). The agent grounds the object itself
  (``agents.grounding.ground``): the detection of this viewpoint (all 36 views) with the
  highest score among the labels the instruction names; the proposal its box matches
  (REVERIE's candidate box) is the grounded id.

Failure paths, each an event of its own kind in the step record, never a silent STOP:

* an unreadable answer: ``parse_error``, then (``retry``) the same prompt with the answer and
  the parser's error appended as its Observation, as NavGPT's ``handle_parsing_errors`` does;
* a viewpoint id that is not a candidate: ``invalid_viewpoint``; the agent stays where it is
  and is asked again with NavGPT's "not valid, agent not moved" message (``retry``);
* re-asks are bounded by ``max_iterations`` alone, as in NavGPT (its ``AgentExecutor`` feeds
  every parsing error back and counts it as an iteration); ``max_retries=N`` is this
  project's former per-step cap (after N re-asks in one step the agent gives up,
  ``Action.give_up``), off by default;
* ``max_iterations`` (NavGPT's default 10) caps the navigator calls of an episode, re-asks
  included, as LangChain's ``AgentExecutor`` counts them; the planner and history calls are
  outside the cap, as in NavGPT (no history call is made when no navigator call may follow).
  At the cap: ``iteration_cap`` and ``Action.give_up``.

``constrained=True`` makes every navigator call choice-constrained (``LLMRequest.choices``):
the allowed answers are ``Action: action_maker\\nAction Input: "<id>"`` for each candidate plus
``Final Answer: Found`` and ``Final Answer: Not found`` (only the two final answers once no move
is left), listed in the prompt too, so a weak local model always gives a valid action.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from agents.grounding import ground, object_id
from agents.navgpt.observation import (
    ViewpointSummary,
    scene_of,
    settle_observation,
    summarise,
)
from agents.navgpt.parser import AnswerError, Decision, parse_answer
from agents.navgpt.prompts import (
    EXPLORER_VERSION,
    HISTORY,
    NO_MOVES_LEFT,
    PLAN,
    STOP,
    allowed_answers,
    build_history_prompt,
    build_plan_prompt,
    explorer_system,
    explorer_user,
    format_observation,
    format_scene,
    initial_history,
    template_history,
    turn_description,
)
from agents.perception_memo import PerceptionMemo
from agents.react import format_scratchpad
from cache.llm import Message
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation


@dataclass(frozen=True)
class NavGPTConfig:
    """The NavGPT agent's options (``--set key=value``).

    max_iterations: navigator calls per episode, re-asks included (NavGPT's default 10).
    max_retries: re-asks per step after an unreadable answer or an invented viewpoint id,
        then the agent gives up (None, the default: no per-step cap, as NavGPT; the
        max_iterations cap bounds them).
    temperature: sampling temperature of every call (NavGPT: 0).
    constrained: choice-constrained navigator calls (see the module docstring), compared by
        choice_norm (per_char: log-likelihood per character, so short answers are not
        favoured; sum: lm-evaluation-harness acc).
    max_tokens / plan_max_tokens / history_max_tokens: answer lengths of the navigator, the
        planner and the history summariser.
    use_plan: ask the planner for an action plan (off, as NavGPT's ``load_instruction``: the
        instruction is the plan).
    use_history: ask the summariser after each move (off, as NavGPT's ``use_history_chain``:
        a template history, no call).
    use_free: show FREE's clearance per navigable viewpoint (off: NavGPT has no FREE; it is
        ROAM's contribution, whose explorer is NavGPT plus FREE).
    strict_ids: NavGPT's output parser: an action needs a 32-hex viewpoint id, and only a
        parse-able action beside a final answer is an error (off: any quoted id is read, and
        any action line beside a final answer is an error; for worlds of other ids).
    object_radius_m: objects farther than this (estimated) are not listed (NavGPT: 3 m).
    object_min_score: detections scoring below this are not listed as objects.
    max_scratchpad_chars: the scratchpad keeps its last this many characters (NavGPT: 7000).
    observation: a direction's scene description: ``summaries`` (NavGPT's: the one-sentence
        LLM summary of its nearest heading column's captions looking up, down and level, made
        once by ``harness precompute --kinds summaries``), ``nearest-caption`` (the caption of
        its nearest level view: this project's former rule), or ``auto`` (the default:
        ``summaries`` where the run's perception caches them for every scan it replays, else
        ``nearest-caption``; the replay settles it before the run id, so the manifest records
        the value that ran and, under ``inputs.settled``, that the data chose it; an agent
        built outside a replay takes the summaries an observation carries, else its captions).
    llm_backend / llm_model: override the run's --llm-backend / --llm-model for role "llm".
    """

    max_iterations: int = 10
    max_retries: int | None = None
    temperature: float = 0.0
    constrained: bool = False
    choice_norm: Literal["sum", "per_char"] = "per_char"
    max_tokens: int = 256
    plan_max_tokens: int = 256
    history_max_tokens: int = 256
    use_plan: bool = False
    use_history: bool = False
    use_free: bool = False
    strict_ids: bool = True
    object_radius_m: float = 3.0
    object_min_score: float = 0.5
    max_scratchpad_chars: int = 7000
    observation: Literal["auto", "summaries", "nearest-caption"] = "auto"
    llm_backend: str | None = None
    llm_model: str | None = None

    def __post_init__(self) -> None:
        for name in ("max_iterations", "max_tokens", "plan_max_tokens", "history_max_tokens",
                     "max_scratchpad_chars"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_retries is not None and self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {self.temperature}")
        if self.object_radius_m <= 0:
            raise ValueError(f"object_radius_m must be > 0, got {self.object_radius_m}")
        if not 0.0 <= self.object_min_score <= 1.0:
            raise ValueError(f"object_min_score must be in [0, 1], got {self.object_min_score}")


@dataclass
class _Step:
    """One past navigator answer in the scratchpad and the Observation shown after it: for a
    move, ``summary`` (the history made after it) once a later move supersedes it; for a
    refused answer, the error message."""

    answer: str
    move: bool
    note: str = ""
    summary: str | None = None


#: This process's summaries and their text (``agents.perception_memo``).
_SEEN: PerceptionMemo[tuple[ViewpointSummary, str]] = PerceptionMemo()


def _summary(obs: Observation, height: float, radius_m: float, min_score: float,
             use_free: bool, scene: str) -> tuple[ViewpointSummary, str]:
    summary = summarise(obs, height, radius_m=radius_m, min_score=min_score, use_free=use_free,
                        scene=scene)
    return summary, format_observation(summary)


def _scene(config: NavGPTConfig, obs: Observation) -> str:
    """Where this observation's scene descriptions come from (``observation``; ``auto`` is
    settled by a replay, and by what the observation carries elsewhere)."""
    return scene_of(config.observation, obs.perception)


def _strip_plan(text: str) -> str:
    text = text.strip()
    if text.lower().startswith("action plan:"):
        text = text[len("action plan:"):].strip()
    return text


class NavGPTAgent:
    def __init__(self, context: AgentContext) -> None:
        self.context = context
        self.config: NavGPTConfig = context.config
        self.llm = context.model("llm")
        self.spec: EpisodeSpec | None = None
        self.plan = ""
        self.history: list[str] = []
        self.steps: list[_Step] = []
        self.calls = 0
        self._moved: tuple[float, str] | None = None  # (heading before the move, target)

    # ---- model calls ---------------------------------------------------------------------

    def _options(self, max_tokens: int, version: str) -> dict[str, object]:
        return {"prompt_version": version, "max_tokens": max_tokens,
                "temperature": self.config.temperature, "seed": self.context.seed}

    def reset(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.history, self.steps, self.calls, self._moved = [], [], 0, None
        self.plan = spec.instruction
        if self.config.use_plan:
            answer = self.llm.chat(Message.user(build_plan_prompt(spec.instruction)),
                                   **self._options(self.config.plan_max_tokens, PLAN.version))
            plan = _strip_plan(answer.text)
            if plan:
                self.plan = plan
            else:
                self.context.log.event("parse_error", "empty action plan: the instruction is "
                                                      "used as the plan")

    def _update_history(self, obs: Observation, summary: ViewpointSummary) -> None:
        assert self._moved is not None
        old_heading, target = self._moved
        action = turn_description(old_heading, math.degrees(obs.heading), target)
        fallback = template_history(self.history[-1], action, summary)
        text = fallback
        if self.config.use_history:
            observation = (f'Current viewpoint "{summary.viewpoint}": Scene from the viewpoint: '
                           f"{format_scene(summary)}")
            answer = self.llm.chat(
                Message.user(build_history_prompt(self.history[-1], action, observation)),
                **self._options(self.config.history_max_tokens, HISTORY.version))
            text = answer.text.strip()
            if not text:
                self.context.log.event("parse_error", "empty history summary: the template "
                                                      "history is used")
                text = fallback
        self.history.append(text)
        for step in reversed(self.steps):
            if step.move:
                step.summary = text
                break
        self._moved = None

    def _scratchpad(self, current: str) -> str:
        last_move = max((i for i, s in enumerate(self.steps) if s.move), default=-1)
        entries = []
        for i, s in enumerate(self.steps):
            if s.move:
                shown = current if i == last_move else (s.summary or "")
            else:
                shown = s.note
            entries.append((s.answer, shown))
        return format_scratchpad(entries, self.config.max_scratchpad_chars)

    def _ask(self, obs: Observation, current: str) -> str:
        assert self.spec is not None
        can_move = obs.steps_left > 0
        moved = any(s.move for s in self.steps)
        choices = (allowed_answers([c.viewpoint for c in obs.candidates], can_move)
                   if self.config.constrained else ())
        user = explorer_user(self.spec.instruction, self.plan,
                             self.history[0] if moved else current, self._scratchpad(current),
                             choices=choices, note="" if can_move else NO_MOVES_LEFT)
        options = self._options(self.config.max_tokens, EXPLORER_VERSION)
        if self.config.constrained:
            options["choices"] = choices
            options["choice_norm"] = self.config.choice_norm
        else:
            options["stop"] = STOP
        answer = self.llm.chat([Message.system(explorer_system(self.config.use_free)),
                                Message.user(user)], **options)
        return answer.text

    # ---- the step ------------------------------------------------------------------------

    def act(self, observation: Observation) -> Action:
        if self.spec is None:
            raise RuntimeError("act() before reset()")
        log = self.context.log
        height = self.context.graph(observation.scan).height(observation.viewpoint)
        radius, min_score = self.config.object_radius_m, self.config.object_min_score
        # what summarise reads besides the perception
        use_free, scene = self.config.use_free, _scene(self.config, observation)
        args = (observation.viewpoint, observation.heading, observation.candidates, height,
                radius, min_score, use_free, scene)
        summary, current = _SEEN.get(observation.perception, args,
                                     lambda: _summary(observation, height, radius, min_score,
                                                      use_free, scene))
        log.observation(current)
        if not self.history:
            self.history.append(initial_history(summary))
        elif self._moved is not None and self.calls < self.config.max_iterations:
            self._update_history(observation, summary)  # not when no navigator call follows
        candidates = [c.viewpoint for c in observation.candidates]
        retries = 0
        while True:
            if self.calls >= self.config.max_iterations:
                log.event("iteration_cap", f"{self.calls} navigator calls made, the cap is "
                                           f"max_iterations={self.config.max_iterations}")
                log.parsed("give_up")
                return Action.give_up()
            text = self._ask(observation, current)
            self.calls += 1
            cap = self.config.max_retries
            out_of_retries = cap is not None and retries >= cap
            tail = "; no re-ask left, the agent gives up" if out_of_retries else ""
            try:
                decision: Decision | None = parse_answer(text, strict=self.config.strict_ids)
            except AnswerError as e:
                decision = None
                log.event("parse_error", e.reason + tail)
                self.steps.append(_Step(text, move=False, note=e.reason))
            if decision is not None and decision.kind == "move" \
                    and decision.viewpoint not in candidates:
                log.event("invalid_viewpoint", f"{decision.viewpoint!r} is not a navigable "
                                               f"viewpoint here; the agent stays{tail}")
                self.steps.append(_Step(text, move=False, note=(
                    f"ViewpointID '{decision.viewpoint}' is not valid, agent not moved. Do not "
                    "invent viewpoint IDs. The navigable viewpoints you can choose from the "
                    f"current viewpoint are: {candidates}.")))
                decision = None
            if decision is None:
                if out_of_retries:
                    log.parsed("give_up")
                    return Action.give_up()
                retries += 1
                log.event("retry", f"asking again ({retries}{'' if cap is None else f'/{cap}'}) "
                                   "with the error as the observation")
                continue
            return self._finish(decision, text, observation)

    def _finish(self, decision: Decision, text: str, obs: Observation) -> Action:
        log = self.context.log
        assert self.spec is not None
        if decision.kind == "move":
            assert decision.viewpoint is not None
            self.steps.append(_Step(text, move=True))
            self._moved = (math.degrees(obs.heading), decision.viewpoint)
            log.parsed(decision.describe())
            log.event("ok", f'move to "{decision.viewpoint}"')
            return Action.move(decision.viewpoint)
        if decision.kind == "not_found":
            log.parsed("not_found")
            log.event("ok", "NOT-FOUND")
            return Action.not_found()
        best = ground(obs.perception, self.spec.instruction)
        obj = object_id(obs.perception, best)
        log.parsed(f"found {obj or '-'}")
        log.event("ok", "FOUND, no detection of a label the instruction names: no object "
                        "grounded" if best is None else
                  f"FOUND, grounded {best.label!r} (score {best.score:.2f}, view {best.view}) "
                  f"as object {obj or '-'}")
        return Action.found(obj)


def _settle(config: NavGPTConfig, cached: frozenset[str]) -> NavGPTConfig:
    """``observation=auto``: the summaries where the run's perception caches them for every
    scan it replays, else the nearest caption (``settle_observation``)."""
    settled: NavGPTConfig = settle_observation(config, cached, "navgpt")
    return settled


@agent("navgpt", config=NavGPTConfig, models=("llm",), perception=True, settle=_settle)
def make_navgpt(context: AgentContext) -> NavGPTAgent:
    return NavGPTAgent(context)
