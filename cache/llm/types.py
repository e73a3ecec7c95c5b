"""Data types of the LLM layer: what goes into a model call, what comes out, what is recorded.

Owns ``TextPart``/``ImagePart``/``Message``/``LLMRequest`` (the input, everything of which goes
into the cache key), ``LLMResponse`` (the answer, stored in the cache as JSON), ``LLMEvent``
(what an agent records per model call, with its cache status) and ``Usage`` (tokens and cost
summed per episode and per run). All but ``Usage`` are frozen.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeAlias

#: Cache status of one call: answered from the cache, computed and stored, or cache disabled.
CacheStatus: TypeAlias = Literal["hit", "miss", "off"]
CACHE_STATUSES: tuple[str, ...] = ("hit", "miss", "off")

#: How choice-constrained answers are compared (see ``LLMRequest.choice_norm``).
CHOICE_NORMS: tuple[str, ...] = ("sum", "per_char")

#: Roles accepted in a chat; the three every OpenAI-compatible server and chat template knows.
Role: TypeAlias = Literal["system", "user", "assistant"]
ROLES: tuple[str, ...] = ("system", "user", "assistant")


@dataclass(frozen=True)
class TextPart:
    """A piece of text in a message.

    Attributes:
        text: the text itself.
    """

    text: str

    def __post_init__(self) -> None:
        if not isinstance(self.text, str):
            raise TypeError(f"TextPart.text must be str, got {type(self.text).__name__}")


@dataclass(frozen=True)
class ImagePart:
    """An image in a message, given by its encoded bytes (PNG, JPEG, ...).

    Attributes:
        data: the encoded image file's bytes (never printed, never part of the cache key).
        mime_type: MIME type used when the image is sent (``image/png``, ``image/jpeg``).
        sha256: hex sha256 of ``data``, computed on construction; the cache key uses this.
    """

    data: bytes = field(repr=False)
    mime_type: str = "image/png"
    sha256: str = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.data, bytes | bytearray):
            raise TypeError(f"ImagePart.data must be bytes, got {type(self.data).__name__}")
        object.__setattr__(self, "data", bytes(self.data))
        object.__setattr__(self, "sha256", hashlib.sha256(self.data).hexdigest())

    @classmethod
    def from_file(cls, path: str | Path, mime_type: str | None = None) -> ImagePart:
        """Read an image file; the MIME type is guessed from the suffix unless given."""
        p = Path(path)
        if mime_type is None:
            suffix = p.suffix.lower()
            mime_type = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp",
                         ".gif": "image/gif"}.get(suffix, "image/png")
        return cls(p.read_bytes(), mime_type)


Part: TypeAlias = TextPart | ImagePart


def _parts(content: Iterable[str | Part]) -> tuple[Part, ...]:
    return tuple(TextPart(c) if isinstance(c, str) else c for c in content)


@dataclass(frozen=True)
class Message:
    """One chat message.

    Attributes:
        role: ``"system"``, ``"user"`` or ``"assistant"``.
        content: the message's parts in order. A plain ``str`` (or a list of parts/strings) is
            accepted on construction and normalised to a tuple of parts.
    """

    role: Role
    content: tuple[Part, ...]

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"Message.role must be one of {ROLES}, got {self.role!r}")
        content: Any = self.content
        if isinstance(content, str | TextPart | ImagePart):
            content = (content,)
        parts: list[Part] = []
        for item in content:
            if isinstance(item, str):
                parts.append(TextPart(item))
            elif isinstance(item, TextPart | ImagePart):
                parts.append(item)
            else:
                raise TypeError(f"message part must be str, TextPart or ImagePart, "
                                f"got {type(item).__name__}")
        object.__setattr__(self, "content", tuple(parts))

    @classmethod
    def system(cls, *content: str | Part) -> Message:
        return cls("system", _parts(content))

    @classmethod
    def user(cls, *content: str | Part) -> Message:
        return cls("user", _parts(content))

    @classmethod
    def assistant(cls, *content: str | Part) -> Message:
        return cls("assistant", _parts(content))

    @property
    def text(self) -> str:
        """The message's text parts joined (images left out)."""
        return "".join(p.text for p in self.content if isinstance(p, TextPart))

    @property
    def images(self) -> tuple[ImagePart, ...]:
        return tuple(p for p in self.content if isinstance(p, ImagePart))


