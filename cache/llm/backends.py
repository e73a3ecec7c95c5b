"""LLM backends behind one interface, and the registry that builds them by name.

Owns the ``LLMBackend`` protocol, the ``@backend(name)`` factory registry (``create_backend``),
and two backends:

- ``openai``: any OpenAI-compatible ``/v1/chat/completions`` endpoint (OpenAI, vLLM, Ollama,
  llama.cpp server) over the standard library's ``urllib``, with retries and backoff;
- ``hf``: a local ``transformers`` causal LM loaded from a directory (optionally a GGUF file).

The deterministic ``mock`` backend lives in ``agents/mock_llm.py`` and is imported the first
time it is asked for. Backends never cache; ``cache.llm.cache.CachedLLM`` does.
"""

from __future__ import annotations

import base64
import email.utils
import http.client
import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

from cache.llm.errors import LLMBackendError, LLMRefusalError, UnknownBackendError
from cache.llm.pricing import cost_usd
from cache.llm.types import ImagePart, LLMRequest, LLMResponse, Message, TextPart
from harness.registry import Registry

# --------------------------------------------------------------------------- protocol/registry


@runtime_checkable
class LLMBackend(Protocol):
    """What every backend provides.

    Attributes:
        name: the registered backend name; goes into every request (and so the cache key).
        model: the model id this backend answers with.
    """

    name: str
    model: str

    def complete(self, request: LLMRequest) -> LLMResponse:
        """Answer one request (``response.cache`` is ``"off"``: backends do not cache)."""
        ...

    def describe(self) -> dict[str, Any]:
        """The factory options that rebuild this backend, for a run manifest (no secrets)."""
        ...


BackendFactory = Callable[..., LLMBackend]
_F = TypeVar("_F", bound=Callable[..., Any])

# Backends registered by modules outside cache/ are imported on first use (light imports).
BACKENDS: Registry[Any] = Registry("LLM backend", UnknownBackendError,
                                   lazy={"mock": "agents.mock_llm",
                                         "scripted": "agents.mock_llm"})


def backend(name: str) -> Callable[[_F], _F]:
    """Register a backend factory (a class or a function returning an ``LLMBackend``)."""
    return BACKENDS.register(name)


def backend_names() -> list[str]:
    """Names that ``create_backend`` accepts."""
    return BACKENDS.names()


def create_backend(name: str, **options: Any) -> LLMBackend:
    """Build a registered backend by name with the factory's keyword options."""
    return BACKENDS.get(name)(**options)  # type: ignore[no-any-return]


def _check_request(be: LLMBackend, request: LLMRequest) -> None:
    # The request's backend/model are in the cache key; answering another model's request
    # would store an answer under a key that lies about who produced it.
    if request.backend != be.name or request.model != be.model:
        raise ValueError(f"request is for {request.backend}/{request.model}, "
                         f"backend is {be.name}/{be.model}")


# --------------------------------------------------------------------------------- openai

#: Environment variables read by the ``openai`` backend.
BASE_URL_ENV = "HARNESS_LLM_BASE_URL"
MODEL_ENV = "HARNESS_LLM_MODEL"
API_KEY_ENV = "HARNESS_LLM_API_KEY"
API_KEY_FALLBACK_ENV = "OPENAI_API_KEY"
DEFAULT_BASE_URL = "https://api.openai.com/v1"

_RETRY_STATUSES = frozenset({408, 409, 429}) | frozenset(range(500, 600))


