"""Stage 2, the In-Room Explorer (paper, Sec. 4.2): NavGPT's ReAct loop with the paper's
explorer prompt, FREE's clearance per candidate and the detector's confidence for the target.

Each explorer step, in this order (each end recorded as its own event):

1. **FOUND** as soon as D(v_t, o') >= tau (``tau``, default 0.75): the best detection of the
   target's label over the 36 views; the proposal its box matches (REVERIE's candidate box)
   is the grounded object. No model call. Event ``ok`` ``FOUND: D(...) = ... >= tau ...``.
2. **NOT-FOUND, exploration budget**: the explorer has made ``explore_budget`` moves, or the
   episode's step budget is spent. Event ``budget``.
3. **NOT-FOUND, frontier exhaustion**: no candidate of this viewpoint is unvisited. Event ``ok``
   ``NOT-FOUND: frontier exhausted ...``.
4. otherwise the LLM is asked; it moves (``action_maker``) or stops with ``Final Answer: Not
   found!``, the evidence-backed stop (event ``ok`` ``NOT-FOUND: the explorer's evidence-backed
   stop``).

Failure paths as NavGPT's (``agents/navgpt``): an unreadable answer is ``parse_error`` then a
re-ask (``retry``) with the parser's error as the Observation; an invented viewpoint id is
``invalid_viewpoint`` (the agent stays) then a re-ask; a ``Final Answer: Found`` the detector
does not confirm is refused the same way (``parse_error``: FOUND is the detector's decision);
``max_retries`` re-asks per step, then ``give_up``; ``max_iterations`` explorer calls per
episode, then ``iteration_cap`` and ``give_up``.

The target's label is resolved once, at the explorer's first observation: the extracted
object on the detection vocabulary (``observation.target_label``); an object outside it, or no
object (the extractor's fallback), falls back to the label the instruction names
(``extractor.fallback_label``), recorded; with none, D is unavailable (recorded), so the
explorer can only end with NOT-FOUND. FREE is decided at the same moment: shown when
``use_free`` and the hand-off viewpoint has FREE in the cache; ``use_free`` without FREE in the
cache runs the no-FREE prompt and says why in every observation (recorded once).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from agents.navgpt.observation import scene_of
from agents.perception_memo import PerceptionMemo
from agents.react import format_scratchpad
from agents.roam.config import ROAMConfig
from agents.roam.extractor import Extraction, fallback_label
from agents.roam.observation import (
    best_detection,
    describe,
    detections_status,
    free_status,
    target_label,
)
from agents.roam.parser import AnswerError, Decision, parse_answer
from agents.roam.prompts import (
    STOP,
    ObservationText,
    action_plan,
    allowed_answers,
    build_explorer_prompt,
    explorer_version,
    format_observation,
    visited_summary,
)
from cache.llm import Message
from harness.runtime.agent_api import AgentContext, EpisodeSpec
from harness.runtime.env import Action, Observation

#: This process's observation texts (``agents.perception_memo``).
_SEEN: PerceptionMemo[tuple[ObservationText, str]] = PerceptionMemo()


def _described(obs: Observation, height: float, shown: dict[str, Any]
               ) -> tuple[ObservationText, str]:
    text = describe(obs, height, **shown)
    return text, format_observation(text)


@dataclass
class _Step:
    """One past explorer answer and the Observation shown after it: for a move, the summary
    of where it led once a later move supersedes it; for a refused answer, the error note."""

    answer: str
    move: bool
    note: str = ""
    summary: str | None = None


@dataclass
class ExplorerState:
    """One episode's explorer: what it resolved at its start and what it has done."""

    plan: str
    label: str | None
    label_note: str | None
    free_shown: bool
    free_note: str | None
    init_observation: str = ""
    steps: list[_Step] = field(default_factory=list)
    moves: int = 0
    started_at: int = 0