@dataclass(frozen=True)
class LLMRequest:
    """Everything that determines a model's answer; all of it goes into the cache key.

    Transport settings (timeouts, retries, concurrency, API key) are deliberately not here:
    they belong to the backend and do not change the answer. Which server answers does change
    it, so the backend's ``endpoint`` is a field (filled by ``CachedLLM.request``).

    Attributes:
        backend: registered backend name (``"openai"``, ``"hf"``, ``"mock"``).
        model: model id as the backend names it (``"gpt-4o"``, a local model name, ...).
        messages: the chat, in order.
        temperature: sampling temperature; 0 means greedy.
        max_tokens: most tokens the answer may have.
        stop: stop sequences; the answer ends before the first one.
        seed: sampling seed (``None``: the backend's default).
        prompt_version: version of the prompt template that produced ``messages``; bumping it
            invalidates cached answers of an edited template.
        sample_index: which of several independent samples of the same request this is
            (resampling after a rejected answer uses 1, 2, ...).
        endpoint: where the answer comes from, beside the model id, so two servers serving the
            same model id never share cached answers: for ``openai`` the base URL without
            credentials (``http://127.0.0.1:8000/v1``), for ``hf`` the model file's identity
            (directory name, plus ``/<gguf file>``; never an absolute path), ``""`` for the
            mock and scripted backends. ``CachedLLM`` refuses a request whose endpoint is not
            its backend's.
        choices: when non-empty, choice-constrained mode: the answer is exactly one of these
            strings (a local model picks the one with the highest summed log-likelihood after
            the prompt, as lm-evaluation-harness scores multiple choice); ``max_tokens``,
            ``stop`` and ``temperature`` then do not matter. Empty (the default): free text.
        choice_norm: how choices are compared: ``sum`` (summed log-likelihood, lm-evaluation-
            harness's ``acc``) or ``per_char`` (divided by the choice's length in characters,
            its ``acc_norm``), which stops a weak model from always picking the shortest
            choice. Only meaningful with ``choices``.
    """

    backend: str
    model: str
    messages: tuple[Message, ...]
    temperature: float = 0.0
    max_tokens: int = 256
    stop: tuple[str, ...] = ()
    seed: int | None = 0
    prompt_version: str = ""
    sample_index: int = 0
    endpoint: str = ""
    choices: tuple[str, ...] = ()
    choice_norm: str = "sum"

    def __post_init__(self) -> None:
        if self.choice_norm not in CHOICE_NORMS:
            raise ValueError(f"choice_norm must be one of {CHOICE_NORMS}, got "
                             f"{self.choice_norm!r}")
        msgs: Any = self.messages
        if isinstance(msgs, Message):
            msgs = (msgs,)
        msgs = tuple(msgs)
        if not msgs or not all(isinstance(m, Message) for m in msgs):
            raise ValueError("LLMRequest.messages must be a non-empty sequence of Message")
        object.__setattr__(self, "messages", msgs)
        stop: Any = self.stop
        if isinstance(stop, str):
            stop = (stop,)
        object.__setattr__(self, "stop", tuple(str(s) for s in stop))
        # float() so that 0 and 0.0 give the same cache key.
        object.__setattr__(self, "temperature", float(self.temperature))
        if self.temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {self.temperature}")
        if not isinstance(self.max_tokens, int) or self.max_tokens < 1:
            raise ValueError(f"max_tokens must be a positive int, got {self.max_tokens!r}")
        if self.seed is not None and not isinstance(self.seed, int):
            raise TypeError(f"seed must be int or None, got {type(self.seed).__name__}")
        if not isinstance(self.sample_index, int) or self.sample_index < 0:
            raise ValueError(f"sample_index must be an int >= 0, got {self.sample_index!r}")
        if not self.backend or not self.model:
            raise ValueError("LLMRequest.backend and LLMRequest.model must be non-empty")
        if not isinstance(self.endpoint, str):
            raise TypeError(f"endpoint must be str, got {type(self.endpoint).__name__}")
        choices: Any = self.choices
        if isinstance(choices, str):
            raise TypeError("LLMRequest.choices must be a sequence of strings, not one string")
        choices = tuple(choices)
        for c in choices:
            if not isinstance(c, str) or not c:
                raise ValueError(f"every choice must be a non-empty string, got {c!r}")
        if len(set(choices)) != len(choices):
            raise ValueError(f"LLMRequest.choices has duplicates: {list(choices)}")
        object.__setattr__(self, "choices", choices)

    @property
    def last_text(self) -> str:
        """Text of the last message (what error messages quote)."""
        return self.messages[-1].text

    @property
    def prompt_text(self) -> str:
        """All messages' text joined by blank lines (what text-only readers look at)."""
        return "\n\n".join(m.text for m in self.messages)