class _Retryable(Exception):
    """A failed attempt worth retrying (never escapes ``OpenAIBackend._post``)."""

    def __init__(self, message: str, retry_after: float | None = None,
                 status: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after = retry_after
        self.status = status


def _parse_retry_after(value: str | None) -> float | None:
    """Seconds to wait from a Retry-After header (delta-seconds or an HTTP date)."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _strip_userinfo(url: str) -> str:
    """The URL without ``user:password@`` (manifests and messages must not carry credentials)."""
    parts = urllib.parse.urlsplit(url)
    if "@" not in parts.netloc:
        return url
    netloc = parts.netloc.rsplit("@", 1)[1]
    return urllib.parse.urlunsplit(parts._replace(netloc=netloc))


def _message_json(message: Message) -> dict[str, Any]:
    # Text-only messages go as a plain string: some servers (older llama.cpp, Ollama) reject
    # the list-of-parts form.
    if not message.images:
        return {"role": message.role, "content": message.text}
    parts: list[dict[str, Any]] = []
    for part in message.content:
        if isinstance(part, TextPart):
            parts.append({"type": "text", "text": part.text})
        else:
            assert isinstance(part, ImagePart)
            b64 = base64.b64encode(part.data).decode("ascii")
            parts.append({"type": "image_url",
                          "image_url": {"url": f"data:{part.mime_type};base64,{b64}"}})
    return {"role": message.role, "content": parts}


@backend("openai")
class OpenAIBackend:
    """An OpenAI-compatible chat-completions endpoint, standard library only.

    The API key is read only from ``$HARNESS_LLM_API_KEY`` (else ``$OPENAI_API_KEY``); with
    neither set no Authorization header is sent (local servers need none). The key is never
    logged, stored, put in ``describe()`` or left in an exception message.

    Args:
        model: model id; default ``$HARNESS_LLM_MODEL``.
        base_url: endpoint root such as ``http://127.0.0.1:8000/v1``; default
            ``$HARNESS_LLM_BASE_URL``, else the OpenAI API.
        timeout_s: per-attempt socket timeout.
        max_retries: retries after the first attempt on 408/409/429/5xx and connection errors.
        backoff_s: first backoff; doubles each retry, capped at ``max_backoff_s``. A
            ``Retry-After`` header replaces the computed backoff (capped at
            ``max_retry_after_s``).
        sleep: the sleeping function (tests pass a recorder).
    """

    name = "openai"

    def __init__(self, model: str | None = None, base_url: str | None = None, *,
                 timeout_s: float = 60.0, max_retries: int = 5, backoff_s: float = 1.0,
                 max_backoff_s: float = 60.0, max_retry_after_s: float = 300.0,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        model = model or os.environ.get(MODEL_ENV, "")
        if not model:
            raise ValueError(f"openai backend needs a model: pass model= or set ${MODEL_ENV}")
        self.model: str = model
        self.base_url: str = (base_url or os.environ.get(BASE_URL_ENV, "")
                              or DEFAULT_BASE_URL).rstrip("/")
        self.timeout_s = float(timeout_s)
        self.max_retries = int(max_retries)
        self.backoff_s = float(backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self.max_retry_after_s = float(max_retry_after_s)
        self._sleep = sleep
        self._api_key: str = (os.environ.get(API_KEY_ENV, "")
                              or os.environ.get(API_KEY_FALLBACK_ENV, ""))

    def __repr__(self) -> str:
        return (f"OpenAIBackend(model={self.model!r}, base_url={_strip_userinfo(self.base_url)!r},"
                f" api_key={'set' if self._api_key else 'unset'})")

    @property
    def url(self) -> str:
        if self.base_url.endswith("/chat/completions"):
            return self.base_url
        return self.base_url + "/chat/completions"

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model,
                "base_url": _strip_userinfo(self.base_url), "timeout_s": self.timeout_s,
                "max_retries": self.max_retries, "backoff_s": self.backoff_s}

    def _scrub(self, text: str) -> str:
        if self._api_key:
            text = text.replace(self._api_key, "***")
        return text

    def body(self, request: LLMRequest) -> dict[str, Any]:
        """The JSON body sent for a request."""
        body: dict[str, Any] = {
            "model": request.model,
            "messages": [_message_json(m) for m in request.messages],
            "temperature": request.temperature,
            "max_tokens": request.max_tokens,
        }
        if request.stop:
            body["stop"] = list(request.stop)
        if request.seed is not None:
            body["seed"] = request.seed
        return body

    def _post_once(self, data: bytes) -> dict[str, Any]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        req = urllib.request.Request(self.url, data=data, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                raw = resp.read()
        except urllib.error.HTTPError as exc:
            detail = exc.read(2000).decode("utf-8", "replace") if exc.fp else ""
            msg = f"HTTP {exc.code} from {_strip_userinfo(self.url)}: {detail.strip()[:500]}"
            if exc.code in _RETRY_STATUSES:
                raise _Retryable(msg, _parse_retry_after(exc.headers.get("Retry-After")),
                                 exc.code) from None
            raise LLMBackendError(self._scrub(msg), status=exc.code) from None
        except (urllib.error.URLError, ConnectionError, TimeoutError,
                http.client.HTTPException) as exc:
            reason = getattr(exc, "reason", exc)
            raise _Retryable(f"connection error to {_strip_userinfo(self.url)}: "
                             f"{type(exc).__name__}: {reason}") from None
        try:
            parsed = json.loads(raw)
        except ValueError:
            raise LLMBackendError(self._scrub(
                f"non-JSON reply from {_strip_userinfo(self.url)}: {raw[:200]!r}")) from None
        if not isinstance(parsed, dict):
            raise LLMBackendError(f"unexpected reply from {_strip_userinfo(self.url)}")
        return parsed

    def _post(self, body: dict[str, Any]) -> dict[str, Any]:
        data = json.dumps(body).encode("utf-8")
        for attempt in range(self.max_retries + 1):
            try:
                return self._post_once(data)
            except _Retryable as exc:
                if attempt >= self.max_retries:
                    raise LLMBackendError(
                        self._scrub(f"{exc.message} (gave up after {attempt + 1} attempts)"),
                        retryable=True, status=exc.status) from None
                if exc.retry_after is not None:
                    delay = min(exc.retry_after, self.max_retry_after_s)
                else:
                    delay = min(self.max_backoff_s, self.backoff_s * (2 ** attempt))
                self._sleep(delay)
        raise AssertionError("unreachable")  # the loop always returns or raises

    def complete(self, request: LLMRequest) -> LLMResponse:
        _check_request(self, request)
        start = time.perf_counter()
        reply = self._post(self.body(request))
        latency = time.perf_counter() - start
        try:
            choice = reply["choices"][0]
            message = choice.get("message") or {}
            text = message.get("content")
            finish = choice.get("finish_reason")
        except (KeyError, IndexError, TypeError, AttributeError):
            raise LLMBackendError(self._scrub(
                f"reply without choices from {_strip_userinfo(self.url)}: "
                f"{json.dumps(reply)[:300]}")) from None
        if finish == "content_filter" or message.get("refusal"):
            raise LLMRefusalError(self._scrub(
                f"model refused (finish_reason={finish!r}): {message.get('refusal') or ''}"))
        if not isinstance(text, str):
            raise LLMBackendError(f"reply has no text content (finish_reason={finish!r})")
        usage = reply.get("usage") or {}
        prompt_tokens = int(usage.get("prompt_tokens") or 0)
        completion_tokens = int(usage.get("completion_tokens") or 0)
        return LLMResponse(text=text, prompt_tokens=prompt_tokens,
                           completion_tokens=completion_tokens, latency_s=latency,
                           created=time.time(),
                           cost_usd=cost_usd(self.name, self.model, prompt_tokens,
                                             completion_tokens),
                           cache="off")


# ------------------------------------------------------------------------------------- hf


def _truncate_at_stop(text: str, stop: tuple[str, ...]) -> str:
    """Cut the text before the first stop sequence (OpenAI semantics: stop not included)."""
    cut = len(text)
    for s in stop:
        if s:
            i = text.find(s)
            if i != -1:
                cut = min(cut, i)
    return text[:cut]


@backend("hf")
class HFBackend:
    """A local ``transformers`` causal LM, loaded by path.

    The tokenizer comes from the same path (and the same GGUF file when ``gguf_file`` is given).
    When the tokenizer has a chat template the messages are rendered through it; otherwise a
    single user message is used as the raw prompt and longer chats as ``role: text`` lines.
    Temperature 0 decodes greedily; otherwise samples with the request's seed, without
    disturbing the global torch RNG. Text only: a request with images is refused.

    Args:
        path: directory with the model (``config.json`` + weights, or a GGUF file).
        gguf_file: GGUF file name inside ``path``.
        model: model id used in requests (and the cache key); default the directory name, plus
            ``/<gguf_file>`` when given.
        dtype: torch dtype name for the weights.
        device: torch device.
    """

    name = "hf"

    def __init__(self, path: str | Path, *, gguf_file: str | None = None,
                 model: str | None = None, dtype: str = "float32", device: str = "cpu") -> None:
        import torch
        from transformers import AutoModelForCausalLM, AutoTokenizer

        self.path = Path(path)
        if not self.path.is_dir():
            raise FileNotFoundError(f"hf backend: model directory {self.path} does not exist")
        self.gguf_file = gguf_file
        self.dtype = dtype
        self.device = device
        self.model = model or (f"{self.path.name}/{gguf_file}" if gguf_file else self.path.name)
        kwargs: dict[str, Any] = {"gguf_file": gguf_file} if gguf_file else {}
        torch_dtype = getattr(torch, dtype, None)
        if not isinstance(torch_dtype, torch.dtype):
            raise ValueError(f"hf backend: unknown dtype {dtype!r}")
        # Any: transformers' own annotations do not describe these objects usefully.
        self._tokenizer: Any = AutoTokenizer.from_pretrained(str(self.path), **kwargs)
        loader: Any = AutoModelForCausalLM
        self._lm: Any = loader.from_pretrained(str(self.path), dtype=torch_dtype, **kwargs)
        self._lm.to(device)
        self._lm.eval()

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "path": str(self.path), "gguf_file": self.gguf_file,
                "model": self.model, "dtype": self.dtype, "device": self.device}

    @property
    def has_chat_template(self) -> bool:
        return bool(getattr(self._tokenizer, "chat_template", None))

    def render_prompt(self, messages: tuple[Message, ...]) -> str:
        """The exact text fed to the model for a chat."""
        for m in messages:
            if m.images:
                raise LLMBackendError("hf backend is text-only: the request contains an image")
        if self.has_chat_template:
            chat = [{"role": m.role, "content": m.text} for m in messages]
            rendered = self._tokenizer.apply_chat_template(chat, tokenize=False,
                                                           add_generation_prompt=True)
            return str(rendered)
        if len(messages) == 1 and messages[0].role == "user":
            return messages[0].text
        return "".join(f"{m.role}: {m.text}\n" for m in messages) + "assistant:"

    def complete(self, request: LLMRequest) -> LLMResponse:
        import torch
        from transformers import GenerationConfig

        _check_request(self, request)
        tok = self._tokenizer
        prompt = self.render_prompt(request.messages)
        # A chat template already inserts BOS and friends; adding them again shifts the prompt.
        enc = tok(prompt, return_tensors="pt", add_special_tokens=not self.has_chat_template)
        input_ids = enc["input_ids"].to(self.device)
        attention_mask = enc["attention_mask"].to(self.device)
        eos = self._lm.generation_config.eos_token_id
        if eos is None:
            eos = tok.eos_token_id
        pad = tok.pad_token_id
        if pad is None:
            pad = eos if isinstance(eos, int) else (eos[0] if eos else 0)
        sample = request.temperature > 0
        # A fresh config, so a checkpoint's own sampling defaults never change the answer.
        config = GenerationConfig(
            max_new_tokens=request.max_tokens, do_sample=sample,
            temperature=request.temperature if sample else None,
            top_k=0 if sample else None, top_p=1.0 if sample else None,
            eos_token_id=eos, pad_token_id=pad,
            stop_strings=list(request.stop) or None)
        start = time.perf_counter()
        with torch.random.fork_rng(devices=[]), torch.inference_mode():
            torch.manual_seed(request.seed if request.seed is not None else 0)
            out = self._lm.generate(input_ids=input_ids, attention_mask=attention_mask,
                                    generation_config=config,
                                    tokenizer=tok if request.stop else None)
        latency = time.perf_counter() - start
        new_ids = out[0, input_ids.shape[1]:]
        text = str(tok.decode(new_ids, skip_special_tokens=True))
        text = _truncate_at_stop(text, request.stop)
        return LLMResponse(text=text, prompt_tokens=int(input_ids.shape[1]),
                           completion_tokens=int(new_ids.shape[0]), latency_s=latency,
                           created=time.time(), cost_usd=0.0, cache="off")
