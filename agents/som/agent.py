"""The Set-of-Marks VLM baseline (+NOT-FOUND) (paper, Sec. 5: SoM-Gemini-2.0-Flash).

Each step the agent draws every navigable neighbour as a red numbered marker at its projected
position (``agents.som.marks``) on the views that show it, adds ``context_views`` level views
around it (front, right, rear, left by default) so the VLM can look for the object where no
mark is, and sends the marked views as image content parts (their content hashes are in the
cache key) with a short legend. The VLM answers ``Action: <mark>``, ``FOUND`` or
``NOT-FOUND``. FOUND is grounded on the cached detections (``agents.grounding``).

Failure paths, each an event of the step record: an unreadable answer is ``parse_error`` and
is re-asked with the parser's error (``retry``); a mark number that is not on the views is
``invalid_viewpoint`` (the agent stays and is re-asked); after ``max_retries`` re-asks of one
step, or at ``max_iterations`` VLM calls in the episode (``iteration_cap``), the agent gives up
without a decision (``Action.give_up``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from agents.grounding import ground, object_id
from agents.som.marks import marks_for_view, placements
from agents.som.parser import AnswerError, SoMAction, parse_answer
from agents.som.prompts import (
    CLOSING,
    PROMPT_VERSION,
    SYSTEM,
    MarkInfo,
    allowed_text,
    choices,
    image_caption,
    retry_text,
    step_text,
)
from cache.llm import ImagePart, Message
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation
from harness.world.types import N_HEADINGS


@dataclass(frozen=True)
class SoMConfig:
    """context_views: level views added around the agent (0, 4 or 12) besides those showing
    a mark. max_iterations: VLM calls per episode, re-asks included. max_retries: re-asks of
    one step. temperature, max_tokens: decoding. constrained: choice-constrained answers (one
    ``Action: ...`` line per allowed action; local models), compared by ``choice_norm``
    (``per_char``: log-likelihood per character, so short answers are not favoured).
    vlm_backend, vlm_model: the VLM
    (default: the run's --llm-backend / --llm-model)."""

    context_views: Literal[0, 4, 12] = 4
    max_iterations: int = 60
    max_retries: int = 2
    temperature: float = 0.0
    max_tokens: int = 200
    constrained: bool = False
    choice_norm: Literal["sum", "per_char"] = "per_char"
    vlm_backend: str | None = None
    vlm_model: str | None = None

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or self.max_retries < 0:
            raise ValueError("max_iterations must be >= 1 and max_retries >= 0")


LEVEL_ROW = 1  # elevation index of the level views (view = 12 + heading index)


def level_view(absolute_deg: float) -> int:
    return LEVEL_ROW * N_HEADINGS + round((absolute_deg % 360.0) / 30.0) % N_HEADINGS


class SoMAgent:
    def __init__(self, context: AgentContext) -> None:
        self.context = context
        self.cfg: SoMConfig = context.config
        self.vlm = context.model("vlm")
        self.spec: EpisodeSpec | None = None
        self.visited: set[str] = set()
        self.history: list[str] = []
        self.calls = 0

    def reset(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.visited = {spec.start}
        self.history = []
        self.calls = 0

    # ---- the prompt ---------------------------------------------------------------------
    def _views(self, obs: Observation) -> list[tuple[float, int, list[int]]]:
        """(relative degrees, view, mark numbers) of the views to send, front first."""
        assert obs.perception is not None
        first = obs.perception.image_info(level_view(math.degrees(obs.heading)))
        w, h = first.width, first.height
        chosen: dict[int, None] = {}
        for c in obs.candidates:
            shown = placements(c.heading, c.elevation, w, h, obs.heading)
            if shown:
                chosen[shown[0].view] = None
        step = {0: None, 4: 90, 12: 30}[self.cfg.context_views]
        if step is not None:
            for off in range(0, 360, step):
                chosen[level_view(math.degrees(obs.heading) + off)] = None
        cands = [(c.heading, c.elevation) for c in obs.candidates]
        out = []
        for v in chosen:
            rel = ((v % N_HEADINGS) * 30.0 - math.degrees(obs.heading)) % 360.0
            marks = marks_for_view(cands, v, w, h, obs.heading)
            out.append((rel, v, [m.label for m in marks]))
        return sorted(out, key=lambda t: (round(t[0], 6), t[1]))

    def _message(self, obs: Observation, marks: list[MarkInfo]) -> Message:
        from agents.som.marks import draw_marks

        assert self.spec is not None and obs.perception is not None
        text = step_text(self.spec.instruction, obs.step, obs.steps_left, self.history, marks)
        parts: list[str | ImagePart] = [text]
        cands = [(c.heading, c.elevation) for c in obs.candidates]
        for k, (rel, view, numbers) in enumerate(self._views(obs), start=1):
            img = obs.perception.image_info(view)
            data, mime = img.data, f"image/{img.format}"
            if numbers:
                data = draw_marks(img.data, marks_for_view(cands, view, img.width, img.height,
                                                           obs.heading))
                mime = "image/png"
            parts.append("\n" + image_caption(k, rel, numbers))
            parts.append(ImagePart(data, mime))
        parts.append("\n" + CLOSING)
        self.context.log.observation(text)
        return Message.user(*parts)

    # ---- one step -----------------------------------------------------------------------
    def act(self, obs: Observation) -> Action:
        assert self.spec is not None, "act() before reset()"
        log = self.context.log
        numbers = [i + 1 for i in range(len(obs.candidates))] if obs.steps_left > 0 else []
        marks = [MarkInfo(i + 1, math.degrees(c.heading), c.distance, c.viewpoint in self.visited)
                 for i, c in enumerate(obs.candidates)]
        messages = [Message.system(SYSTEM), self._message(obs, marks)]
        for attempt in range(self.cfg.max_retries + 1):
            if self.calls >= self.cfg.max_iterations:
                log.event("iteration_cap", f"{self.calls} VLM calls in this episode")
                return Action.give_up()
            if attempt:
                log.event("retry", f"re-ask {attempt} of {self.cfg.max_retries}")
            self.calls += 1
            options: dict[str, object] = ({"choices": choices(numbers),
                                           "choice_norm": self.cfg.choice_norm}
                                          if self.cfg.constrained else {})
            answer = self.vlm.chat(messages, prompt_version=PROMPT_VERSION,
                                   temperature=self.cfg.temperature,
                                   max_tokens=self.cfg.max_tokens, **options).text
            try:
                action = parse_answer(answer)
            except AnswerError as e:
                log.event("parse_error", str(e))
                messages += [Message.assistant(answer),
                             Message.user(retry_text(str(e), allowed_text(numbers)))]
                continue
            log.parsed(action.text())
            if action.kind == "mark" and action.mark not in numbers:
                why = (f"mark {action.mark} is not on the views (marks: "
                       f"{', '.join(map(str, numbers)) or 'none'})")
                log.event("invalid_viewpoint", why)
                messages += [Message.assistant(answer),
                             Message.user(retry_text(why, allowed_text(numbers)))]
                continue
            return self._execute(action, obs)
        log.event("iteration_cap", f"no usable answer after {self.cfg.max_retries} re-asks")
        return Action.give_up()

    def _execute(self, action: SoMAction, obs: Observation) -> Action:
        assert self.spec is not None
        if action.kind == "found":
            det = ground(obs.perception, self.spec.instruction)
            return Action.found(object_id(obs.perception, det))
        if action.kind == "not_found":
            return Action.not_found()
        assert action.mark is not None
        cand = obs.candidates[action.mark - 1]
        self.history.append(f"moved to mark {action.mark} ({cand.distance:.1f} m)")
        self.visited.add(cand.viewpoint)
        return Action.move(cand.viewpoint)


@agent("som", config=SoMConfig, models=("vlm",), images=True)
def make_som(context: AgentContext) -> SoMAgent:
    return SoMAgent(context)