@dataclass(frozen=True)
class LLMResponse:
    """A model's answer.

    Attributes:
        text: the generated text (stop sequence excluded).
        prompt_tokens: input tokens as the backend counted them.
        completion_tokens: output tokens as the backend counted them.
        latency_s: seconds the backend took to answer when the answer was computed (a cache hit
            keeps the original latency, so replayed records equal the original ones).
        created: Unix time at which the answer was computed.
        cost_usd: list-price cost of this answer; ``None`` when the model has no known price.
        cache: how this response was obtained by the caller: ``"hit"``, ``"miss"`` or ``"off"``.
            An agent's model handle gets ``"off"``, ``created`` and ``latency_s`` 0 whatever
            happened (``harness.runtime.host.Session.chat``): the run's records keep them.
        choice_scores: in choice-constrained mode, the score of each of the request's
            ``choices`` in their order (the ``hf`` backend: summed log-likelihood of the
            choice's tokens after the prompt); ``None`` for free text or a backend without
            scores.
    """

    text: str
    prompt_tokens: int
    completion_tokens: int
    latency_s: float
    created: float
    cost_usd: float | None
    cache: CacheStatus = "off"
    choice_scores: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.cache not in CACHE_STATUSES:
            raise ValueError(f"cache must be one of {CACHE_STATUSES}, got {self.cache!r}")
        if self.choice_scores is not None:
            scores = tuple(float(x) for x in self.choice_scores)
            if not all(math.isfinite(x) for x in scores):
                raise ValueError(f"choice_scores must be finite, got {scores}")
            object.__setattr__(self, "choice_scores", scores)

    def to_json_dict(self) -> dict[str, Any]:
        """The stored form (no cache status: that belongs to the call, not the answer).

        ``choice_scores`` is written only when present, so a free-text answer is stored
        exactly as before the field existed.
        """
        out: dict[str, Any] = {"text": self.text, "prompt_tokens": self.prompt_tokens,
                               "completion_tokens": self.completion_tokens,
                               "latency_s": self.latency_s, "created": self.created,
                               "cost_usd": self.cost_usd}
        if self.choice_scores is not None:
            out["choice_scores"] = list(self.choice_scores)
        return out

    @classmethod
    def from_json_dict(cls, d: Mapping[str, Any], cache: CacheStatus = "hit") -> LLMResponse:
        """Inverse of ``to_json_dict``; raises ``ValueError`` on a malformed mapping."""
        try:
            text = d["text"]
            if not isinstance(text, str):
                raise TypeError("text is not a string")
            cost = d.get("cost_usd")
            scores = d.get("choice_scores")  # absent in entries written before the field
            if scores is not None and not isinstance(scores, list | tuple):
                raise TypeError("choice_scores is not a list")
            return cls(text=text, prompt_tokens=int(d["prompt_tokens"]),
                       completion_tokens=int(d["completion_tokens"]),
                       latency_s=float(d["latency_s"]), created=float(d["created"]),
                       cost_usd=None if cost is None else float(cost), cache=cache,
                       choice_scores=None if scores is None else tuple(scores))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed stored response: {exc}") from None


