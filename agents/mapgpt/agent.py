"""The MapGPT (+NOT-FOUND) baseline (paper, Sec. 5 "Baseline Methods"; Chen et al. 2024).

Each step the agent adds the current viewpoint and its neighbours to its online topological
map (``topomap``), writes MapGPT's prompt (``prompts``: instruction, history, trajectory, map,
supplementary info, the objects detected here, the previous plan, lettered options with STOP =
FOUND and NOT-FOUND added) and asks its ``llm`` for a JSON answer, whose ``New Planning`` is
carried to the next step. ``image`` mode (the default) sends the views themselves (MapGPT's
GPT-4V / GPT-4o mode); ``text`` mode describes places by captions. As in MapGPT, the decision options are offered only
from step ``stop_after`` on (and always when no move is left).

Failure paths, all inside one ``act`` and all recorded as step events. An answer the agent
cannot use, unreadable (``parse_error``) or naming a place / viewpoint that is not an option
(``invalid_viewpoint``), is by default read as MapGPT's ``parse_json_action`` reads it: as
option 0, the first option of the step, which is STOP (here FOUND) from step ``stop_after``
on and the first move before (the step keeps that event; its parsed line says so). ``on_unusable="retry"`` (this project's
former rule) re-asks with the reason shown (``retry``), at most ``max_retries`` times per
step, then gives up (no decision). The model calls of an episode are capped at
``max_iterations`` (``iteration_cap``, then give up), and its decisions at MapGPT's own
``max_action_len`` of 15 (``max_actions``: the rollout ends there, with no decision).

FOUND grounds the object of the detection with the highest score among the labels the
instruction names (``agents.grounding``: REVERIE gives agents the annotated boxes as grounding
candidates, and the proposal a detection's box matches gives its id).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from agents.grounding import ground, object_id
from agents.mapgpt.parser import AnswerError, InvalidOption, parse_answer, planning_of
from agents.mapgpt.prompts import (
    INIT_HISTORY,
    INIT_PLANNING,
    PROMPT_VERSION,
    DirectionWords,
    Option,
    PlaceView,
    StepPrompt,
    build_options,
    canonical_answer,
    direction,
    render_user,
    retry_text,
    system_prompt,
)
from agents.mapgpt.topomap import TopoMap
from agents.perception_memo import PerceptionMemo
from cache.llm.types import ImagePart, Message, Part, TextPart
from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.agent_config import ConfigError
from harness.runtime.env import Action, Observation
from harness.world.geometry import view_index

if TYPE_CHECKING:
    from cache.perception.types import ViewpointPerception


@dataclass(frozen=True)
class MapGPTConfig:
    """mode: ``image`` (the views sent as images: MapGPT's GPT-4V / GPT-4o mode, the paper's
        MapGPT), ``text`` (places described by captions, for a text LLM), or ``auto`` (the
        default: ``image`` where the run's perception caches the view images for every scan
        it replays, else ``text``; the replay settles it before the run id, so the manifest
        records the mode that ran and, under ``inputs.settled``, that the data chose it).
        Where the cache marks some views' images unavailable, image mode describes those
        places by their captions and says so in the prompt.
    direction_words: how a move is named: ``views`` (MapGPT's: by the view the neighbour is
        seen in, ``prompts.view_direction``) or ``angles`` (by the neighbour's own heading and
        elevation, ``prompts.angle_direction``: this project's former rule).
    constrained: choice-constrained calls: the allowed answers are one canonical JSON answer
        per option letter (``prompts.canonical_answer``), compared by ``choice_norm``
        (``per_char`` or ``sum`` of log-likelihood; see ``LLMRequest.choice_norm``).
    strict_letters: MapGPT's parser: ``Action`` must be exactly one option letter; off, also
        "C.", "Option C", "Place 3" or an option's viewpoint id (``parser.parse_answer``).
    on_unusable: what an answer the agent cannot use becomes: ``first-option`` (MapGPT's
        ``parse_json_action``: option 0, STOP from step ``stop_after`` on, else the first
        move; the step keeps its parse event, its parsed line says so) or ``retry`` (re-ask
        with the reason, at most ``max_retries`` times, then give up: this project's former
        rule).
    max_retries: re-asks per step after a refused answer (``on_unusable="retry"``).
    max_iterations: model calls per episode (the iteration cap).
    max_actions: decisions per episode, MapGPT's ``max_action_len`` (15): MapGPT's rollout
        runs that many steps and ends, so at step ``max_actions`` the episode ends without a
        decision (event ``budget``).
    temperature, max_tokens: decoding (free-text mode).
    stop_after: the first step at which STOP / NOT-FOUND are offered (MapGPT's 3).
    object_threshold: minimum detection score of an object listed under Current Place.
    max_images: images per prompt in image mode (MapGPT's GPT-4o limit of 20).
    image_limit: what image mode does when the map holds more than ``max_images`` images:
        ``stop`` (the default) is MapGPT's code for GPT-4o, whose JSON answers this agent
        asks for: it then asks nothing and stops (option 0), here STOP, a FOUND at the
        current place, grounded as a chosen STOP is; ``drop`` (a departure) keeps querying
        with this step's options and the places seen most recently, ``max_images`` in all.
    llm_backend, llm_model: override the run's LLM for role ``llm``.
    """

    mode: Literal["auto", "text", "image"] = "auto"
    direction_words: DirectionWords = "views"
    constrained: bool = False
    choice_norm: Literal["sum", "per_char"] = "per_char"
    strict_letters: bool = True
    on_unusable: Literal["first-option", "retry"] = "first-option"
    max_retries: int = 2
    max_iterations: int = 80
    max_actions: int = 15
    temperature: float = 0.0
    max_tokens: int = 1000
    stop_after: int = 3
    object_threshold: float = 0.5
    max_images: int = 20
    image_limit: Literal["drop", "stop"] = "stop"
    llm_backend: str | None = None
    llm_model: str | None = None

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if self.max_actions < 1:
            raise ValueError(f"max_actions must be >= 1, got {self.max_actions}")
        if self.max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1, got {self.max_tokens}")
        if self.stop_after < 0:
            raise ValueError(f"stop_after must be >= 0, got {self.stop_after}")
        if not 0.0 <= self.object_threshold <= 1.0:
            raise ValueError(f"object_threshold must be in [0, 1], got {self.object_threshold}")
        if self.max_images < 1:
            raise ValueError(f"max_images must be >= 1, got {self.max_images}")
        if self.temperature < 0.0:
            raise ValueError(f"temperature must be >= 0, got {self.temperature}")


# ---- what the perception cache gives ---------------------------------------------------------

def _unavailable(p: ViewpointPerception | None, kind: str) -> str | None:
    """Why ``kind`` is missing here, or None when it is there."""
    if p is None:
        return "no perception is attached to the observation"
    why = p.unavailable.get(kind)
    if why:
        return str(why)
    present = {"captions": p.captions, "detections": p.detections,
               "images": getattr(p, "images", None)}.get(kind)
    if present is None:
        return (f"the {kind} were not loaded (open the perception lookup with the images kind)"
                if kind == "images" else f"no {kind} in this observation")
    return None


#: How the prompt names each perception kind when it says one is unavailable.
KIND_NAMES = {"captions": "captions", "detections": "object detections",
              "masks": "floor and door-frame masks", "free": "free-space clearance (FREE)",
              "features": "view features", "images": "view images"}


def perception_notes(p: ViewpointPerception | None) -> list[str]:
    """One note per reason the cache gives for unavailable kinds (the prompt says what is
    missing and why, rather than leaving it out silently)."""
    if p is None:
        return ["no perception is attached to this observation: no captions, detections or "
                "images"]
    by_reason: dict[str, list[str]] = {}
    for kind in sorted(p.unavailable):
        by_reason.setdefault(str(p.unavailable[kind]), []).append(KIND_NAMES.get(kind, kind))
    return [f"not available here: {', '.join(kinds)} ({reason})"
            for reason, kinds in by_reason.items()]


def view_image(p: ViewpointPerception | None, view: int) -> ImagePart | None:
    """View ``view``'s image at this viewpoint as an image part, or None when the cache has
    none here (``_unavailable(p, "images")`` says why)."""
    if _unavailable(p, "images") is not None:
        return None
    assert p is not None
    info = p.image_info(view)
    fmt = info.format.lower()
    return ImagePart(info.data, "image/jpeg" if fmt in ("jpg", "jpeg") else f"image/{fmt}")


def objects_here(p: ViewpointPerception | None, threshold: float) -> list[str] | None:
    """Labels detected around the viewpoint at ``threshold`` or more, best first (None when
    detections are unavailable)."""
    if p is None or p.detections is None:
        return None
    best: dict[str, float] = {}
    for d in p.detections:
        if d.score >= threshold:
            best[d.label] = max(best.get(d.label, 0.0), d.score)
    return sorted(best, key=lambda lab: (-best[lab], lab))


#: This process's object lists per perception and threshold (``agents.perception_memo``).
_OBJECTS: PerceptionMemo[tuple[str, ...] | None] = PerceptionMemo()


def _objects(p: ViewpointPerception | None, threshold: float) -> tuple[str, ...] | None:
    found = objects_here(p, threshold)
    return None if found is None else tuple(found)


# ---- the agent -------------------------------------------------------------------------------

class MapGPTAgent:
    def __init__(self, context: AgentContext) -> None:
        self.context = context
        self.config: MapGPTConfig = context.config
        if self.config.mode == "auto":
            raise ConfigError("mapgpt: mode=auto is settled by the replay from the cached "
                              "perception; an agent built outside a replay needs mode=image "
                              "or mode=text")
        self.mode: Literal["text", "image"] = "image" if self.config.mode == "image" else "text"
        self.spec: EpisodeSpec | None = None
        self.map = TopoMap()
        self.history: list[str] = []
        self.planning = INIT_PLANNING
        self.calls = 0

    def reset(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.map = TopoMap()
        self.history = []
        self.planning = INIT_PLANNING
        self.calls = 0

    # ---- the prompt ------------------------------------------------------------------------
    def _observe(self, obs: Observation) -> tuple[list[Option], list[Message], str]:
        """Update the map, then the step's options, messages and observation text."""
        cfg, p = self.config, obs.perception
        self.map.visit(obs.viewpoint, [c.viewpoint for c in obs.candidates])
        cap_missing = _unavailable(p, "captions")
        img_missing = _unavailable(p, "images") if self.mode == "image" else None
        for c in obs.candidates:
            view = view_index(obs.heading + c.heading, c.elevation)
            caption = p.captions[view] if cap_missing is None and p and p.captions else None
            image = view_image(p, view) if self.mode == "image" else None
            self.map.saw(c.viewpoint, obs.step, caption, image)
        notes = perception_notes(p)
        if img_missing is not None:
            notes.append("places are described by their captions instead of images"
                         + ("" if p is not None and "images" in p.unavailable
                            else f" ({img_missing})"))
        sent = (self.map.images(cfg.max_images, keep=[c.viewpoint for c in obs.candidates])
                if self.mode == "image" else [])
        moves = [] if obs.steps_left <= 0 else [
            PlaceView(self.map.place(c.viewpoint), c.viewpoint,
                      direction(c.heading, c.elevation, obs.heading, cfg.direction_words),
                      self.map.info[c.viewpoint].caption, c.viewpoint in sent)
            for c in obs.candidates]
        if obs.steps_left <= 0:
            notes.append("no moves are left in the step budget: decide now")
        decide = obs.step >= cfg.stop_after or not moves
        options = build_options(moves, decide=decide, mode=self.mode)

        here = self.map.place(obs.viewpoint)
        objs = _OBJECTS.get(p, cfg.object_threshold, lambda: _objects(p, cfg.object_threshold))
        current = f"Place {here}. Objects detected around you: " + (
            ", ".join(objs) if objs else "none" if objs is not None
            else f"unavailable ({_unavailable(p, 'detections')})") + "."
        text = render_user(StepPrompt(
            instruction=obs.instruction, history=", ".join(self.history) or INIT_HISTORY,
            trajectory=self.map.trajectory_text(), map_lines=tuple(self.map.map_lines()),
            supplementary=tuple(self.map.supplementary_lines(self.mode, set(sent))),
            current=current, planning=self.planning, step=obs.step, options=tuple(options),
            notes=tuple(notes), constrained=cfg.constrained))
        parts: list[Part] = []
        logged: list[str] = []
        for v in sent:  # MapGPT sends the images first, each after its label
            image = self.map.info[v].image
            assert image is not None
            parts += [TextPart(f"Image {self.map.place(v)}:"), image]
            logged.append(f"Image {self.map.place(v)}: <image sha256={image.sha256}>")
        parts.append(TextPart(text))
        messages = [Message.system(system_prompt(self.mode)), Message.user(*parts)]
        return options, messages, "\n".join([*logged, text])

    # ---- one step --------------------------------------------------------------------------
    def act(self, obs: Observation) -> Action:
        cfg, log = self.config, self.context.log
        if obs.step >= cfg.max_actions:  # MapGPT's rollout is over: no decision
            log.event("budget", f"MapGPT's action cap: {cfg.max_actions} decisions made "
                                f"(max_actions={cfg.max_actions})")
            log.parsed("give_up: action cap")
            return Action.give_up()
        options, messages, text = self._observe(obs)
        log.observation(text)
        if self._over_image_limit():  # MapGPT's GPT-4o rule: no query, STOP
            log.event("budget", f"MapGPT's image limit: {len(self.map.nodes)} places on the "
                                f"map, over {cfg.max_images} (image_limit=stop)")
            return self._stop(obs)
        here = self.map.place(obs.viewpoint)
        choices = tuple(canonical_answer(o.letter) for o in options) if cfg.constrained else ()
        retries = 0
        if self.calls >= cfg.max_iterations:
            return self._capped()
        while True:
            self.calls += 1
            options_kw: dict[str, object] = ({"choices": choices,
                                              "choice_norm": cfg.choice_norm}
                                             if choices else {})
            response = self.context.model("llm").chat(
                messages, prompt_version=PROMPT_VERSION, max_tokens=cfg.max_tokens,
                temperature=cfg.temperature, **options_kw)
            try:
                answer = parse_answer(response.text, options, strict=cfg.strict_letters)
            except InvalidOption as e:
                log.event("invalid_viewpoint", e.reason)
                reason = e.reason
            except AnswerError as e:
                log.event("parse_error", e.reason)
                reason = e.reason
            else:
                return self._accept(obs, answer.option, answer.planning)
            if cfg.on_unusable == "first-option":  # MapGPT's parse_json_action: option 0
                return self._accept(obs, options[0],
                                    planning_of(response.text, cfg.strict_letters),
                                    unusable=True)
            if retries >= cfg.max_retries:
                log.parsed(f"give_up: no usable answer after {retries} re-asks")
                return Action.give_up()
            if self.calls >= cfg.max_iterations:
                return self._capped()
            retries += 1
            log.event("retry", f"re-ask {retries}/{cfg.max_retries}: {reason}")
            messages = [*messages, Message.assistant(response.text),
                        Message.user(retry_text(reason, options, here))]

    def _capped(self) -> Action:
        self.context.log.event("iteration_cap", f"{self.calls} model calls this episode "
                                                f"(max_iterations={self.config.max_iterations})")
        self.context.log.parsed("give_up: iteration cap")
        return Action.give_up()

    def _accept(self, obs: Observation, option: Option, planning: str,
                unusable: bool = False) -> Action:
        """Take ``option``; ``unusable``: the answer could not be used (its ``parse_error`` or
        ``invalid_viewpoint`` event is recorded) and ``option`` is MapGPT's reading of it,
        option 0, which the parsed line says instead of an ``ok`` event."""
        log = self.context.log
        self.planning = planning
        ok = (lambda detail: None) if unusable else (lambda detail: log.event("ok", detail))
        how = (f"option {option.letter}: the unusable answer read as MapGPT's parser reads it"
               if unusable else f"option {option.letter}")
        if option.kind == "move":
            assert option.viewpoint is not None
            self.history.append(f"step {obs.step}: {option.text}{option.description}")
            ok(f"{option.letter}: {option.text}")
            log.parsed(f'move "{option.viewpoint}" ({how}, Place {option.place})')
            return Action.move(option.viewpoint)
        if option.kind == "found":
            obj = self._grounded(obs)
            ok(f"{option.letter}: FOUND, object {obj or 'none'}")
            log.parsed(f'found "{obj}" ({how})' if obj else f"found ({how}, no object grounded)")
            return Action.found(obj)
        ok(f"{option.letter}: NOT-FOUND")
        log.parsed(f"not_found ({how})")
        return Action.not_found()


    @staticmethod
    def _grounded(obs: Observation) -> str | None:
        """The object a STOP here is grounded on (the instruction's, by the detections)."""
        return object_id(obs.perception, ground(obs.perception, obs.instruction))

    def _over_image_limit(self) -> bool:
        """MapGPT's test, ``len(image_list) > 20``: its image list holds one entry a place of
        the map, the start's empty (None), so it counts places, not images."""
        return (self.mode == "image" and self.config.image_limit == "stop"
                and len(self.map.nodes) > self.config.max_images)

    def _stop(self, obs: Observation) -> Action:
        obj = self._grounded(obs)
        self.context.log.parsed(f'found "{obj}" (image limit)' if obj
                                else "found (image limit, no object grounded)")
        return Action.found(obj)


def _needs_images(config: MapGPTConfig) -> bool:
    return config.mode == "image"


def _settle(config: MapGPTConfig, cached: frozenset[str]) -> MapGPTConfig:
    """``mode=auto``: image mode where the view images are cached, else text mode."""
    if config.mode != "auto":
        return config
    return dataclasses.replace(config, mode="image" if "images" in cached else "text")


@agent("mapgpt", config=MapGPTConfig, models=("llm",), images=_needs_images, perception=True,
       settle=_settle)
def make_mapgpt(context: AgentContext) -> MapGPTAgent:
    return MapGPTAgent(context)
