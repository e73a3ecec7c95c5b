"""Per-step records of an episode, and the model handle that fills them.

The runtime, not the agent, records what happened (inspect_ai's model wrapper records each
call into the sample's transcript the same way). For every step the replay loop opens a
``StepRecord``: where the agent stood, the action the environment executed, every model call
made while the agent decided (through its ``ModelHandle``, answered and recorded here by a
``ModelRecorder``, which the agent cannot bypass), the
agent's own reading of its last answer (``parsed``) and the step's events (``ok``,
``parse_error``, ``invalid_viewpoint``, ``retry``, ``iteration_cap``, ``budget``, ``error``).
A run folder therefore explains every decision without the LLM cache.

Everything written to a run is a frozen dataclass here, serialised as canonical JSON.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

from harness.core.canonical import canonical_json
from harness.core.errors import HarnessError

if TYPE_CHECKING:
    from cache.llm import CachedLLM, LLMResponse, Message

#: Event kinds of a step. ``ok``: nothing went wrong; the others name one failure path each.
EVENT_KINDS: tuple[str, ...] = ("ok", "parse_error", "invalid_viewpoint", "retry",
                                "iteration_cap", "budget", "error")


@dataclass(frozen=True)
class ModelCall:
    """One model call as the handle recorded it.

    role: which of the agent's models was called (``llm``, ``vlm``, ...).
    backend, model, endpoint: who answered (``endpoint``: base URL or "" for local models).
    key: the request's cache key (sha256 hex).
    prompt_version: the prompt template's version.
    input: the rendered input, messages joined as ``[role]\\ntext``; an image is written as
        ``<image sha256=...>`` (the bytes live in the perception cache).
    output: the raw answer text ("" when the call failed).
    cache: ``hit`` (answered from the cache), ``miss`` (not cached: computed and written) or
        ``off`` (cache disabled); "" in ``episodes.parquet``, where it is left out so that a
        replay from the cache writes the same bytes (``calls.parquet`` keeps it).
    prompt_tokens, completion_tokens, cost_usd: as the backend reported them (cost None when
        the model has no known price).
    choices: the allowed answers of a choice-constrained call (empty otherwise).
    error: ``"<Type>: message"`` when the call failed, else None.
    """

    role: str
    backend: str
    model: str
    endpoint: str
    key: str
    prompt_version: str
    input: str
    output: str
    cache: str = ""
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float | None = None
    choices: tuple[str, ...] = ()
    error: str | None = None


_CALL_FIELDS = tuple(f.name for f in fields(ModelCall))


@dataclass(frozen=True)
class StepEvent:
    """Something that happened during a step: ``kind`` (one of ``EVENT_KINDS``) and a short
    human-readable ``detail`` (the parser's error, the refused viewpoint id, ...)."""

    kind: str
    detail: str = ""


@dataclass(frozen=True)
class StepRecord:
    """One step of an episode.

    index: 0-based step number (= moves made before it).
    viewpoint: where the agent stood when it decided.
    action: what the environment executed: ``move <viewpoint>``, ``found <obj id|->``,
        ``not_found``, or ``-`` when the agent raised.
    parsed: the agent's own reading of its last answer (e.g. ``move "vp3"``), "" if none.
    kind: the step's event kind: the first event that is not ``ok``, else ``ok``.
    events: every event of the step, in order.
    calls: every model call of the step, in order.
    observation: the observation text the agent built for its model, "" for agents without one.
    """

    index: int
    viewpoint: str
    action: str
    parsed: str = ""
    kind: str = "ok"
    events: tuple[StepEvent, ...] = ()
    calls: tuple[ModelCall, ...] = ()
    observation: str = ""

    def to_dict(self) -> dict[str, Any]:
        # asdict's result, built by hand: asdict deep-copies field by field, which was half
        # of a replay's time (every step of every episode is serialised)
        return {"index": self.index, "viewpoint": self.viewpoint, "action": self.action,
                "parsed": self.parsed, "kind": self.kind,
                "events": tuple({"kind": e.kind, "detail": e.detail} for e in self.events),
                "calls": tuple({f: getattr(c, f) for f in _CALL_FIELDS} for c in self.calls),
                "observation": self.observation}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> StepRecord:
        return StepRecord(
            index=int(d["index"]), viewpoint=str(d["viewpoint"]), action=str(d["action"]),
            parsed=str(d.get("parsed", "")), kind=str(d.get("kind", "ok")),
            events=tuple(StepEvent(**e) for e in d.get("events", ())),
            calls=tuple(ModelCall(**{**c, "choices": tuple(c.get("choices", ()))})
                        for c in d.get("calls", ())),
            observation=str(d.get("observation", "")))


def steps_to_json(steps: Sequence[StepRecord]) -> str:
    return canonical_json([s.to_dict() for s in steps])


def steps_from_json(text: str) -> tuple[StepRecord, ...]:
    return tuple(StepRecord.from_dict(d) for d in json.loads(text or "[]"))


@dataclass
class _OpenStep:
    index: int
    viewpoint: str
    events: list[StepEvent] = field(default_factory=list)
    calls: list[ModelCall] = field(default_factory=list)
    parsed: str = ""
    observation: str = ""


class EpisodeTrace:
    """The recorder of one episode's steps (owned by the replay loop).

    The loop calls ``begin(index, viewpoint)`` before each ``act`` and ``end(action)`` after;
    model handles write into the open step; the agent may add ``event``\\ s, set ``parsed`` and
    the ``observation`` text through its context's trace. Outside an open step (during
    ``reset``) calls and events go to step 0.
    """

    def __init__(self) -> None:
        self.steps: list[StepRecord] = []
        self._open: _OpenStep | None = None
        self._pending = _OpenStep(0, "")

    def begin(self, index: int, viewpoint: str) -> None:
        pending = self._pending
        self._open = _OpenStep(index, viewpoint, events=pending.events, calls=pending.calls,
                               parsed=pending.parsed, observation=pending.observation)
        self._pending = _OpenStep(index + 1, "")

    def _current(self) -> _OpenStep:
        return self._open if self._open is not None else self._pending

    def event(self, kind: str, detail: str = "") -> None:
        """Record an event of the current step (``kind`` must be one of ``EVENT_KINDS``)."""
        if kind not in EVENT_KINDS:
            raise HarnessError(f"unknown step event kind {kind!r}; kinds: "
                               f"{', '.join(EVENT_KINDS)}")
        self._current().events.append(StepEvent(kind, " ".join(str(detail).split())[:500]))

    def parsed(self, text: str) -> None:
        """The agent's reading of its last answer (shown by ``harness show``)."""
        self._current().parsed = text

    def observation(self, text: str) -> None:
        """The observation text the agent gave its model this step."""
        self._current().observation = text

    def call(self, call: ModelCall) -> None:
        self._current().calls.append(call)

    def end(self, action: str) -> None:
        step = self._open
        if step is None:
            raise HarnessError("EpisodeTrace.end() without begin()")
        kinds = [e.kind for e in step.events if e.kind != "ok"]
        self.steps.append(StepRecord(
            index=step.index, viewpoint=step.viewpoint, action=action, parsed=step.parsed,
            kind=kinds[0] if kinds else "ok", events=tuple(step.events),
            calls=tuple(step.calls), observation=step.observation))
        self._open = None

    @property
    def calls(self) -> list[ModelCall]:
        return [c for s in self.steps for c in s.calls]


def render_messages(messages: Sequence[Message]) -> str:
    """Messages as text for the record; images by content hash."""
    from cache.llm import ImagePart

    out = []
    for m in messages:
        parts = [p.text if not isinstance(p, ImagePart)
                 else f"<image sha256={p.sha256}>" for p in m.content]
        out.append(f"[{m.role}]\n" + "".join(parts))
    return "\n\n".join(out)


class ModelRecorder:
    """The harness's side of one model role of a run: answers an agent's ``ModelHandle``
    calls through the cached LLM and records each (its input, raw output, cache status,
    tokens, cost) into the open step of the trace ``TraceRef`` points at, also when the call
    fails. A replay-only cache miss is not recorded: it stops the run."""

    def __init__(self, role: str, llm: CachedLLM, trace: TraceRef) -> None:
        self.role = role
        self._llm = llm
        self._trace = trace

    @property
    def backend(self) -> str:
        return self._llm.name

    @property
    def model(self) -> str:
        return self._llm.model

    def chat(self, messages: Sequence[Message], **options: Any) -> LLMResponse:
        from cache.llm import LLMCallError

        request = self._llm.request(tuple(messages), **options)
        rendered = render_messages(request.messages)
        try:
            result = self._llm.complete(request)
        except LLMCallError as e:
            self._trace.get().call(self._record(request, e.event.key, rendered, "",
                                                e.event.cache, error=e.event.error))
            raise
        ev, resp = result.event, result.response
        self._trace.get().call(self._record(request, ev.key, rendered, resp.text, ev.cache,
                                            prompt_tokens=ev.prompt_tokens,
                                            completion_tokens=ev.completion_tokens,
                                            cost_usd=ev.cost_usd))
        return resp

    def _record(self, request: Any, key: str, rendered: str, output: str, cache: str,
                **extra: Any) -> ModelCall:
        # key: the one the cache computed for this request (its event's), not hashed again
        return ModelCall(role=self.role, backend=request.backend, model=request.model,
                         endpoint=str(getattr(request, "endpoint", "")),
                         key=key, prompt_version=request.prompt_version,
                         input=rendered, output=output, cache=cache,
                         choices=tuple(getattr(request, "choices", ())), **extra)


class TraceRef:
    """The replay loop's pointer to the current episode's trace (the host's recorders and
    step log write through it; agents never hold it)."""

    def __init__(self) -> None:
        self._trace: EpisodeTrace | None = None
        self._where = "the agent factory"

    def set(self, trace: EpisodeTrace | None, where: str = "the agent factory") -> None:
        """Point at ``trace``; None between episodes (``where``: what runs then, for the
        error of a model call or step-log line made there)."""
        self._trace = trace
        self._where = where

    def get(self) -> EpisodeTrace:
        if self._trace is None:
            raise HarnessError(f"a model was called or the step log written outside an "
                               f"episode (in {self._where}?)")
        return self._trace

    # The step log's methods: each writes into the current step of the current episode.
    def event(self, kind: str, detail: str = "") -> None:
        self.get().event(kind, detail)

    def parsed(self, text: str) -> None:
        self.get().parsed(text)

    def observation(self, text: str) -> None:
        self.get().observation(text)