@dataclass(frozen=True)
class LLMEvent:
    """One model call as an agent records it in its trajectory.

    Attributes:
        key: the request's cache key (sha256 hex).
        backend: backend name.
        model: model id.
        prompt_version: version of the prompt template used.
        cache: ``"hit"``, ``"miss"`` or ``"off"``.
        prompt_tokens: input tokens of the answer (0 when the call failed).
        completion_tokens: output tokens of the answer (0 when the call failed).
        cost_usd: list-price cost of the answer (``None``: unknown price). A hit reports the
            answer's cost too; what was actually paid is summed separately by ``Usage``.
        latency_s: the answer's latency as computed (see ``LLMResponse.latency_s``).
        error: ``None``, or ``"<ExceptionType>: <message>"`` when the call failed.
    """

    key: str
    backend: str
    model: str
    prompt_version: str
    cache: CacheStatus
    prompt_tokens: int
    completion_tokens: int
    cost_usd: float | None
    latency_s: float
    error: str | None = None

    def __post_init__(self) -> None:
        if self.cache not in CACHE_STATUSES:
            raise ValueError(f"cache must be one of {CACHE_STATUSES}, got {self.cache!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "backend": self.backend, "model": self.model,
                "prompt_version": self.prompt_version, "cache": self.cache,
                "prompt_tokens": self.prompt_tokens, "completion_tokens": self.completion_tokens,
                "cost_usd": self.cost_usd, "latency_s": self.latency_s, "error": self.error}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LLMEvent:
        return cls(key=d["key"], backend=d["backend"], model=d["model"],
                   prompt_version=d.get("prompt_version", ""), cache=d["cache"],
                   prompt_tokens=int(d["prompt_tokens"]),
                   completion_tokens=int(d["completion_tokens"]), cost_usd=d.get("cost_usd"),
                   latency_s=float(d["latency_s"]), error=d.get("error"))


@dataclass
class Usage:
    """Running totals over model calls (one per episode, summed into one per run).

    Mutable on purpose: it is an accumulator. ``cost_usd`` is the list-price cost of every
    answer used (priced ones only); ``spent_usd`` counts only answers that were paid for in this
    run (cache misses and uncached calls), so a full replay has ``spent_usd == 0``.

    Attributes:
        calls: model calls, failed ones included.
        hits / misses / uncached: calls by cache status.
        errors: calls that raised.
        prompt_tokens / completion_tokens: token totals of successful calls.
        cost_usd: summed cost of priced answers.
        spent_usd: summed cost of priced answers not served from the cache.
        unpriced_calls: successful calls whose model has no known price (their cost is unknown,
            not zero).
    """

    calls: int = 0
    hits: int = 0
    misses: int = 0
    uncached: int = 0
    errors: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    spent_usd: float = 0.0
    unpriced_calls: int = 0

    def add(self, event: LLMEvent) -> None:
        """Count one call."""
        self.calls += 1
        if event.cache == "hit":
            self.hits += 1
        elif event.cache == "miss":
            self.misses += 1
        else:
            self.uncached += 1
        if event.error is not None:
            self.errors += 1
            return
        self.prompt_tokens += event.prompt_tokens
        self.completion_tokens += event.completion_tokens
        if event.cost_usd is None:
            self.unpriced_calls += 1
        else:
            self.cost_usd += event.cost_usd
            if event.cache != "hit":
                self.spent_usd += event.cost_usd

    def add_all(self, events: Iterable[LLMEvent]) -> None:
        for e in events:
            self.add(e)

    def merge(self, other: Usage) -> None:
        """Add another accumulator's totals into this one (episode -> run)."""
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def __add__(self, other: Usage) -> Usage:
        out = Usage(**self.to_dict())
        out.merge(other)
        return out

    @property
    def total_tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens

    def to_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    @classmethod
    def of(cls, events: Iterable[LLMEvent]) -> Usage:
        u = cls()
        u.add_all(events)
        return u