class Explorer:
    """The in-room explorer of one agent; ``start`` it at the hand-off, then ``act``."""

    def __init__(self, context: AgentContext) -> None:
        self.context = context
        self.config: ROAMConfig = context.config
        self.llm = context.model("llm")
        self.state: ExplorerState | None = None
        self.calls = 0  # explorer calls this episode (the iteration cap counts them)

    def reset(self) -> None:
        self.state, self.calls = None, 0

    # ---- the explorer's start ------------------------------------------------------------

    def start(self, spec: EpisodeSpec, extraction: Extraction, obs: Observation,
              before: Sequence[str] = ()) -> None:
        """Resolve the target's label and the FREE mode at the first explorer observation;
        ``before``: the viewpoints the navigator passed through before this one."""
        cfg, log = self.config, self.context.log
        p = obs.perception
        label, note = None, None
        missing = detections_status(p)
        if missing is not None or p is None:
            note = f"detector confidence unavailable ({missing})"
            log.event("ok", f"detector: {missing}: D unavailable, so no FOUND by the detector")
        else:
            vocab = p.labels
            if extraction.object is not None:
                label = target_label(extraction.object, vocab)
            if label is not None:
                log.event("ok", f"detector: target {extraction.object!r} -> label {label!r}")
            else:
                why = (f"extracted object {extraction.object!r} is not in the detection "
                       f"vocabulary ({len(vocab)} labels)" if extraction.object is not None
                       else "no extracted object")
                label = fallback_label(spec.instruction, vocab)
                if label is not None:
                    log.event("ok", f"detector: {why}; the instruction names label {label!r}: "
                                    "used as the target")
                else:
                    note = (f"{extraction.object or 'the target'!r} is not in the detector's "
                            "vocabulary: no confidence available")
                    log.event("ok", f"detector: {why} and the instruction names no "
                                    "vocabulary label: D unavailable, so no FOUND by the "
                                    "detector")
        free_shown, free_note = False, None
        if cfg.use_free:
            missing_free = free_status(p)
            if missing_free is None:
                free_shown = True
            else:
                free_note = missing_free
                log.event("ok", f"FREE unavailable ({missing_free}): the explorer runs as the "
                                "no-FREE ablation")
        shown = label or extraction.object
        self.state = ExplorerState(plan=action_plan(spec.instruction, extraction.room, shown,
                                                    before),
                                   label=label, label_note=note, free_shown=free_shown,
                                   free_note=free_note, started_at=obs.step)

    # ---- one step ------------------------------------------------------------------------

    def _observe(self, obs: Observation, score: float | None) -> str:
        st = self.state
        assert st is not None
        cfg = self.config
        height = self.context.graph(obs.scan).height(obs.viewpoint)
        free_note = st.free_note
        if st.free_shown and free_status(obs.perception) is not None:
            free_note = free_status(obs.perception)
        # describe reads the perception and these (agents.perception_memo)
        shown = dict(free_shown=st.free_shown, tau=cfg.tau, target=st.label, score=score,
                     target_note=st.label_note, free_note=free_note,
                     radius_m=cfg.object_radius_m, min_score=cfg.object_min_score,
                     confidence_shown=cfg.show_confidence,
                     scene=scene_of(cfg.observation, obs.perception))
        args = (obs.viewpoint, obs.heading, obs.candidates, height, *sorted(shown.items()))
        text, rendered = _SEEN.get(obs.perception, args, lambda: _described(obs, height, shown))
        objects = None if text.objects is None else [o.label for o in text.objects]
        # The move that led here is shown in full now, as a summary once superseded.
        for step in reversed(st.steps):
            if step.move:
                if step.summary is None:
                    step.summary = visited_summary(obs.viewpoint, objects)
                break
        return rendered

    def _scratchpad(self, current: str) -> str:
        st = self.state
        assert st is not None
        last_move = max((i for i, s in enumerate(st.steps) if s.move), default=-1)
        entries = [(s.answer, current if i == last_move else (s.summary or "")) if s.move
                   else (s.answer, s.note) for i, s in enumerate(st.steps)]
        return format_scratchpad(entries, self.config.max_scratchpad_chars)

    def _ask(self, obs: Observation, current: str) -> str:
        st = self.state
        assert st is not None
        cfg = self.config
        choices = (allowed_answers([c.viewpoint for c in obs.candidates])
                   if cfg.constrained else ())
        prompt = build_explorer_prompt(st.free_shown, st.plan, st.init_observation,
                                       self._scratchpad(current), choices)
        options: dict[str, object] = {"prompt_version": explorer_version(st.free_shown),
                                      "max_tokens": cfg.max_tokens,
                                      "temperature": cfg.temperature, "seed": self.context.seed}
        if cfg.constrained:
            options["choices"] = choices
            options["choice_norm"] = cfg.choice_norm
        else:
            options["stop"] = STOP
        return self.llm.chat(Message.user(prompt), **options).text

    def act(self, obs: Observation, visited: set[str]) -> Action:
        """One explorer step at ``obs``; ``visited``: every viewpoint of the episode so far."""
        st = self.state
        if st is None:
            raise RuntimeError("Explorer.act() before start()")
        cfg, log = self.config, self.context.log
        p = obs.perception
        best = None
        if st.label is not None and p is not None:
            best = best_detection(p, st.label)
        score = best.score if best is not None else (0.0 if st.label is not None else None)
        current = self._observe(obs, score)
        if not st.init_observation:
            st.init_observation = current
        log.observation(current)
        if best is not None and best.score >= cfg.tau:
            obj = p.object_of(best) if p is not None else None
            log.parsed(f"found {obj or '-'}")
            log.event("ok", f"FOUND: D({obs.viewpoint}, {st.label!r}) = {best.score:.3f} >= tau "
                            f"{cfg.tau:.2f} (view {best.view}); grounded object "
                            f"{obj or '- (the detection matches no proposal)'}")
            return Action.found(obj)
        if st.moves >= cfg.explore_budget or obs.steps_left <= 0:
            why = (f"exploration budget of {cfg.explore_budget} explorer moves spent"
                   if st.moves >= cfg.explore_budget else
                   f"the episode's step budget is spent ({obs.step} moves)")
            log.parsed("not_found")
            log.event("budget", f"NOT-FOUND: {why}")
            return Action.not_found()
        candidates = [c.viewpoint for c in obs.candidates]
        if not [c for c in candidates if c not in visited]:
            log.parsed("not_found")
            log.event("ok", f"NOT-FOUND: frontier exhausted: every candidate of "
                            f"{obs.viewpoint} ({len(candidates)}) is visited")
            return Action.not_found()
        return self._decide(obs, current, candidates, score)

    def _decide(self, obs: Observation, current: str, candidates: list[str],
                score: float | None) -> Action:
        st = self.state
        assert st is not None
        cfg, log = self.config, self.context.log
        retries = 0
        while True:
            if self.calls >= cfg.max_iterations:
                log.event("iteration_cap", f"{self.calls} explorer calls made, the cap is "
                                           f"max_iterations={cfg.max_iterations}")
                log.parsed("give_up")
                return Action.give_up()
            text = self._ask(obs, current)
            self.calls += 1
            last = retries >= cfg.max_retries
            tail = "; no re-ask left, the agent gives up" if last else ""
            decision: Decision | None = None
            try:
                decision = parse_answer(text)
            except AnswerError as e:
                log.event("parse_error", e.reason + tail)
                st.steps.append(_Step(text, move=False, note=e.reason))
            if decision is not None and decision.kind == "found":
                conf = "unavailable" if score is None else f"{score:.2f}"
                why = (f" (confidence {conf}, FOUND needs {cfg.tau:.2f})"
                       if cfg.show_confidence else "")
                note = (f"FOUND is the detector's decision and it does not confirm the target "
                        f"here{why}. Move on with action_maker or answer 'Final Answer: Not "
                        "found!'.")
                log.event("parse_error", f"Final Answer: Found without the detector's "
                                         f"confirmation (D {conf} < tau {cfg.tau:.2f}){tail}")
                st.steps.append(_Step(text, move=False, note=note))
                decision = None
            if decision is not None and decision.kind == "move" \
                    and decision.viewpoint not in candidates:
                log.event("invalid_viewpoint", f"{decision.viewpoint!r} is not a navigable "
                                               f"viewpoint here; the agent stays{tail}")
                st.steps.append(_Step(text, move=False, note=(
                    f"ViewpointID '{decision.viewpoint}' is not valid, agent not moved. Do not "
                    "fabricate nonexistent viewpoint IDs. The navigable viewpoints you can "
                    f"choose from the current viewpoint are: {candidates}.")))
                decision = None
            if decision is None:
                if last:
                    log.parsed("give_up")
                    return Action.give_up()
                retries += 1
                log.event("retry", f"asking again ({retries}/{cfg.max_retries}) with the error "
                                   "as the observation")
                continue
            if decision.kind == "not_found":
                log.parsed("not_found")
                log.event("ok", "NOT-FOUND: the explorer's evidence-backed stop (Final Answer: "
                                f"Not found) after {st.moves} explorer moves")
                return Action.not_found()
            assert decision.viewpoint is not None
            st.steps.append(_Step(text, move=True))
            st.moves += 1
            log.parsed(decision.describe())
            log.event("ok", f'explorer: move to "{decision.viewpoint}"')
            return Action.move(decision.viewpoint)
